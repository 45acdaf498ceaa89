"""Learner algorithms behind one interface (`Algorithm.update(batch) -> stats`) and their registry."""

from __future__ import annotations

import dataclasses
import importlib

from iarl.algorithms import NAMES, spec
from iarl.algos.base import Algorithm, tune_process
from iarl.algos.batch import Batch
from iarl.algos.checkpoint import CheckpointError, CheckpointWriteError, load_checkpoint, save_checkpoint
from iarl.algos.iarl import IARL, adapt_beta
from iarl.algos.imitation import SL, DAgger
from iarl.algos.ppo import PPO
from iarl.config import AlgoConfig, ModelConfig

ALGORITHMS = NAMES


def make_algorithm(
    name: str, model_cfg: ModelConfig | None = None, algo_cfg: AlgoConfig | None = None, seed: int = 0
) -> Algorithm:
    """Build an algorithm by name from the table (iarl.algorithms); `algo_cfg.algo` is set to `name` so
    configs and checkpoints agree, and the table's `config` fields are set over `algo_cfg`'s."""
    entry = spec(name)
    module, cls = entry.update.split(":")
    update_class = getattr(importlib.import_module(module), cls)
    model_cfg = model_cfg or ModelConfig()
    algo_cfg = dataclasses.replace(algo_cfg or AlgoConfig(), algo=name, **entry.config)
    algo = update_class(model_cfg, algo_cfg, seed=seed, **entry.kwargs)
    algo.name = name
    return algo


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
