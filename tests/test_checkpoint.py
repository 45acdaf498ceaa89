"""Checkpoints: every unusable file raises CheckpointError with one line saying what and what to do; saves are
atomic, refuse non-finite state, and a failed write (disk full) keeps the previous checkpoint."""

from __future__ import annotations

import errno
import hashlib
import io
import os
import pickle
import struct
from pathlib import Path

import pytest
import torch
from algo_util import SMALL, small_cfg, small_chunks, weights_digest

from iarl.algos import (
    CheckpointError,
    CheckpointWriteError,
    base,
    load_checkpoint,
    make_algorithm,
    save_checkpoint,
)
from iarl.algos.batch import Batch

CFG = small_cfg()
MARKER = "checkpoint-code-ran"


def _algo(seed: int = 1, train: bool = True):
    a = make_algorithm("iarl", SMALL, CFG, seed=seed)
    if train:
        a.update(Batch.from_chunks(small_chunks(4, CFG, seed=seed), CFG))
    return a


def _payload(a) -> dict:
    return {
        "format": base.CHECKPOINT_FORMAT,
        "algo": a.name,
        "state": a.state_dict(),
        "extra": {"version": 3},
    }


def _torch_bytes(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _envelope(payload: bytes) -> bytes:
    """A file with a correct header and digest around any payload: only what is inside can be wrong."""
    digest = hashlib.sha256(payload).digest()
    return struct.pack("<8sI32sQ", base.MAGIC, base.CHECKPOINT_FORMAT, digest, len(payload)) + payload


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def good_bytes(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("ck") / "good.pt"
    save_checkpoint(path, _algo(), {"version": 3})
    return path.read_bytes()


def _variants(good: bytes, tmp: Path) -> dict[str, bytes]:
    a = _algo(train=False)
    no_model = _payload(a)
    del no_model["state"]["model"]
    nan = _payload(a)
    nan["state"]["model"]["policy.log_std"] = torch.full((2,), float("nan"))
    inf_moment = _payload(_algo())
    next(iter(inf_moment["state"]["optimizers"]["policy"]["state"].values()))["exp_avg_sq"].fill_(
        float("inf")
    )
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x10
    flipped_digest = bytearray(good)
    flipped_digest[20] ^= 0x01
    runs_code = {"format": base.CHECKPOINT_FORMAT, "state": _RunsCode(tmp / MARKER)}
    return {
        "empty": b"",
        "random bytes": os.urandom(4096),
        "foreign pickle (a dict of other keys)": pickle.dumps({"weights": [1, 2, 3]}),
        "pickle that runs code": pickle.dumps(runs_code),
        "torch file of other keys": _torch_bytes({"weights": torch.zeros(3)}),
        "torch file that runs code": _torch_bytes(runs_code),
        "code inside a valid digest": _envelope(_torch_bytes(runs_code)),
        "random payload inside a valid digest": _envelope(os.urandom(2048)),
        "missing keys": _envelope(_torch_bytes(no_model)),
        "missing top-level keys": _envelope(_torch_bytes({"format": base.CHECKPOINT_FORMAT, "algo": "iarl"})),
        "non-finite weights": _envelope(_torch_bytes(nan)),
        "non-finite optimizer moments": _envelope(_torch_bytes(inf_moment)),
        "bit-flipped payload": bytes(flipped),
        "bit-flipped digest": bytes(flipped_digest),
        "truncated": good[: len(good) - 100],
        "header only": good[:10],
        "appended bytes": good + b"\0" * 8,
    }


def test_every_corrupted_variant_raises_one_clear_line(tmp_path, good_bytes) -> None:
    for name, data in _variants(good_bytes, tmp_path).items():
        path = tmp_path / "checkpoints" / f"{name.replace(' ', '_')}.pt"
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(data)
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(path)
        msg = str(e.value)
        assert "\n" not in msg and len(msg) < 400, (name, msg)
        assert str(path) in msg and "move it away to start fresh, or restore a backup" in msg, (name, msg)
        assert isinstance(e.value, ValueError)  # what the learner and the offline evaluator catch
        assert not (tmp_path / MARKER).exists(), f"{name}: code in the checkpoint ran"


def test_the_messages_say_what_is_wrong(tmp_path, good_bytes) -> None:
    v = _variants(good_bytes, tmp_path)
    want = {
        "empty": "is empty",
        "random bytes": "not an iarl checkpoint",
        "bit-flipped payload": "corrupt (digest mismatch)",
        "bit-flipped digest": "corrupt (digest mismatch)",
        "missing keys": "missing state.model",
        "non-finite weights": "non-finite values in state.model.policy.log_std",
        "non-finite optimizer moments": "non-finite values in state.optimizers.policy",
        "truncated": "truncated",
        "code inside a valid digest": "unreadable",
    }
    for name, text in want.items():
        path = tmp_path / "x.pt"
        path.write_bytes(v[name])
        with pytest.raises(CheckpointError, match=None) as e:
            load_checkpoint(path)
        assert text in str(e.value), (name, str(e.value))


def test_good_checkpoint_round_trips_and_a_format_1_file_still_loads(tmp_path, good_bytes) -> None:
    path = tmp_path / "good.pt"
    path.write_bytes(good_bytes)
    ck = load_checkpoint(path)
    c = _algo(seed=5, train=False)
    c.load_state_dict(ck["state"])
    assert weights_digest(c.export_weights()) == weights_digest(_algo().export_weights())
    assert ck["extra"] == {"version": 3}
    legacy = _payload(_algo())
    legacy["format"] = 1
    torch.save(legacy, tmp_path / "old.pt")  # what format 1 wrote: a bare torch.save
    assert load_checkpoint(tmp_path / "old.pt")["state"]["iterations"] == 1


def test_a_full_disk_keeps_the_previous_checkpoint(tmp_path, monkeypatch) -> None:
    path = tmp_path / "checkpoints" / "latest.pt"
    a = _algo()
    save_checkpoint(path, a, {"version": 1})
    old = path.read_bytes()
    a.update(Batch.from_chunks(small_chunks(4, CFG, seed=9), CFG))

    def enospc(*args, **kw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    for target in ("replace", "fsync"):  # the rename, or the write's flush to disk
        with monkeypatch.context() as m:
            m.setattr(base.os, target, enospc)
            with pytest.raises(CheckpointWriteError) as e:
                save_checkpoint(path, a, {"version": 2})
        assert e.value.errno == errno.ENOSPC and isinstance(e.value, CheckpointError)
        msg = str(e.value)
        assert "\n" not in msg and "No space left on device" in msg and "previous checkpoint is kept" in msg
        assert path.read_bytes() == old
        assert load_checkpoint(path)["extra"] == {"version": 1}
        assert sorted(p.name for p in path.parent.iterdir()) == ["latest.pt"]  # no temp file left behind
    # a write that fails halfway through the payload
    real_save = torch.save

    def half_then_enospc(obj, f, *args, **kw):
        f.write(b"x" * 1000)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(base.torch, "save", half_then_enospc)
    with pytest.raises(CheckpointWriteError):
        save_checkpoint(path, a, {"version": 2})
    monkeypatch.setattr(base.torch, "save", real_save)
    assert path.read_bytes() == old and sorted(p.name for p in path.parent.iterdir()) == ["latest.pt"]
    # and the next save, with space again, goes through
    save_checkpoint(path, a, {"version": 2})
    assert load_checkpoint(path)["extra"] == {"version": 2}


def test_a_non_finite_state_is_never_saved(tmp_path) -> None:
    path = tmp_path / "latest.pt"
    a = _algo()
    save_checkpoint(path, a, {"version": 1})
    old = path.read_bytes()
    with torch.no_grad():
        a.policy.log_std.fill_(float("nan"))
    with pytest.raises(CheckpointError) as e:
        save_checkpoint(path, a, {"version": 2})
    assert "non-finite values in state.model.policy.log_std" in str(e.value) and "\n" not in str(e.value)
    with torch.no_grad():
        a.policy.log_std.fill_(0.0)
    with pytest.raises(CheckpointError):
        save_checkpoint(path, a, {"version": 2, "loss": float("inf")})  # extra is checked too
    a.beta = float("nan")
    with pytest.raises(CheckpointError, match="state.extra.beta"):
        save_checkpoint(path, a, {"version": 2})
    assert path.read_bytes() == old and sorted(p.name for p in tmp_path.iterdir()) == ["latest.pt"]


def test_a_missing_or_unreadable_path_is_a_checkpoint_error(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(tmp_path)  # a folder
