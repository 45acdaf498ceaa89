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
    load_checkpoint,
    make_algorithm,
    save_checkpoint,
)
from iarl.algos import checkpoint as ckpt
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
        "format": ckpt.CHECKPOINT_FORMAT,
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
    return struct.pack("<8sI32sQ", ckpt.MAGIC, ckpt.CHECKPOINT_FORMAT, digest, len(payload)) + payload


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
    runs_code = {"format": ckpt.CHECKPOINT_FORMAT, "state": _RunsCode(tmp / MARKER)}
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
        "missing top-level keys": _envelope(_torch_bytes({"format": ckpt.CHECKPOINT_FORMAT, "algo": "iarl"})),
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
            m.setattr(ckpt.os, target, enospc)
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

    monkeypatch.setattr(ckpt.torch, "save", half_then_enospc)
    with pytest.raises(CheckpointWriteError):
        save_checkpoint(path, a, {"version": 2})
    monkeypatch.setattr(ckpt.torch, "save", real_save)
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


# --- fields that are wrong inside a valid digest (issue 30) --------------------------------------------------------
#
# Each row: a file whose header and digest are right, written from a trained algorithm's state with one field
# changed. Every one must be refused by restore_checkpoint with one line naming that field, before the algorithm
# is touched; before these checks, some ended in a traceback at load, others at the first update, and some
# (versions -5 and 2**63) were resumed.

LEARNER_EXTRA = {
    "version": 3,
    "frames_total": 400,
    "algo": "iarl",
    "run": "test",
    "consumed": {"a0": [[0, 9], [12, 15]], "a1": [[4, 4]]},
}
# the policy's first parameter (log_std): the algorithm is trained, so it has moments
MOMENT = "state.optimizers.policy.state.0"


def _set(*keys, value):
    def mutate(p: dict) -> None:
        node = p
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return mutate


def _drop(*keys):
    def mutate(p: dict) -> None:
        node = p
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]

    return mutate


def _policy_opt(p: dict) -> dict:
    return p["state"]["optimizers"]["policy"]


def _reshape_moment(p: dict) -> None:
    m = _policy_opt(p)["state"][0]
    m["exp_avg"] = torch.zeros(m["exp_avg"].numel() + 1)


def _second_group(p: dict) -> None:
    groups = _policy_opt(p)["param_groups"]
    groups.append({**groups[0], "params": [groups[0]["params"].pop()]})


def _fewer_params(p: dict) -> None:
    opt = _policy_opt(p)
    last = opt["param_groups"][0]["params"].pop()
    opt["state"].pop(last, None)


def _wider_log_std(p: dict) -> None:
    p["state"]["model"]["policy.log_std"] = torch.zeros(3)


BAD_FIELDS = [
    # the learner's extra
    ("version missing", _drop("extra", "version"), "missing extra.version"),
    ("frames_total missing", _drop("extra", "frames_total"), "missing extra.frames_total"),
    ("version a string", _set("extra", "version", value="abc"), "extra.version = 'abc'"),
    ("version negative", _set("extra", "version", value=-5), "extra.version = -5"),
    ("version 2**63", _set("extra", "version", value=2**63), f"extra.version = {2**63}"),
    ("version 2**53", _set("extra", "version", value=2**53), f"extra.version = {2**53}"),
    ("version a float", _set("extra", "version", value=3.0), "extra.version = 3.0"),
    ("version a bool", _set("extra", "version", value=True), "extra.version = True"),
    ("version a tensor", _set("extra", "version", value=torch.tensor(3)), "extra.version = a () int64 tensor"),
    ("frames_total negative", _set("extra", "frames_total", value=-1), "extra.frames_total = -1"),
    ("consumed a string", _set("extra", "consumed", value="x"), "extra.consumed = 'x'"),
    ("consumed a list", _set("extra", "consumed", value=[[0, 3]]), "extra.consumed = a list: not a dict"),
    ("consumed actor not a name", _set("extra", "consumed", value={7: [[0, 1]]}), "extra.consumed key = 7"),
    ("consumed ranges a string", _set("extra", "consumed", "a0", value="0-9"), "extra.consumed.'a0' = '0-9'"),
    ("consumed range reversed", _set("extra", "consumed", "a0", value=[[5, 2]]), "extra.consumed.'a0'.0 = [5, 2]"),
    ("consumed seq negative", _set("extra", "consumed", "a0", value=[[-1, 2]]), "extra.consumed.'a0'.0 = [-1, 2]"),
    ("consumed seq 2**64", _set("extra", "consumed", "a0", value=[[0, 2**64]]), "extra.consumed.'a0'.0"),
    ("consumed range of 3", _set("extra", "consumed", "a0", value=[[0, 1, 2]]), "extra.consumed.'a0'.0 = [0, 1, 2]"),
    ("consumed ranges out of order", _set("extra", "consumed", "a0", value=[[5, 9], [0, 2]]), "extra.consumed.'a0'.1"),
    ("consumed ranges overlapping", _set("extra", "consumed", "a0", value=[[0, 9], [9, 12]]), "extra.consumed.'a0'.1"),
    ("consumed too many seqs", _set("extra", "consumed", "a0", value=[[0, 2**40]]), "extra.consumed holds more than"),
    ("run not a name", _set("extra", "run", value=5), "extra.run = 5"),
    ("algo in extra not a name", _set("extra", "algo", value=["iarl"]), "extra.algo = ['iarl']"),
    # the algorithm's counters and generator
    ("iterations negative", _set("state", "iterations", value=-1), "state.iterations = -1"),
    ("frames a string", _set("state", "frames", value="x"), "state.frames = 'x'"),
    ("rejected_batches 2**63", _set("state", "rejected_batches", value=2**63), "state.rejected_batches"),
    ("generator of floats", _set("state", "generator", value=torch.zeros(5056)), "state.generator is a (5056,)"),
    ("generator too short", _set("state", "generator", value=torch.zeros(8, dtype=torch.uint8)), "state.generator"),
    ("algo not a name", _set("algo", value=7), "algo = 7"),
    # optimizers, against the algorithm's
    ("moment of another shape", _reshape_moment, f"{MOMENT}.exp_avg is (3,), its parameter (2,)"),
    ("moment missing", _drop("state", "optimizers", "policy", "state", 0, "exp_avg_sq"), f"{MOMENT}.exp_avg_sq"),
    ("moment of integers", _set("state", "optimizers", "policy", "state", 0, "exp_avg", value=torch.zeros(2, dtype=torch.int64)), f"{MOMENT}.exp_avg"),
    ("step a string", _set("state", "optimizers", "policy", "state", 0, "step", value="x"), f"{MOMENT}.step = 'x'"),
    ("step negative", _set("state", "optimizers", "policy", "state", 0, "step", value=torch.tensor(-1.0)), f"{MOMENT}.step"),
    ("step a vector", _set("state", "optimizers", "policy", "state", 0, "step", value=torch.ones(2)), f"{MOMENT}.step"),
    ("moments of an unknown parameter", lambda p: _policy_opt(p)["state"].__setitem__(99, {}), "state.optimizers.policy.state key = 99"),
    ("two param groups", _second_group, "state.optimizers.policy.param_groups has 2 groups, the optimizer 1"),
    ("a parameter fewer", _fewer_params, "state.optimizers.policy.param_groups.0.params has"),
    ("param_groups not a list", _set("state", "optimizers", "policy", "param_groups", value={}), "state.optimizers.policy.param_groups"),
    ("lr a string", _set("state", "optimizers", "policy", "param_groups", 0, "lr", value="fast"), "state.optimizers.policy.param_groups.0.lr = 'fast'"),
    ("lr negative", _set("state", "optimizers", "policy", "param_groups", 0, "lr", value=-1e-3), "param_groups.0.lr = -0.001"),
    ("betas one number", _set("state", "optimizers", "policy", "param_groups", 0, "betas", value=(0.9,)), "param_groups.0.betas = (0.9,)"),
    ("amsgrad a string", _set("state", "optimizers", "policy", "param_groups", 0, "amsgrad", value="yes"), "param_groups.0.amsgrad = 'yes'"),
    ("an optimizer missing", _drop("state", "optimizers", "value"), "state.optimizers has 'policy', iarl's are 'policy', 'value'"),
    # the model and the algorithm state, against the algorithm's
    ("weights of another shape", _wider_log_std, "state.model.policy.log_std is a (3,) float32 tensor"),
    ("weights missing", _drop("state", "model", "policy.log_std"), "missing state.model.policy.log_std"),
    ("weights unexpected", _set("state", "model", "policy.extra", value=torch.zeros(1)), "unexpected state.model.'policy.extra'"),
    ("beta a string", _set("state", "extra", "beta", value="high"), "state.extra.beta = 'high'"),
    ("beta missing", _drop("state", "extra", "beta"), "missing state.extra.beta"),
    ("value_norm not a dict", _set("state", "extra", "value_norm", value=1.0), "state.extra.value_norm = 1.0"),
    ("value_norm count a string", _set("state", "extra", "value_norm", "count", value="n"), "state.extra.value_norm.count = 'n'"),
    ("state of another algorithm", lambda p: p.update(algo="ppo") or p["state"].update(name="ppo"), "is of algorithm 'ppo', not 'iarl'"),
]  # fmt: skip


@pytest.fixture(scope="module")
def trained_payload() -> dict:
    a = _algo()
    return {"format": ckpt.CHECKPOINT_FORMAT, "algo": a.name, "state": a.state_dict(), "extra": LEARNER_EXTRA}


def _bad_file(tmp_path: Path, payload: dict, mutate) -> Path:
    import copy

    p = copy.deepcopy(payload)
    mutate(p)
    path = tmp_path / "checkpoints" / "latest.pt"
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(_envelope(_torch_bytes(p)))
    return path


@pytest.mark.parametrize(("mutate", "field"), [r[1:] for r in BAD_FIELDS], ids=[r[0] for r in BAD_FIELDS])
def test_a_bad_field_inside_a_valid_digest_is_one_line_naming_it(
    tmp_path, trained_payload, mutate, field
) -> None:
    path = _bad_file(tmp_path, trained_payload, mutate)
    fresh = _algo(seed=5, train=False)
    before = weights_digest(fresh.export_weights())
    with pytest.raises(CheckpointError) as e:
        ckpt.restore_checkpoint(path, fresh, require_extra=("version", "frames_total"))
    msg = str(e.value)
    assert field in msg, msg
    assert "\n" not in msg and len(msg) < 400 and str(path) in msg, msg
    assert "move it away to start fresh" in msg, msg
    assert weights_digest(fresh.export_weights()) == before  # refused before anything was loaded


def test_the_good_payload_of_that_table_restores_and_trains_on(tmp_path, trained_payload) -> None:
    path = _bad_file(tmp_path, trained_payload, lambda p: None)
    fresh = _algo(seed=5, train=False)
    ck = ckpt.restore_checkpoint(path, fresh, require_extra=("version", "frames_total"))
    assert ck["extra"] == LEARNER_EXTRA and fresh.iterations == 1
    assert weights_digest(fresh.export_weights()) == weights_digest(_algo().export_weights())
    stats = fresh.update(Batch.from_chunks(small_chunks(4, CFG, seed=3), CFG))
    assert stats["trained"] == 1.0 and fresh.iterations == 2


def test_field_checks_that_need_no_algorithm_apply_to_every_reader(tmp_path, trained_payload) -> None:
    # load_checkpoint alone (iarl eval, the scripts) checks types and ranges; the model alone when given it
    path = _bad_file(tmp_path, trained_payload, _set("extra", "version", value=-5))
    with pytest.raises(CheckpointError, match=r"extra\.version = -5"):
        load_checkpoint(path)
    path = _bad_file(tmp_path, trained_payload, _wider_log_std)
    assert load_checkpoint(path)["state"]["model"]["policy.log_std"].shape == (3,)  # no model: nothing to fit
    with pytest.raises(CheckpointError, match=r"state\.model\.policy\.log_std is a \(3,\)"):
        load_checkpoint(path, model=_algo(train=False).model)


def test_a_folder_a_dangling_symlink_or_a_pipe_is_not_a_checkpoint(tmp_path) -> None:
    folder = tmp_path / "folder.pt"
    folder.mkdir()
    dangling = tmp_path / "dangling.pt"
    dangling.symlink_to(tmp_path / "gone.pt")
    pipe = tmp_path / "pipe.pt"
    os.mkfifo(pipe)  # read_bytes on it would block forever
    for path, text in ((folder, "a folder"), (dangling, "a symlink to"), (pipe, "not a regular file")):
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(path)
        assert text in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value), str(e.value)


# --- the processes that load checkpoints: one line and exit 2 ------------------------------------------------------
#
# The learner and `iarl eval` run as real processes (python -m iarl.cli), given a full-size checkpoint from the
# learner's own configuration with one field wrong; each must exit 2 with the same one line, before any Zenoh.

PROCESS_S = 120.0  # a refusal comes within seconds (torch's import); this bounds a machine under load
LEARNER_CASES = (
    "version missing",
    "version a string",
    "version negative",
    "version 2**63",
    "consumed a string",
    "moment of another shape",
)
EVAL_CASES = ("version a string", "weights of another shape")
_BY_NAME = {r[0]: r[1:] for r in BAD_FIELDS}
# pybullet prints this at import (C code, not a logger), wherever the CLI's imports reach the simulator
_LIBRARY_BANNERS = ("pybullet build time:",)


@pytest.fixture(scope="module")
def learner_payload() -> dict:
    """A trained checkpoint's payload for what `iarl learner --preset smoke` builds (the full-size model)."""
    from iarl.algos.batch import synthetic_chunks
    from iarl.config import ModelConfig
    from services.learner.main import algo_config, build_parser

    cfg = algo_config(build_parser().parse_args(["--preset", "smoke"]))[0]
    a = make_algorithm("iarl", ModelConfig(), cfg, seed=0)
    chunks = synthetic_chunks(4, cfg, hidden=ModelConfig().lstm_hidden, episode_len=40, seed=0)
    assert a.update(Batch.from_chunks(chunks, cfg))["trained"] == 1.0  # so the optimizers have moments
    return {"format": ckpt.CHECKPOINT_FORMAT, "algo": a.name, "state": a.state_dict(), "extra": LEARNER_EXTRA}


def _run_iarl(argv: list[str], tmp_path: Path) -> tuple[int, list[str]]:
    """Exit code and output lines (stdout and stderr together, library banners left out) of `iarl ARGV`, killed
    by its PID past PROCESS_S."""
    from cluster_util import Proc

    p = Proc(argv[0], argv, tmp_path)
    try:
        rc = p.proc.wait(timeout=PROCESS_S)
    finally:
        p.stop(timeout=10)  # SIGTERM then SIGKILL, by PID; nothing when it has exited
    lines = [ln for ln in p.text().splitlines() if ln.strip() and not ln.startswith(_LIBRARY_BANNERS)]
    return rc, lines


def _assert_one_line(rc: int, lines: list[str], prefix: str, *needles: str) -> None:
    assert rc == 2, (rc, lines)
    assert len(lines) == 1 and lines[0].startswith(prefix), lines
    assert all(n in lines[0] for n in needles), (needles, lines)
    assert "Traceback" not in lines[0]


@pytest.mark.slow
@pytest.mark.parametrize("case", LEARNER_CASES)
def test_the_learner_given_a_bad_field_exits_2_with_one_line(tmp_path, learner_payload, case) -> None:
    mutate, field = _BY_NAME[case]
    path = _bad_file(tmp_path, learner_payload, mutate)
    rc, lines = _run_iarl(
        ["learner", "--preset", "smoke", "--threads", "1", "--run-dir", str(tmp_path)], tmp_path
    )
    _assert_one_line(rc, lines, f"iarl learner: error: checkpoint {path} is ", field, "move it away")


@pytest.mark.slow
@pytest.mark.parametrize(
    "what", ["a folder", "a dangling symlink", "a file in place of the checkpoints folder"]
)
def test_the_learner_does_not_start_fresh_over_what_is_not_a_checkpoint(tmp_path, what) -> None:
    folder = tmp_path / "checkpoints"
    if what == "a folder":
        (folder / "latest.pt").mkdir(parents=True)
        needle = "cannot be read (a folder, not a checkpoint file)"
    elif what == "a dangling symlink":
        folder.mkdir()
        (folder / "latest.pt").symlink_to(tmp_path / "gone.pt")
        needle = "which does not exist"
    else:
        folder.write_text("")
        needle = f"{folder} is not a folder"
    rc, lines = _run_iarl(
        ["learner", "--preset", "smoke", "--threads", "1", "--run-dir", str(tmp_path)], tmp_path
    )
    _assert_one_line(rc, lines, "iarl learner: error: ", needle)
    assert not (tmp_path / "versions.jsonl").exists()  # it did not start


@pytest.mark.slow
@pytest.mark.parametrize("case", EVAL_CASES)
def test_iarl_eval_given_a_bad_field_exits_2_with_the_same_line(tmp_path, learner_payload, case) -> None:
    mutate, field = _BY_NAME[case]
    path = _bad_file(tmp_path, learner_payload, mutate)
    rc, lines = _run_iarl(["eval", str(path), "--scenes", "1"], tmp_path)
    _assert_one_line(rc, lines, f"iarl eval: error: checkpoint {path} is ", field, "move it away")
