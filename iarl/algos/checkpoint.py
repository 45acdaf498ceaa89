"""Checkpoints of a learner's algorithm: the file format, its atomic write, and every check on load.

A checkpoint carries a sha256 of its payload, is written atomically, never holds a non-finite value, and any file
that is not one of ours (empty, truncated, bit-flipped, foreign, with code in it) raises `CheckpointError` with one
line saying what is wrong and what to do. A file whose digest is right can still hold wrong values (written by
other code, or edited and re-digested): every field is checked after the digest too, its type and range (a
version in 0..2**53-1, counters non-negative integers, the consumed seq ranges well formed), and, against the
algorithm that is to resume it (`restore_checkpoint`), the model's names and shapes and each optimizer's groups
and moment shapes, so that a bad field is the same one line naming it, never a traceback at load or at the first
update.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import pickle
import re
import stat
import struct
import tempfile
from pathlib import Path
from typing import Any

import torch

from iarl.algos.base import Algorithm, non_finite_paths

log = logging.getLogger(__name__)
CHECKPOINT_FORMAT = 2  # 1: a bare torch.save; 2: MAGIC header with a sha256 of the payload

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
# Weights versions go into JSON (versions.jsonl, status messages) and Prometheus gauges, both float64: exact below
# 2**53. Counters (frames, iterations, seqs) are what the wire's integers hold.
MAX_VERSION = 2**53 - 1
MAX_COUNT = 2**63 - 1
# A resumed learner expands `consumed` into a set of every seq (twice: consumed and seen): 2**24 seqs are about
# 2 GB, and at 25 frames a chunk 400M frames, hundreds of times a paper run. A file may not claim more.
MAX_CONSUMED_SEQS = 2**24
# the moments each parameter's state must hold once it has any (a missing one is a KeyError at the next step)
_OPTIMIZER_MOMENTS: dict[type, tuple[str, ...]] = {
    torch.optim.Adam: ("step", "exp_avg", "exp_avg_sq"),
    torch.optim.AdamW: ("step", "exp_avg", "exp_avg_sq"),
}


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


def _short(v: Any) -> str:
    """A value for a one-line message: plain values by repr (which escapes newlines), cut short; others by type."""
    plain = (bool, int, float, str, type(None))
    if isinstance(v, plain) or (
        isinstance(v, (list, tuple)) and len(v) <= 4 and all(isinstance(x, plain) for x in v)
    ):
        text = repr(v)
        return text if len(text) <= 40 else text[:37] + "..."
    if isinstance(v, torch.Tensor):
        return f"a {tuple(v.shape)} {str(v.dtype).removeprefix('torch.')} tensor"
    return f"a {type(v).__name__}"


def _is_count(v: Any, limit: int = MAX_COUNT) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= limit


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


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


def load_checkpoint(
    path: str | os.PathLike,
    *,
    algo: Algorithm | None = None,
    model: torch.nn.Module | None = None,
    require_extra: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Read and verify a checkpoint (tensors on CPU); `restore_checkpoint` also loads it into an algorithm.

    Never unpickles arbitrary objects (torch.load with weights_only=True). Raises CheckpointError (a
    ValueError), whose message is one line, for a path that is missing, not a regular file (a folder, a dangling
    symlink, a pipe) or unreadable, a file that is empty, not an iarl checkpoint (random bytes, a foreign pickle),
    truncated or bit-flipped (digest mismatch), of another format, missing keys, holding a NaN or an infinity,
    or holding a field of the wrong type or range (state counters, extra's version, frames_total, consumed,
    algo and run where present; `require_extra` names the extra fields that must be there).

    `algo`: also check that the state fits it (algorithm name, model names and shapes, optimizers, their
    parameter groups and moment shapes, the generator, the algorithm state's layout). `model`: check only that
    state.model fits it (names and shapes), for a reader that uses the weights alone (`iarl eval`).
    """
    path = Path(path)
    try:
        # read_bytes would block forever on a pipe, and a folder or a dangling symlink deserve their own words
        mode = path.stat().st_mode
        if not stat.S_ISREG(mode):
            kind = "a folder" if stat.S_ISDIR(mode) else "not a regular file"
            raise CheckpointError(f"checkpoint {path} cannot be read ({kind}, not a checkpoint file)", path)
        data = path.read_bytes()
    except OSError as e:
        why = e.strerror or _one_line(e)
        if isinstance(e, FileNotFoundError) and path.is_symlink():
            why = f"a symlink to {_short(os.readlink(path))}, which does not exist"
        raise CheckpointError(f"checkpoint {path} cannot be read ({why})", path) from None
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
    _check_extra(ckpt["extra"], path, require_extra)
    if algo is not None:
        _check_fits(ckpt["state"], algo, path)
    elif model is not None:
        _check_model(ckpt["state"]["model"], model, path)
    return ckpt


def restore_checkpoint(
    path: str | os.PathLike, algo: Algorithm, *, require_extra: tuple[str, ...] = ()
) -> dict[str, Any]:
    """`load_checkpoint(path, algo=algo)`, then load its state into `algo`; returns the checkpoint.

    Everything that can be wrong with the file is a CheckpointError of one line (see load_checkpoint), before
    `algo` is touched; should loading still fail (a value no check foresaw), that is one too, and `algo` may then
    be partly loaded: make a new one to start fresh.
    """
    ckpt = load_checkpoint(path, algo=algo, require_extra=require_extra)
    try:
        algo.load_state_dict(ckpt["state"])
    except (ValueError, RuntimeError, KeyError, TypeError, IndexError, AttributeError) as e:
        raise _corrupt(Path(path), f"not loadable ({type(e).__name__}: {_one_line(e, 120)})") from None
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
    if not isinstance(ckpt["algo"], str):
        raise _corrupt(path, f"inconsistent (algo = {_short(ckpt['algo'])}, not a name)")
    if state["name"] != ckpt["algo"]:
        raise _corrupt(path, f"inconsistent (algo {_short(ckpt['algo'])}, state of {_short(state['name'])})")
    model = state["model"]
    if (
        not isinstance(model, dict)
        or not model
        or not all(isinstance(v, torch.Tensor) for v in model.values())
    ):
        raise _corrupt(path, "incomplete (state.model is not a dict of tensors)")
    if not isinstance(state["optimizers"], dict) or not isinstance(state["generator"], torch.Tensor):
        raise _corrupt(path, "incomplete (state.optimizers or state.generator has the wrong type)")
    if state["generator"].dtype != torch.uint8 or state["generator"].dim() != 1:
        raise _corrupt(
            path, f"inconsistent (state.generator is {_short(state['generator'])}, not a byte string)"
        )
    for k in ("iterations", "frames", "rejected_batches"):
        if k in state and not _is_count(state[k]):  # rejected_batches: absent in older checkpoints
            raise _corrupt(
                path, f"inconsistent (state.{k} = {_short(state[k])}, not an integer in 0..2**63-1)"
            )
    if not isinstance(state["extra"], dict):
        raise _corrupt(path, f"inconsistent (state.extra is {_short(state['extra'])}, not a dict)")
    for name, opt in state["optimizers"].items():
        # a name of ours as it is; anything else by repr, which keeps the message on one line
        shown = name if isinstance(name, str) and name.isidentifier() else _short(name)
        _check_optimizer_layout(opt, f"state.optimizers.{shown}", path)
    bad = list(non_finite_paths({"state": state, "extra": extra}))
    if bad:
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise _corrupt(path, f"corrupt (non-finite values in {', '.join(bad[:3])}{more})")


# --- field checks after the digest -------------------------------------------------------------------------------


def _bad(path: Path, field: str, value: Any, want: str) -> CheckpointError:
    return _corrupt(path, f"inconsistent ({field} = {_short(value)}: {want})")


def _check_optimizer_layout(opt: Any, where: str, path: Path) -> None:
    """What torch's Optimizer.state_dict() makes: {"state": {param id: {name: tensor or number}}, "param_groups":
    [{"params": [ids], hyperparameters}]}, each state id in a group."""
    if not isinstance(opt, dict) or not isinstance(opt.get("state"), dict):
        raise _corrupt(path, f"incomplete ({where}.state is missing or not a dict)")
    groups = opt.get("param_groups")
    if not isinstance(groups, list) or not all(
        isinstance(g, dict) and isinstance(g.get("params"), list) and all(_is_count(i) for i in g["params"])
        for g in groups
    ):
        raise _corrupt(path, f"incomplete ({where}.param_groups is not a list of groups of parameter ids)")
    ids = [i for g in groups for i in g["params"]]
    if len(set(ids)) != len(ids):
        raise _corrupt(path, f"inconsistent ({where}.param_groups name a parameter twice)")
    for pid, entry in opt["state"].items():
        if pid not in ids:
            raise _bad(path, f"{where}.state key", pid, "not a parameter of its param_groups")
        if not isinstance(entry, dict):
            raise _bad(path, f"{where}.state.{pid}", entry, "not a dict of moments")


def _check_extra(extra: dict[str, Any], path: Path, required: tuple[str, ...]) -> None:
    """The fields the learner writes into `extra`, wherever they are present; `required` must be."""
    missing = [f"extra.{k}" for k in required if k not in extra]
    if missing:
        raise _corrupt(path, f"incomplete (missing {', '.join(missing)})")
    if "version" in extra and not _is_count(extra["version"], MAX_VERSION):
        raise _bad(path, "extra.version", extra["version"], "a version is an integer in 0..2**53-1")
    if "frames_total" in extra and not _is_count(extra["frames_total"]):
        raise _bad(path, "extra.frames_total", extra["frames_total"], "not an integer in 0..2**63-1")
    for k in ("algo", "run"):
        if k in extra and not (isinstance(extra[k], str) and 0 < len(extra[k]) <= 256):
            raise _bad(path, f"extra.{k}", extra[k], "not a name")
    if "consumed" in extra:
        _check_consumed(extra["consumed"], path)


def _check_consumed(consumed: Any, path: Path) -> None:
    """{actor: [[lo, hi], ...]}: inclusive seq ranges, increasing and apart, as seqs_to_ranges writes them."""
    if not isinstance(consumed, dict):
        raise _bad(path, "extra.consumed", consumed, "not a dict of actor -> seq ranges")
    total = 0
    for actor, ranges in consumed.items():
        if not (isinstance(actor, str) and 0 < len(actor) <= 256):
            raise _bad(path, "extra.consumed key", actor, "not an actor name")
        where = f"extra.consumed.{actor[:40]!r}"
        if not isinstance(ranges, (list, tuple)):
            raise _bad(path, where, ranges, "not a list of [lo, hi] seq ranges")
        prev = -2
        for i, r in enumerate(ranges):
            ok = (
                isinstance(r, (list, tuple)) and len(r) == 2 and all(_is_count(x) for x in r) and r[0] <= r[1]
            )
            if not ok:
                raise _bad(path, f"{where}.{i}", r, "a range is [lo, hi] with 0 <= lo <= hi <= 2**63-1")
            if r[0] <= prev + 1:
                raise _bad(path, f"{where}.{i}", r, "ranges must increase and not touch")
            prev = r[1]
            total += r[1] - r[0] + 1
        if total > MAX_CONSUMED_SEQS:
            raise _corrupt(
                path,
                f"inconsistent (extra.consumed holds more than {MAX_CONSUMED_SEQS} seqs, {where} and before)",
            )


def _shape(t: torch.Tensor) -> str:
    return str(tuple(t.shape))


def _check_model(
    saved: dict[str, Any], model: torch.nn.Module, path: Path, where: str = "state.model"
) -> None:
    """state.model has exactly the model's names, each of its shape (a strict load_state_dict would say so in a
    multi-line RuntimeError)."""
    live = model.state_dict()
    # repr as the key: a hostile file's names need not be strings, nor comparable with each other
    missing, unexpected = sorted(set(live) - set(saved)), sorted(set(saved) - set(live), key=repr)
    if missing or unexpected:
        parts = [f"missing {where}.{missing[0]}"] if missing else []
        parts += [f"unexpected {where}.{_short(unexpected[0])}"] if unexpected else []
        more = len(missing) + len(unexpected) - len(parts)
        raise _corrupt(path, f"not of this model ({', '.join(parts)}{f' and {more} more' if more else ''})")
    for k, v in live.items():
        t = saved[k]
        if t.shape != v.shape or t.is_floating_point() != v.is_floating_point():
            raise _corrupt(path, f"not of this model ({where}.{k} is {_short(t)}, the model's {_short(v)})")


def _check_fits(state: dict[str, Any], algo: Algorithm, path: Path) -> None:
    """The state is one `algo` can resume from: name, model, optimizers, generator and the algorithm state."""
    if state["name"] != algo.name:
        raise CheckpointError(
            f"checkpoint {path} is of algorithm {_short(state['name'])}, not {algo.name!r}: resume it with that "
            f"algorithm, or move it away to start fresh",
            path,
        )
    _check_model(state["model"], algo.model, path)
    live_opts = algo.optimizers()
    if set(state["optimizers"]) != set(live_opts):
        names = sorted((_short(k) for k in state["optimizers"]), key=str)
        saved = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "") or "none"
        raise _corrupt(
            path,
            f"not of this algorithm (state.optimizers has {saved}, {algo.name}'s are "
            f"{', '.join(map(repr, sorted(live_opts)))})",
        )
    for name, opt in live_opts.items():
        _check_optimizer(state["optimizers"][name], opt, f"state.optimizers.{name}", path)
    gen = algo.generator.get_state()
    if state["generator"].shape != gen.shape:
        raise _corrupt(
            path, f"inconsistent (state.generator is {_short(state['generator'])}, not {_short(gen)})"
        )
    _check_like(state["extra"], algo.extra_state(), "state.extra", path)


def _check_optimizer(saved: dict[str, Any], opt: torch.optim.Optimizer, where: str, path: Path) -> None:
    """Groups and parameters as many as `opt`'s, hyperparameters of the same kind, and every moment of a
    parameter's shape: torch's load_state_dict checks only the counts, and a moment of another shape fails at
    the next step."""
    groups, live_groups = saved["param_groups"], opt.param_groups
    if len(groups) != len(live_groups):
        raise _corrupt(
            path,
            f"not of this algorithm ({where}.param_groups has {len(groups)} groups, the optimizer {len(live_groups)})",
        )
    params: dict[int, torch.Tensor] = {}
    for gi, (g, live) in enumerate(zip(groups, live_groups, strict=True)):
        if len(g["params"]) != len(live["params"]):
            raise _corrupt(
                path,
                f"not of this algorithm ({where}.param_groups.{gi}.params has {len(g['params'])} parameters, the "
                f"optimizer's group {len(live['params'])})",
            )
        params |= dict(zip(g["params"], live["params"], strict=True))
        for k, v in g.items():
            if k != "params" and k in live:  # keys of another torch version: torch keeps or defaults them
                _check_hyper(v, live[k], f"{where}.param_groups.{gi}.{k}", path)
    moments = _OPTIMIZER_MOMENTS.get(type(opt), ())
    for pid, entry in saved["state"].items():
        p = params[pid]
        lacking = [m for m in moments if m not in entry]
        if lacking:
            raise _corrupt(path, f"incomplete (missing {where}.state.{pid}.{lacking[0]})")
        for k, v in entry.items():
            field = f"{where}.state.{pid}.{k}"
            if k == "step":  # a count of steps: a scalar tensor, or a number in older torch
                n = float(v) if isinstance(v, torch.Tensor) and v.numel() == 1 else v
                if not _is_number(n) or n < 0:
                    raise _bad(path, field, v, "a step count is one non-negative number")
            elif not isinstance(v, torch.Tensor) or not v.is_floating_point():
                raise _bad(path, field, v, "a moment is a floating-point tensor")
            elif v.shape != p.shape:
                raise _corrupt(path, f"inconsistent ({field} is {_shape(v)}, its parameter {_shape(p)})")


def _check_hyper(v: Any, live: Any, field: str, path: Path) -> None:
    # every hyperparameter of torch's optimizers (lr, eps, betas, weight_decay, momentum...) is non-negative
    if isinstance(live, bool) or live is None:  # flags (amsgrad, maximize; foreach and fused may be None)
        if not (v is None or isinstance(v, bool)):
            raise _bad(path, field, v, "a flag is true, false or None")
    elif _is_number(live):
        if not _is_number(v) or v < 0:
            raise _bad(path, field, v, "a hyperparameter is a non-negative number")
    elif isinstance(live, (tuple, list)):
        if not isinstance(v, (tuple, list)) or len(v) != len(live):
            raise _bad(path, field, v, f"{len(live)} numbers expected")
        for i, (a, b) in enumerate(zip(v, live, strict=True)):
            _check_hyper(a, b, f"{field}.{i}", path)
    elif isinstance(live, torch.Tensor) and (not isinstance(v, torch.Tensor) or v.shape != live.shape):
        raise _bad(path, field, v, f"a {_shape(live)} tensor expected")


def _check_like(saved: Any, live: Any, field: str, path: Path) -> None:
    """The algorithm state (`extra_state`) has the layout of `algo`'s: dicts with its keys, numbers where it has
    numbers (integers are counts), tensors of its number of dimensions. Only the layout: the sizes of a replay
    or a DAgger aggregate vary, and a None in the live state (no replay yet, no value normaliser) says nothing."""
    if live is None:
        return
    if isinstance(live, dict):
        if saved is None:  # an optional part the saved algorithm did not have yet (its replay, before one)
            return
        if not isinstance(saved, dict):
            raise _bad(path, field, saved, "a dict expected")
        lacking = [k for k in live if k not in saved]
        if lacking:
            raise _corrupt(path, f"incomplete (missing {field}.{lacking[0]})")
        for k, v in live.items():
            _check_like(saved[k], v, f"{field}.{k}", path)
    elif isinstance(live, bool):
        if not isinstance(saved, bool):
            raise _bad(path, field, saved, "true or false expected")
    elif isinstance(live, int):
        if not _is_count(saved):
            raise _bad(path, field, saved, "a count is an integer in 0..2**63-1")
    elif isinstance(live, float):
        if not _is_number(saved):
            raise _bad(path, field, saved, "a number expected")
    elif isinstance(live, str):
        if not isinstance(saved, str):
            raise _bad(path, field, saved, "a string expected")
    elif isinstance(live, (list, tuple)):
        if not isinstance(saved, (list, tuple)):
            raise _bad(path, field, saved, "a list expected")
    elif isinstance(live, torch.Tensor) and (
        not isinstance(saved, torch.Tensor) or saved.dim() != live.dim()
    ):
        raise _bad(path, field, saved, f"a {live.dim()}-dimensional tensor expected")
