"""The interface every algorithm implements, and checkpoint helpers.

Bad data must not break a learner: `Algorithm.update` refuses a batch with a non-finite value before it trains,
and after training checks every parameter, buffer, optimizer moment and piece of algorithm state (beta, the
value normaliser); on a NaN or an infinity it rolls everything back to the state before the batch and returns
stats with `trained` = 0 and `rejected` = 1. Checkpoints (`save_checkpoint`, `load_checkpoint`) carry a sha256
of their payload, are written atomically, never hold a non-finite value, and any file that is not one of ours
(empty, truncated, bit-flipped, foreign, with code in it) raises `CheckpointError` with one line saying what is
wrong and what to do.
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import io
import logging
import math
import os
import pickle
import re
import struct
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from iarl.algos.batch import Batch
from iarl.config import AlgoConfig, ModelConfig
from iarl.policy.model import ActorCritic, PolicyNet, ValueNet, check_seq_mode

CHECKPOINT_FORMAT = 2  # 1: a bare torch.save; 2: MAGIC header with a sha256 of the payload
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


# --- checkpoints ---------------------------------------------------------------------------------------------
#
# File layout: MAGIC (8 bytes) | format (uint32 LE) | sha256 of the payload (32) | payload length (uint64 LE) |
# payload, a torch.save of {format, algo, state, extra}. The digest catches bit flips and truncation that the
# torch zip container would let through (or fail on with a traceback); weights_only=True makes sure a file that
# passes it still cannot run code. Files of format 1 (a bare torch.save, no header) still load, without a digest.

MAGIC = b"IARLCKPT"
_HEADER = struct.Struct("<8sI32sQ")
_LEGACY_FORMATS = (1,)
_ZIP_MAGIC = b"PK\x03\x04"  # a bare torch.save (format 1)
_TOP_KEYS = ("format", "algo", "state", "extra")
_STATE_KEYS = ("name", "model", "optimizers", "generator", "iterations", "frames", "extra")
_ADVICE = "move it away to start fresh, or restore a backup"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, or a save that did not happen. The message is one line: what is wrong
    and what to do. `path` is the checkpoint's path."""

    def __init__(self, message: str, path: str | os.PathLike = "") -> None:
        super().__init__(message)
        self.path = str(path)


class CheckpointWriteError(CheckpointError):
    """save_checkpoint could not write (disk full, read-only, permissions): the previous checkpoint is intact.
    `errno` is the OSError's errno (e.g. errno.ENOSPC)."""

    def __init__(self, message: str, path: str | os.PathLike, errno: int | None) -> None:
        super().__init__(message, path)
        self.errno = errno


def _one_line(e: BaseException, limit: int = 160) -> str:
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", str(e))  # terminal escapes some libraries put in messages
    text = "".join(c for c in " ".join(text.split()) if c.isprintable()) or type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _corrupt(path: Path, what: str) -> CheckpointError:
    return CheckpointError(f"checkpoint {path} is {what}: {_ADVICE}", path)


class _HashingWriter:
    """A write-only file object for torch.save that hashes and counts what goes through it."""

    def __init__(self, f: Any) -> None:
        self.f, self.sha, self.n = f, hashlib.sha256(), 0

    def write(self, b: Any) -> int:
        self.sha.update(b)
        n = self.f.write(b)
        self.n += len(memoryview(b).cast("B"))
        return n

    def flush(self) -> None:
        self.f.flush()


def save_checkpoint(path: str | os.PathLike, algo: Algorithm, extra: dict[str, Any] | None = None) -> None:
    """Write {format, algo, state, extra} with a sha256 of it, atomically: a temp file in the same folder,
    fsync, then os.replace over `path` (and an fsync of the folder), so `path` is always either the previous
    checkpoint or the new one, whole.

    `extra` must hold tensors and plain Python values only, so the file loads with weights_only=True.

    Raises:
        CheckpointError: the state holds a NaN or an infinity (nothing is written: a non-finite state must
            never be resumed).
        CheckpointWriteError (a CheckpointError): writing failed (OSError, e.g. ENOSPC when the disk is full);
            the temp file is removed and the previous checkpoint at `path` is untouched. The caller may log the
            one-line message and try again at its next save.
    """
    path = Path(path)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "algo": algo.name,
        "state": algo.state_dict(),
        "extra": extra or {},
    }
    bad = list(non_finite_paths(payload))
    if bad:
        raise CheckpointError(
            f"refusing to save checkpoint {path}: non-finite values in {', '.join(bad[:3])}"
            f"{f' and {len(bad) - 3} more' if len(bad) > 3 else ''}; the previous checkpoint is kept",
            path,
        )
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            f.write(bytes(_HEADER.size))  # filled in once the digest is known
            w = _HashingWriter(f)
            torch.save(payload, w)
            f.seek(0)
            f.write(_HEADER.pack(MAGIC, CHECKPOINT_FORMAT, w.sha.digest(), w.n))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        why = e.strerror or _one_line(e)
        raise CheckpointWriteError(
            f"could not write checkpoint {path} ({why}): the previous checkpoint is kept; free space or fix the "
            "folder, the next save retries",
            path,
            e.errno,
        ) from e
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    _fsync_dir(path.parent)


def _fsync_dir(folder: Path) -> None:
    # makes the rename itself durable; best effort: the new file is already in place, and some file systems
    # refuse to fsync a folder
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read and verify a checkpoint (tensors on CPU); resume with `algo.load_state_dict(ckpt["state"])`.

    Never unpickles arbitrary objects (torch.load with weights_only=True). Raises CheckpointError (a
    ValueError), whose message is one line, for a file that is missing or unreadable, empty, not an iarl
    checkpoint (random bytes, a foreign pickle), truncated or bit-flipped (digest mismatch), of another format,
    missing keys, or holding a NaN or an infinity.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(
            f"checkpoint {path} cannot be read ({e.strerror or _one_line(e)})", path
        ) from None
    if not data:
        raise _corrupt(path, "empty")
    if data[: len(MAGIC)] == MAGIC:
        if len(data) < _HEADER.size:
            raise _corrupt(path, f"truncated ({len(data)} bytes, shorter than its header)")
        _, fmt, digest, n = _HEADER.unpack_from(data)
        payload = memoryview(data)[_HEADER.size :]
        if fmt != CHECKPOINT_FORMAT:
            raise _corrupt(path, f"of format {fmt}, this code reads {CHECKPOINT_FORMAT}")
        if n != len(payload):
            raise _corrupt(path, f"truncated or padded (payload of {len(payload)} bytes, header says {n})")
        if hashlib.sha256(payload).digest() != digest:
            raise _corrupt(path, "corrupt (digest mismatch)")
    elif data[:4] == _ZIP_MAGIC:
        fmt, payload = _LEGACY_FORMATS[0], memoryview(data)
        log.warning("checkpoint %s has no digest (format %d): it cannot be checked for corruption", path, fmt)
    else:
        raise _corrupt(path, "not an iarl checkpoint (unknown header)")
    try:
        ckpt = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's own text here advises loading with weights_only=False, which would run the file's code
        raise _corrupt(
            path, "unreadable (not tensors and plain values; refused, nothing in it was run)"
        ) from None
    except Exception as e:  # RuntimeError for a damaged archive, and whatever else a hostile payload provokes
        raise _corrupt(path, f"unreadable ({type(e).__name__}: {_one_line(e, 120)})") from None
    _validate(ckpt, path, fmt)
    return ckpt


def _validate(ckpt: Any, path: Path, fmt: int) -> None:
    if not isinstance(ckpt, dict):
        raise _corrupt(path, f"not an iarl checkpoint (a {type(ckpt).__name__}, not a dict)")
    missing = [k for k in _TOP_KEYS if k not in ckpt]
    if missing:
        raise _corrupt(path, f"incomplete (missing {', '.join(missing)})")
    if ckpt["format"] != fmt:
        raise _corrupt(path, f"inconsistent (format {str(ckpt['format'])[:20]!r} inside a format {fmt} file)")
    state, extra = ckpt["state"], ckpt["extra"]
    if not isinstance(state, dict) or not isinstance(extra, dict):
        raise _corrupt(path, "incomplete (state and extra must be dicts)")
    missing = [f"state.{k}" for k in _STATE_KEYS if k not in state]
    if missing:
        raise _corrupt(path, f"incomplete (missing {', '.join(missing)})")
    if state["name"] != ckpt["algo"]:
        raise _corrupt(path, f"inconsistent (algo {ckpt['algo']!r}, state of {state['name']!r})")
    model = state["model"]
    if (
        not isinstance(model, dict)
        or not model
        or not all(isinstance(v, torch.Tensor) for v in model.values())
    ):
        raise _corrupt(path, "incomplete (state.model is not a dict of tensors)")
    if not isinstance(state["optimizers"], dict) or not isinstance(state["generator"], torch.Tensor):
        raise _corrupt(path, "incomplete (state.optimizers or state.generator has the wrong type)")
    for k in ("iterations", "frames"):
        if not isinstance(state[k], int) or isinstance(state[k], bool) or state[k] < 0:
            raise _corrupt(path, f"inconsistent (state.{k} = {str(state[k])[:20]!r})")
    bad = list(non_finite_paths({"state": state, "extra": extra}))
    if bad:
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise _corrupt(path, f"corrupt (non-finite values in {', '.join(bad[:3])}{more})")
