"""Learner algorithms behind one interface (`Algorithm.update(batch) -> stats`) and their registry."""

from __future__ import annotations

import dataclasses

from iarl.algos.base import (
    Algorithm,
    CheckpointError,
    CheckpointWriteError,
    load_checkpoint,
    save_checkpoint,
    tune_process,
)
from iarl.algos.batch import Batch
from iarl.algos.iarl import IARL, adapt_beta
from iarl.algos.imitation import SL, DAgger
from iarl.algos.ppo import PPO
from iarl.config import AlgoConfig, ModelConfig

ALGORITHMS = ("iarl", "iarl-noim", "ppo", "sl", "dagger")


def make_algorithm(
    name: str, model_cfg: ModelConfig | None = None, algo_cfg: AlgoConfig | None = None, seed: int = 0
) -> Algorithm:
    """Build an algorithm by name; `algo_cfg.algo` is set to `name` so configs and checkpoints agree."""
    model_cfg = model_cfg or ModelConfig()
    algo_cfg = dataclasses.replace(algo_cfg or AlgoConfig(), algo=name)
    if name == "iarl":
        return IARL(model_cfg, algo_cfg, seed=seed)
    if name == "iarl-noim":
        algo = IARL(model_cfg, algo_cfg, alpha=0.0, seed=seed)
        algo.name = "iarl-noim"
        return algo
    if name == "ppo":
        return PPO(model_cfg, algo_cfg, seed=seed)
    if name == "sl":
        return SL(model_cfg, algo_cfg, seed=seed)
    if name == "dagger":
        return DAgger(model_cfg, algo_cfg, seed=seed)
    raise ValueError(f"unknown algorithm {name!r}: choose one of {ALGORITHMS}")


__all__ = [
    "ALGORITHMS",
    "Algorithm",
    "Batch",
    "CheckpointError",
    "CheckpointWriteError",
    "DAgger",
    "IARL",
    "PPO",
    "SL",
    "adapt_beta",
    "load_checkpoint",
    "make_algorithm",
    "save_checkpoint",
    "tune_process",
]
