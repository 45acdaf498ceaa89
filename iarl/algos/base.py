"""The interface every algorithm implements (its checkpoints: iarl/algos/checkpoint.py).

Bad data must not break a learner: `Algorithm.update` refuses a batch with a non-finite value before it trains,
and after training checks every parameter, buffer, optimizer moment and piece of algorithm state (beta, the
value normaliser); on a NaN or an infinity it rolls everything back to the state before the batch and returns
stats with `trained` = 0 and `rejected` = 1. Checkpoints (`save_checkpoint`, `load_checkpoint`) carry a sha256
of their payload, are written atomically, never hold a non-finite value, and any file that is not one of ours
(empty, truncated, bit-flipped, foreign, with code in it) raises `CheckpointError` with one line saying what is
wrong and what to do. A file whose digest is right can still hold wrong values (written by other code, or edited
and re-digested): every field is checked after the digest too, its type and range (a version in 0..2**53-1,
counters non-negative integers, the consumed seq ranges well formed), and, against the algorithm that is to resume
it (`restore_checkpoint`), the model's names and shapes and each optimizer's groups and moment shapes, so that a bad
field is the same one line naming it, never a traceback at load or at the first update.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import math
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from iarl.algos.batch import Batch
from iarl.config import AlgoConfig, ModelConfig
from iarl.policy.model import ActorCritic, PolicyNet, ValueNet, check_seq_mode

_MALLOC_TUNED: bool | None = None
log = logging.getLogger(__name__)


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
        self.rejected_batches = 0  # batches refused as non-finite, up front or after training (rolled back)

    # --- to implement ---------------------------------------------------------------------------------

    def _update(self, batch: Batch) -> dict[str, float]:
        """Train on a batch and return stats (floats); `update` guards it. "trained" = 0 if it only stored."""
        raise NotImplementedError

    def rollback_extra_state(self) -> dict[str, Any]:
        """What of `extra_state` an update can change, for the rollback snapshot (default: all of it). A
        subclass whose extra state is large and append-only (DAgger's aggregate) returns references instead."""
        return self.extra_state()

    def load_rollback_extra_state(self, state: dict[str, Any]) -> None:
        self.load_extra_state(state)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {}

    def extra_state(self) -> dict[str, Any]:
        """Subclass state beyond weights, optimizers and counters (tensors and plain values only)."""
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass

    # --- shared ---------------------------------------------------------------------------------------

    def update(self, batch: Batch) -> dict[str, float]:
        """Train on `batch`; stats are floats, "trained" says whether the weights changed (bump the version).

        A batch with a NaN or an infinity is refused without training. After training, every parameter,
        buffer, optimizer moment and piece of algorithm state must be finite; if one is not (an extreme but
        finite value can still overflow), everything `state_dict` holds is rolled back to the state before
        this batch. Either way the stats say `trained` = 0, `rejected` = 1 (and `rejected_total`), a warning
        is logged, and the algorithm stays usable. An exception inside the update also rolls back, then
        propagates.
        """
        bad = non_finite_batch_fields(batch)
        if bad:
            return self._reject(batch, f"it holds non-finite values in {', '.join(bad)}")
        snapshot = self._snapshot()
        try:
            stats = self._update(batch)
        except BaseException:
            self._restore(snapshot)
            raise
        bad = self.non_finite_state()
        bad += [f"stat {k}" for k, v in stats.items() if isinstance(v, float) and not math.isfinite(v)]
        if bad:
            self._restore(snapshot)
            return self._reject(batch, f"training on it made {', '.join(bad[:3])} non-finite; rolled back")
        return stats

    def non_finite_state(self) -> list[str]:
        """Paths of the non-finite values among the weights, optimizer states and algorithm state."""
        tree = {
            "model": self.model.state_dict(),
            "optimizers": {k: opt.state_dict()["state"] for k, opt in self.optimizers().items()},
            "extra": self.rollback_extra_state(),
        }
        return list(non_finite_paths(tree))

    def _snapshot(self) -> dict[str, Any]:
        # clones on the parameters' device: the optimizers update their moments in place
        return {
            "model": {k: v.detach().clone() for k, v in self.model.state_dict().items()},
            "optimizers": {k: _clone_tree(opt.state_dict()) for k, opt in self.optimizers().items()},
            "generator": self.generator.get_state(),
            "iterations": self.iterations,
            "frames": self.frames,
            "extra": _clone_tree(self.rollback_extra_state()),
        }

    def _restore(self, snap: dict[str, Any]) -> None:
        self.model.load_state_dict(snap["model"])
        for k, opt in self.optimizers().items():
            opt.load_state_dict(snap["optimizers"][k])
        self.generator.set_state(snap["generator"])
        self.iterations, self.frames = snap["iterations"], snap["frames"]
        self.load_rollback_extra_state(snap["extra"])

    def _reject(self, batch: Batch, why: str) -> dict[str, float]:
        self.rejected_batches += 1
        self.frames += batch.n_steps  # received, though not trained on
        log.warning(
            "%s: rejected a batch of %d frames: %s; the weights are those before it (%d batches rejected)",
            self.name,
            batch.n_steps,
            why,
            self.rejected_batches,
        )
        return {
            "trained": 0.0,
            "rejected": 1.0,
            "rejected_total": float(self.rejected_batches),
            "frames": float(batch.n_steps),
            "sigma": self.sigma(),
            "iteration": float(self.iterations),
        }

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
            "rejected_batches": self.rejected_batches,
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
        self.rejected_batches = int(state.get("rejected_batches", 0))  # absent in older checkpoints
        self.load_extra_state(state["extra"])

    def sigma(self) -> float:
        return float(torch.exp(self.policy.log_std.detach()).mean())


# --- finiteness ----------------------------------------------------------------------------------------------


def non_finite_paths(tree: Any, prefix: str = "") -> Iterator[str]:
    """Paths ("a.b.3") of every NaN or infinity in nested dicts, lists and tuples of tensors, arrays and floats.
    Other objects (ints, strings, a DAgger batch held by reference) are not looked into."""
    if isinstance(tree, torch.Tensor):
        if (tree.is_floating_point() or tree.is_complex()) and not bool(torch.isfinite(tree).all()):
            yield prefix or "<root>"
    elif isinstance(tree, np.ndarray):
        if tree.dtype.kind in "fc" and not bool(np.isfinite(tree).all()):
            yield prefix or "<root>"
    elif isinstance(tree, float):
        if not math.isfinite(tree):
            yield prefix or "<root>"
    elif isinstance(tree, dict):
        for k, v in tree.items():
            yield from non_finite_paths(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from non_finite_paths(v, f"{prefix}.{i}" if prefix else str(i))


def non_finite_batch_fields(batch: Batch) -> list[str]:
    """The floating-point fields of a batch that hold a NaN or an infinity."""
    bad = []
    for f in dataclasses.fields(batch):
        v = getattr(batch, f.name)
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
            bad.append(f.name)
    return bad


def _clone_tree(tree: Any) -> Any:
    if isinstance(tree, torch.Tensor):
        return tree.detach().clone()
    if isinstance(tree, dict):
        return {k: _clone_tree(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_clone_tree(v) for v in tree]
    if isinstance(tree, tuple):
        return tuple(_clone_tree(v) for v in tree)
    return tree  # numbers and strings are immutable; other objects are held by reference on purpose
