"""The interface every algorithm implements, and checkpoint helpers."""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from iarl.algos.batch import Batch
from iarl.config import AlgoConfig, ModelConfig
from iarl.policy.model import ActorCritic, PolicyNet, ValueNet, check_seq_mode

CHECKPOINT_FORMAT = 1
_MALLOC_TUNED: bool | None = None


def tune_malloc() -> bool:
    """Keep freed memory in the process heap instead of handing it back to the OS (glibc only).

    The conv activations of a minibatch are tens of MB; glibc serves blocks that big with mmap and unmaps
    them on free, so every minibatch page-faults its whole working set in again. That cost 30-40 % of
    the learner's time here (and far more when the host reclaims memory). Disabling mmap for malloc and
    raising the trim threshold removes it. Idempotent; returns whether it took effect.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED is None:
        _MALLOC_TUNED = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL("libc.so.6")
                m_trim_threshold, m_mmap_max = -1, -4  # <malloc.h>
                _MALLOC_TUNED = (
                    libc.mallopt(m_mmap_max, 0) == 1 and libc.mallopt(m_trim_threshold, 2**31 - 1) == 1
                )
            except (OSError, AttributeError):
                pass
    return _MALLOC_TUNED


def tune_process() -> bool:
    """Process-wide CPU settings a learner wants; called by every Algorithm (idempotent).

    * `tune_malloc()`, see there.
    * Flush denormals to zero: as training goes on, gradients through the LSTM shrink into the denormal
      range and the CPU handles those in microcode; measured here the window-mode epochs ran ~2x slower
      after 30 epochs without this. Values below 1.2e-38 become 0, which changes nothing that matters.
    Returns whether the malloc tuning took effect.
    """
    torch.set_flush_denormal(True)
    return tune_malloc()


class Algorithm:
    """One learner algorithm: `update(batch)` trains on a batch and returns stats.

    Attributes: `model` (ActorCritic: policy + value), `policy`, `value`, `device`. State for exact
    resume (weights, optimizers, counters, the minibatch RNG, anything else a subclass adds) round-trips
    through `state_dict()` / `load_state_dict()`.
    """

    name: str = "base"

    def __init__(self, model_cfg: ModelConfig, algo_cfg: AlgoConfig, seed: int = 0) -> None:
        check_seq_mode(algo_cfg.seq_mode)
        tune_process()  # a process that trains is a learner: see tune_process
        self.model_cfg, self.algo_cfg = model_cfg, algo_cfg
        self.device = torch.device(algo_cfg.device)
        with torch.random.fork_rng(devices=[]):  # deterministic init without touching the global RNG
            torch.manual_seed(seed)
            self.model = ActorCritic(model_cfg, algo_cfg.sigma2_init)
        self.model.to(self.device)
        self.policy: PolicyNet = self.model.policy
        self.value: ValueNet = self.model.value
        self.generator = torch.Generator().manual_seed(seed)  # minibatch order (CPU, then indices move)
        self.iterations = 0  # updates that trained
        self.frames = 0  # valid steps received by update()

    # --- to implement ---------------------------------------------------------------------------------

    def update(self, batch: Batch) -> dict[str, float]:
        raise NotImplementedError

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {}

    def extra_state(self) -> dict[str, Any]:
        """Subclass state beyond weights, optimizers and counters (tensors and plain values only)."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass

    # --- shared ---------------------------------------------------------------------------------------

    def check_batch(self, batch: Batch) -> None:
        """A batch laid out for another seq mode or LSTM size would train silently wrong: refuse it."""
        if batch.mode != self.algo_cfg.seq_mode or batch.window != self.algo_cfg.seq_len:
            raise ValueError(
                f"batch is for {batch.mode}/{batch.window}, algorithm trains {self.algo_cfg.seq_mode}"
            )
        if batch.mode == "chunk" and batch.state.shape[2] != self.model_cfg.lstm_hidden:
            raise ValueError(
                f"chunk states have hidden size {batch.state.shape[2]}, model {self.model_cfg.lstm_hidden}"
            )

    def export_weights(self) -> dict[str, np.ndarray]:
        return self.model.export_weights()

    def load_weights(self, weights: dict[str, np.ndarray]) -> None:
        self.model.load_weights(weights)

    def state_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "model": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()},
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers().items()},
            "generator": self.generator.get_state(),
            "iterations": self.iterations,
            "frames": self.frames,
            "extra": self.extra_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("name") != self.name:
            raise ValueError(f"checkpoint is for {state.get('name')!r}, not {self.name!r}")
        self.model.load_state_dict(state["model"])
        opts = self.optimizers()
        if set(opts) != set(state["optimizers"]):
            raise ValueError("checkpoint optimizers do not match")
        for k, opt in opts.items():
            opt.load_state_dict(state["optimizers"][k])  # moves state onto the parameters' device
        self.generator.set_state(state["generator"])
        self.iterations = int(state["iterations"])
        self.frames = int(state["frames"])
        self.load_extra_state(state["extra"])

    def sigma(self) -> float:
        return float(torch.exp(self.policy.log_std.detach()).mean())


def save_checkpoint(path: str | os.PathLike, algo: Algorithm, extra: dict[str, Any] | None = None) -> None:
    """Write {format, algo, state, extra} atomically: a temp file in the same folder, then os.replace.

    `extra` must hold tensors and plain Python values only, so the file loads with weights_only=True.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "algo": algo.name,
        "state": algo.state_dict(),
        "extra": extra or {},
    }
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint (tensors on CPU); never unpickles arbitrary objects. Resume with
    `algo.load_state_dict(ckpt["state"])`."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an iarl checkpoint of format {CHECKPOINT_FORMAT}")
    return ckpt
