"""The wire codec: exact round trips of every schema, and rejection with the right reason (no network)."""

from __future__ import annotations

import logging

import msgpack
import numpy as np
import pytest

from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN
from iarl.metrics import Rejections
from iarl.trajectory import Chunk
from iarl.wire import codec, keys
from iarl.wire.codec import (
    Ack,
    EvalResult,
    ExpertQuery,
    ExpertReply,
    WireError,
    decode_ack,
    decode_chunk,
    decode_eval,
    decode_expert_query,
    decode_expert_reply,
    decode_weights,
    encode_ack,
    encode_chunk,
    encode_eval,
    encode_expert_query,
    encode_expert_reply,
    encode_weights,
    weights_hash,
)

HIDDEN = 16


def make_chunk(t: int = SEQ_LEN, *, window: int = 0, end: str | None = None, seed: int = 0) -> Chunk:
    rng = np.random.default_rng(seed)
    f32 = np.float32
    terminated = np.zeros(t, np.uint8)
    truncated = np.zeros(t, np.uint8)
    if end == "terminated":
        terminated[-1] = 1
    elif end == "truncated":
        truncated[-1] = 1
    # physically possible values (ChunkLimits): the stored action is a_ref where the expert flew, an LSTM
    # hidden state h lies in [-1, 1]
    g = (rng.random(t) < 0.3).astype(np.uint8)
    a_ref = rng.uniform(-1, 1, (t, 2)).astype(f32)
    state = rng.standard_normal((4, HIDDEN)).astype(f32)
    state[0::2] = np.tanh(state[0::2])
    return Chunk(
        actor="actor-0",
        episode=7,
        seq=123,
        version=4,
        scenario=42,
        t0=50,
        depth=rng.random((t, DEPTH_H, DEPTH_W), dtype=f32),
        features=rng.random((t, N_FEATURES), dtype=f32),
        action=np.where(g[:, None] == 1, a_ref, rng.standard_normal((t, 2)) * 3).astype(f32),
        a_ref=a_ref,
        g=g,
        reward=rng.standard_normal(t).astype(f32),
        terminated=terminated,
        truncated=truncated,
        logp=rng.standard_normal(t).astype(f32),
        next_depth=rng.random((DEPTH_H, DEPTH_W), dtype=f32),
        next_features=rng.random(N_FEATURES, dtype=f32),
        state=np.zeros((0, HIDDEN), f32) if window else state,
        context_depth=rng.random((window, DEPTH_H, DEPTH_W), dtype=f32),
        context_features=rng.random((window, N_FEATURES), dtype=f32),
    )


ARRAY_FIELDS = (
    "depth",
    "features",
    "action",
    "a_ref",
    "g",
    "reward",
    "terminated",
    "truncated",
    "logp",
    "sampled",
    "next_depth",
    "next_features",
    "state",
    "context_depth",
    "context_features",
)


def assert_same_chunk(a: Chunk, b: Chunk) -> None:
    for name in ("actor", "episode", "seq", "version", "scenario", "t0"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ARRAY_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y), name
        assert y.flags.writeable and y.flags.c_contiguous, name


def unpack(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


def repack(msg: dict) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def reason_of(fn, *args, **kw) -> str:
    with pytest.raises(WireError) as info:
        fn(*args, **kw)
    assert info.value.reason in codec.REASONS
    assert info.value.detail
    return info.value.reason


def tensors() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {
        "policy.conv0.weight": rng.standard_normal((16, 1, 5, 5)).astype(np.float32),
        "policy.conv0.bias": rng.standard_normal(16).astype(np.float32),
        "value.head.weight": rng.standard_normal((1, 128)).astype(np.float32),
    }


# --- round trips --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"t": 1},
        {"t": 9, "end": "terminated"},
        {"t": SEQ_LEN, "end": "truncated"},
        {"window": SEQ_LEN - 1},
    ],
)
def test_chunk_round_trip(kw: dict) -> None:
    chunk = make_chunk(**kw)
    data = encode_chunk(chunk)
    assert isinstance(data, bytes) and len(data) < codec.MAX_BYTES["traj"]
    back = decode_chunk(data, hidden=HIDDEN, known_actors={"actor-0"}, min_version=4, expect_actor="actor-0")
    assert_same_chunk(chunk, back)
    back.check(HIDDEN)


def test_weights_round_trip_and_hash() -> None:
    ts = tensors()
    data = encode_weights(9, ts)
    w = decode_weights(data, {k: v.shape for k, v in ts.items()}, min_version=9)
    assert w.version == 9 and w.hash == weights_hash(ts)
    assert set(w.tensors) == set(ts)
    for k, v in ts.items():
        assert w.tensors[k].dtype == np.float32 and np.array_equal(w.tensors[k], v)
    # the hash does not depend on dict order, and does depend on names, shapes and dtypes
    assert weights_hash(dict(reversed(list(ts.items())))) == weights_hash(ts)
    reshaped = {**ts, "policy.conv0.bias": ts["policy.conv0.bias"].reshape(4, 4)}
    assert weights_hash(reshaped) != weights_hash(ts)
    assert weights_hash(
        {**ts, "policy.conv0.bias": ts["policy.conv0.bias"].astype(np.float64)}
    ) != weights_hash(ts)
    renamed = {("x." + k): v for k, v in ts.items()}
    assert weights_hash(renamed) != weights_hash(ts)
    # big-endian input hashes as its little-endian equivalent
    assert weights_hash({k: v.astype(">f4") for k, v in ts.items()}) == weights_hash(ts)


def test_expert_round_trip() -> None:
    q = ExpertQuery(
        "actor-1",
        77,
        5,
        120,
        np.array([1.0, 2.5, 1.0]),
        np.array([0.1, 0.9, 0.0]),
        np.array([0.01, -0.02, 1.57]),
    )
    back = decode_expert_query(encode_expert_query(q), known_actors={"actor-1"})
    assert (back.actor, back.query_id, back.scenario, back.step) == ("actor-1", 77, 5, 120)
    for name in ("pos", "vel", "att"):
        assert getattr(back, name).dtype == np.float64
        assert np.array_equal(getattr(back, name), getattr(q, name))
    r = ExpertReply(77, 1, np.array([0.5, -1.0], np.float32), 0.875)
    back_r = decode_expert_reply(encode_expert_reply(r), query_id=77)
    assert (back_r.query_id, back_r.g, back_r.p) == (77, 1, 0.875)
    assert back_r.a_ref.dtype == np.float32 and np.array_equal(back_r.a_ref, r.a_ref)


def test_eval_round_trip() -> None:
    e = EvalResult(
        3, -12.5, 4.25, 0.125, 0.5, 0.25, 4, {"r_nt": [1.0, -2.0, 3.5, 0.0], "scene": [90, 91, 92, 93]}
    )
    back = decode_eval(encode_eval(e))
    assert back == EvalResult(
        3,
        -12.5,
        4.25,
        0.125,
        0.5,
        0.25,
        4,
        {"r_nt": [1.0, -2.0, 3.5, 0.0], "scene": [90.0, 91.0, 92.0, 93.0]},
    )
    assert decode_eval(encode_eval(EvalResult(1, 0.0, 0.0, 0.0, 0.0, 1.0, 10))).per_scene == {}


def test_ack_round_trip() -> None:
    seqs = [0, 1, 2, 3, 7, 9, 10, 11, 100]
    data = encode_ack("actor-0", seqs + [3, 2])  # duplicates are harmless
    ack = decode_ack(data, known_actors={"actor-0"})
    assert ack == Ack("actor-0", ((0, 3), (7, 7), (9, 11), (100, 100)))
    assert ack.seqs() == seqs and len(ack) == len(seqs) and 10 in ack and 8 not in ack
    assert unpack(data)["seqs"] == [[0, 3], 7, [9, 11], 100]
    # plain lists of ints are read too, overlaps are merged
    msg = unpack(data)
    msg["seqs"] = [5, 6, [1, 5], 6]
    assert decode_ack(repack(msg)).ranges == ((1, 6),)
    assert decode_ack(encode_ack("a", [])).seqs() == []


# --- rejections ---------------------------------------------------------------------------------------------------


def test_random_bytes_are_rejected() -> None:
    rng = np.random.default_rng(5)
    assert reason_of(decode_chunk, b"\xc1" + rng.bytes(500)) == "not_msgpack"  # 0xc1 is never valid msgpack
    assert reason_of(decode_chunk, b"") == "not_msgpack"
    for _ in range(200):
        data = rng.bytes(int(rng.integers(1, 2000)))
        for fn in (
            decode_chunk,
            decode_weights,
            decode_expert_query,
            decode_expert_reply,
            decode_eval,
            decode_ack,
            codec.decode_episode,
        ):
            assert reason_of(fn, data) in {"not_msgpack", "bad_schema", "oversized"}
    assert reason_of(decode_chunk, "not bytes") == "not_msgpack"
    assert reason_of(decode_chunk, repack([1, 2, 3])) == "bad_schema"  # valid msgpack, not a map
    # an extension type (a timestamp) in a field of the schema is refused as it is unpacked; under a name the
    # schema lacks it is never unpacked and the field is refused for its name
    assert (
        reason_of(decode_chunk, repack({"schema": "traj", "v": 1, "actor": msgpack.Timestamp(1, 0)}))
        == "not_msgpack"
    )
    assert (
        reason_of(decode_chunk, repack({"schema": "traj", "v": 1, "ts": msgpack.Timestamp(1, 0)}))
        == "unknown_field"
    )


def test_wrong_schema_and_version() -> None:
    data = encode_weights(1, tensors())
    assert reason_of(decode_chunk, data) == "bad_schema"
    assert reason_of(decode_weights, encode_chunk(make_chunk())) == "bad_schema"
    for v in (2, 0, "1", True, None):
        msg = unpack(data)
        msg["v"] = v
        assert reason_of(decode_weights, repack(msg)) == "bad_version", v
    msg = unpack(data)
    del msg["schema"]
    assert reason_of(decode_weights, repack(msg)) == "bad_schema"


def _mutated_chunk(mutate) -> bytes:
    msg = unpack(encode_chunk(make_chunk()))
    mutate(msg)
    return repack(msg)


def _set_array(msg: dict, name: str, arr: np.ndarray, dtype: str | None = None) -> None:
    msg[name] = {"dtype": dtype or str(arr.dtype), "shape": list(arr.shape), "data": arr.tobytes()}


def test_chunk_rejections() -> None:
    t = SEQ_LEN
    cases = {
        "missing_field": lambda m: m.pop("logp"),
        "bad_shape": lambda m: _set_array(m, "depth", np.zeros((t, DEPTH_H, DEPTH_W - 1), np.float32)),
        "bad_dtype": lambda m: _set_array(m, "depth", np.zeros((t, DEPTH_H, DEPTH_W), np.float64)),
        "non_finite": lambda m: _set_array(m, "reward", np.full(t, np.nan, np.float32)),
        "bad_value": lambda m: m.update(seq=-1),
    }
    for want, mutate in cases.items():
        assert reason_of(decode_chunk, _mutated_chunk(mutate)) == want, want

    def bad_bytes(m: dict) -> None:
        m["depth"]["data"] = m["depth"]["data"][:-4]  # shape says more than the bytes hold

    assert reason_of(decode_chunk, _mutated_chunk(bad_bytes)) == "bad_shape"
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: m["g"].update(dtype="object"))) == "bad_dtype"
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: m["g"].update(dtype="bool"))) == "bad_dtype"
    # steps beyond SEQ_LEN, or arrays whose lengths disagree
    long = np.zeros(SEQ_LEN + 1, np.float32)
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: _set_array(m, "reward", long))) == "bad_shape"
    assert (
        reason_of(decode_chunk, _mutated_chunk(lambda m: _set_array(m, "logp", np.zeros(t - 1, np.float32))))
        == "bad_shape"
    )
    # values the Chunk contract forbids
    nan_depth = np.zeros((t, DEPTH_H, DEPTH_W), np.float32)
    nan_depth[3, 4, 5] = np.inf
    assert (
        reason_of(decode_chunk, _mutated_chunk(lambda m: _set_array(m, "depth", nan_depth))) == "non_finite"
    )
    g2 = np.full(t, 2, np.uint8)
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: _set_array(m, "g", g2))) == "out_of_range"
    a_ref = np.full((t, 2), 1.5, np.float32)
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: _set_array(m, "a_ref", a_ref))) == "out_of_range"
    mid_end = np.zeros(t, np.uint8)
    mid_end[2] = 1
    assert (
        reason_of(decode_chunk, _mutated_chunk(lambda m: _set_array(m, "terminated", mid_end))) == "bad_value"
    )
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: m.update(episode=True))) == "bad_value"
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: m.update(actor="a/b"))) == "bad_value"
    assert reason_of(decode_chunk, _mutated_chunk(lambda m: m.update(actor="*"))) == "bad_value"
    # LSTM state of another width than the model's
    assert reason_of(decode_chunk, encode_chunk(make_chunk()), hidden=HIDDEN + 1) == "bad_shape"
    ctx = np.full((2, DEPTH_H, DEPTH_W), np.nan, np.float32)

    def nan_context(m: dict) -> None:
        _set_array(m, "context_depth", ctx)
        _set_array(m, "context_features", np.zeros((2, N_FEATURES), np.float32))

    assert reason_of(decode_chunk, _mutated_chunk(nan_context)) == "non_finite"


def test_chunk_actor_version_checks() -> None:
    data = encode_chunk(make_chunk())
    assert reason_of(decode_chunk, data, known_actors={"actor-1", "actor-2"}) == "unknown_actor"
    assert reason_of(decode_chunk, data, expect_actor="actor-1") == "bad_value"  # key and content disagree
    assert reason_of(decode_chunk, data, min_version=5) == "stale"
    assert decode_chunk(data, min_version=4).version == 4


def test_oversized() -> None:
    big = b"\x00" * (codec.MAX_BYTES["traj"] + 1)
    assert reason_of(decode_chunk, big) == "oversized"
    # a small schema cannot carry a large binary even inside its byte limit... and over it
    q = unpack(encode_expert_query(ExpertQuery("a", 1, 0, 0, np.zeros(3), np.zeros(3), np.zeros(3))))
    q["pos"]["data"] = b"\x00" * 5000
    assert reason_of(decode_expert_query, repack(q)) == "oversized"
    # msgpack container limits: a map with too many entries
    msg = unpack(encode_chunk(make_chunk()))
    msg.update({f"junk{i}": i for i in range(100)})
    assert reason_of(decode_chunk, repack(msg)) == "oversized"
    with pytest.raises(ValueError, match="over the"):
        encode_eval(EvalResult(1, 0, 0, 0, 0, 0, 60_000, {"r_nt": [0.0] * 60_000, "x": [0.0] * 60_000}))


def test_weights_rejections() -> None:
    ts = tensors()
    shapes = {k: v.shape for k, v in ts.items()}
    data = encode_weights(3, ts)

    # tampered contents, declared hash unchanged
    msg = unpack(data)
    raw = bytearray(msg["tensors"]["policy.conv0.bias"]["data"])
    raw[0] ^= 0xFF
    msg["tensors"]["policy.conv0.bias"]["data"] = bytes(raw)
    assert reason_of(decode_weights, repack(msg)) == "bad_hash"
    msg = unpack(data)
    msg["hash"] = "0" * 64
    assert reason_of(decode_weights, repack(msg)) == "bad_hash"

    # shapes or names other than the model's
    wrong = {**shapes, "value.head.weight": (2, 128)}
    assert reason_of(decode_weights, data, wrong) == "bad_shape"
    assert reason_of(decode_weights, data, {**shapes, "value.head.bias": (1,)}) == "bad_shape"
    assert (
        reason_of(decode_weights, data, {k: v for k, v in shapes.items() if k != "value.head.weight"})
        == "bad_shape"
    )

    # non-float32 tensors, NaN, stale versions
    msg = unpack(data)
    _set_array(msg["tensors"], "policy.conv0.bias", np.zeros(16, np.float64))
    assert reason_of(decode_weights, repack(msg)) == "bad_dtype"
    msg = unpack(data)  # encode_weights refuses NaN: build it by hand, as a forger would
    _set_array(msg["tensors"], "policy.conv0.bias", np.full(16, np.nan, np.float32))
    assert reason_of(decode_weights, repack(msg)) == "non_finite"
    assert reason_of(decode_weights, data, min_version=4) == "stale"
    msg = unpack(data)
    msg["tensors"] = {}
    assert reason_of(decode_weights, repack(msg)) == "bad_value"


def test_expert_eval_ack_rejections() -> None:
    q = encode_expert_query(ExpertQuery("actor-0", 1, 2, 3, np.zeros(3), np.zeros(3), np.zeros(3)))
    assert reason_of(decode_expert_query, q, known_actors={"other"}) == "unknown_actor"
    m = unpack(q)
    _set_array(m, "pos", np.zeros(2))
    assert reason_of(decode_expert_query, repack(m)) == "bad_shape"
    m = unpack(q)
    _set_array(m, "vel", np.array([0.0, np.nan, 0.0]))
    assert reason_of(decode_expert_query, repack(m)) == "non_finite"

    r = encode_expert_reply(ExpertReply(5, 0, np.zeros(2, np.float32), 0.1))
    assert reason_of(decode_expert_reply, r, query_id=6) == "stale"
    for field, value, want in (
        ("g", 2, "bad_value"),
        ("p", 1.5, "bad_value"),
        ("p", float("nan"), "non_finite"),
    ):
        m = unpack(r)
        m[field] = value
        assert reason_of(decode_expert_reply, repack(m)) == want, field
    m = unpack(r)
    _set_array(m, "a_ref", np.array([0.0, 2.0], np.float32))
    assert reason_of(decode_expert_reply, repack(m)) == "bad_value"

    e = encode_eval(EvalResult(1, 0.0, 0.0, 0.0, 0.0, 0.0, 2, {"r_nt": [1.0, 2.0]}))
    for field, value, want in (
        ("success_rate_nt", 1.5, "bad_value"),
        ("r_nt", float("inf"), "non_finite"),
        ("n_scenes", 0, "bad_value"),
        ("per_scene", {"r_nt": [1.0]}, "bad_shape"),
        ("per_scene", {"r_nt": [1.0, float("nan")]}, "non_finite"),
    ):
        m = unpack(e)
        m[field] = value
        assert reason_of(decode_eval, repack(m)) == want, field
    m = unpack(e)
    del m["r_iat"]
    assert reason_of(decode_eval, repack(m)) == "missing_field"

    a = encode_ack("actor-0", [1, 2])
    assert reason_of(decode_ack, a, known_actors={"x"}) == "unknown_actor"
    for seqs, want in (
        ([[5, 1]], "bad_value"),
        ([-1], "bad_value"),
        ([[0, 2**40]], "oversized"),
        (["x"], "bad_value"),
    ):
        m = unpack(a)
        m["seqs"] = seqs
        assert reason_of(decode_ack, repack(m)) == want, seqs


def test_encoders_refuse_bad_input() -> None:
    with pytest.raises(ValueError):
        encode_chunk(make_chunk(t=SEQ_LEN + 1))
    bad = make_chunk()
    bad.actor = "no/slashes"
    with pytest.raises(ValueError):
        encode_chunk(bad)
    with pytest.raises(ValueError):
        encode_weights(1, {"bad name!": np.zeros(2, np.float32)})
    with pytest.raises(ValueError):
        encode_expert_reply(ExpertReply(1, 3, np.zeros(2, np.float32), 0.5))
    with pytest.raises(ValueError):
        codec.encode_array(np.zeros(3, np.complex64))


# --- keys and metrics ---------------------------------------------------------------------------------------------


def test_keys() -> None:
    assert keys.traj("run-1", "actor_0") == "iarl/run-1/traj/actor_0"
    assert keys.traj_all("r") == "iarl/r/traj/*"
    assert keys.weights("r") == "iarl/r/weights"
    assert keys.weights_latest("r") == "iarl/r/weights/latest"
    assert keys.expert("r", "a") == "iarl/r/expert/a"
    assert keys.eval_results("r") == "iarl/r/eval"
    assert keys.ack("r", "a") == "iarl/r/ack/a"
    assert keys.alive("r", "learner", "main") == "iarl/r/alive/learner/main"
    assert keys.alive_all("r", "actor") == "iarl/r/alive/actor/*"
    assert keys.actor_of_traj_key("r", "iarl/r/traj/a7") == "a7"
    assert keys.actor_of_ack_key("r", "iarl/r/ack/a7") == "a7"
    assert keys.parse_alive_key("r", "iarl/r/alive/actor/a7") == ("actor", "a7")
    for bad in ("", "a/b", "*", "**", "a b", "a.b", "$*", "x" * 65, None, 3, "é"):
        with pytest.raises(ValueError, match="invalid"):
            keys.traj("run", bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="invalid run name"):
            keys.weights(bad)  # type: ignore[arg-type]
    keys.check_name("x" * 64)
    for bad_key in ("iarl/other/traj/a", "iarl/r/traj/a/b", "iarl/r/traj/*"):
        with pytest.raises(ValueError):
            keys.actor_of_traj_key("r", bad_key)


def test_rejections_count_and_log_once(caplog: pytest.LogCaptureFixture) -> None:
    rej = Rejections("traj-test")
    with caplog.at_level(logging.WARNING):
        for _ in range(5):
            try:
                decode_chunk(b"\xc1")
            except WireError as e:
                rej.count(e)
        rej.reject("bad_shape", "depth: wrong")
        rej.reject("bad_shape", "depth: wrong again")
    assert rej.counts == {"not_msgpack": 5, "bad_shape": 2} and rej.total == 7
    lines = [r.getMessage() for r in caplog.records if "traj-test" in r.getMessage()]
    assert len(lines) == 2 and "not_msgpack" in lines[0] and "bad_shape" in lines[1]
    again = Rejections("traj-test")  # a second instance reuses the same counter, no duplicate-metric error
    again.reject("bad_shape", "x")
    from prometheus_client import REGISTRY

    assert REGISTRY.get_sample_value("iarl_rejected_total", {"kind": "traj-test", "reason": "bad_shape"}) == 3


def _fuzz_values(rng: np.random.Generator) -> list:
    return [
        None,
        True,
        -1,
        2**63,
        -(2**63),
        1.5,
        float("nan"),
        float("inf"),
        "",
        "x" * 200,
        b"\x00" * int(rng.integers(0, 64)),
        [],
        [1, "a", None],
        {},
        {b"k": 1},
        {"dtype": "float32", "shape": [2**31, 2**31], "data": b""},
        {"dtype": "float32", "shape": [-1], "data": b""},
        {"dtype": "float32", "shape": "3", "data": b"\x00" * 12},
        {"dtype": "float32", "shape": [3], "data": "abc"},
    ]


def _mutate(obj, rng: np.random.Generator, values: list):
    """A copy of `obj` with one random leaf (or container) replaced by a hostile value."""
    if isinstance(obj, dict) and obj and rng.random() < 0.8:
        out = dict(obj)
        k = list(out)[int(rng.integers(len(out)))]
        if rng.random() < 0.1:
            del out[k]
        else:
            out[k] = _mutate(out[k], rng, values)
        return out
    if isinstance(obj, list) and obj and rng.random() < 0.8:
        out = list(obj)
        i = int(rng.integers(len(out)))
        out[i] = _mutate(out[i], rng, values)
        return out
    return values[int(rng.integers(len(values)))]


def test_fuzzed_messages_raise_only_wire_errors() -> None:
    """Hostile field values never escape as anything but WireError (the receiver's loop keeps going)."""
    rng = np.random.default_rng(11)
    values = _fuzz_values(rng)
    cases = [
        (encode_chunk(make_chunk(t=3)), lambda b: decode_chunk(b, hidden=HIDDEN, known_actors={"actor-0"})),
        (
            encode_weights(1, tensors()),
            lambda b: decode_weights(b, {k: v.shape for k, v in tensors().items()}),
        ),
        (
            encode_expert_query(ExpertQuery("a", 1, 0, 0, np.zeros(3), np.zeros(3), np.zeros(3))),
            decode_expert_query,
        ),
        (encode_expert_reply(ExpertReply(1, 0, np.zeros(2, np.float32), 0.5)), decode_expert_reply),
        (encode_eval(EvalResult(1, 0.0, 0.0, 0.0, 0.0, 0.0, 2, {"r": [1.0, 2.0]})), decode_eval),
        (encode_ack("a", [1, 2, 5]), decode_ack),
        (
            codec.encode_episode(codec.EpisodeEnd("a", 1, 2, 3, 40, 5, True, False, False, -1.5)),
            lambda b: codec.decode_episode(b, expect_actor="a"),
        ),
    ]
    for data, decode in cases:
        base = unpack(data)
        for _ in range(300):
            try:
                decode(repack(_mutate(base, rng, values)))
            except WireError as e:
                assert e.reason in codec.REASONS


def test_non_finite_weights_are_never_encoded() -> None:
    t = tensors()
    name = next(iter(t))
    t[name] = np.array(t[name], np.float32)
    t[name].reshape(-1)[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        encode_weights(1, t)
