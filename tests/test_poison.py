"""A learner that bad data cannot break: physically bounded chunk values, unknown fields refused before they are
built, a clamped PPO ratio, and updates that roll back when they would leave a NaN or an infinity anywhere."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import tracemalloc

import msgpack
import numpy as np
import pytest
import torch
from algo_util import SMALL, small_batch, small_cfg, small_chunks

from iarl.algos import iarl as iarl_mod
from iarl.algos import make_algorithm
from iarl.algos.batch import Batch
from iarl.config import ACTION_DIM, DEPTH_H, DEPTH_W, SimConfig
from iarl.metrics import Rejections
from iarl.sim.env import base_reward
from iarl.trajectory import (
    BASE_REWARD_MAX,
    LOGP_MAX,
    LOGP_MIN,
    SIGMA_MAX,
    SIGMA_MIN,
    ChunkLimits,
)
from iarl.wire import codec
from iarl.wire.codec import WireError, decode_chunk, encode_chunk

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def reason_of(data: bytes, **kw) -> str:
    with pytest.raises(WireError) as e:
        decode_chunk(data, hidden=SMALL.lstm_hidden, **kw)
    return e.value.reason


def _mutated(mutate) -> bytes:
    """A valid chunk message with one array changed (the codec is bypassed at the sender, as an attacker would)."""
    msg = msgpack.unpackb(encode_chunk(small_chunks(1)[0]), raw=False)
    arrays = {k: np.frombuffer(v["data"], v["dtype"]).reshape(v["shape"]).copy() for k, v in _arrays(msg)}
    mutate(arrays)
    for k, a in arrays.items():
        msg[k] = codec.encode_array(a)
    return msgpack.packb(msg, use_bin_type=True)


def _arrays(msg: dict):
    return [(k, v) for k, v in msg.items() if isinstance(v, dict) and "dtype" in v]


# --- the bounds --------------------------------------------------------------------------------------------------


def test_reward_bounds_cover_what_the_env_can_produce_and_follow_the_config() -> None:
    v = np.linspace(-2.0, 2.0, 401)
    best = max(
        base_reward(0.0, vy, 5.0, 0.0, (5.0, 11.0)) for vy in v
    )  # v_d = v: flying straight at the goal
    assert best == pytest.approx(7.0) and best <= BASE_REWARD_MAX
    assert min(base_reward(vx, vy, 5.0, 0.0, (5.0, 11.0)) for vx in v[::20] for vy in v[::20]) == 0.0
    lim = ChunkLimits.from_config(SimConfig())
    # a collision (r - 25) by an intervened step stored as r_mix (- b) is still inside, with margin
    assert lim.reward_min < 0.0 - 25.0 - 5.0 and lim.reward_max > 7.0
    assert lim.reward_min >= -32.0 and lim.reward_max <= 9.0  # and not much wider
    harsher = ChunkLimits.from_config(dataclasses.replace(SimConfig(), collision_penalty=100.0))
    assert harsher.reward_min < -105.0


def test_logp_bounds_hold_every_sample_of_the_gaussian_head() -> None:
    rng = np.random.default_rng(0)
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    for log_sigma in np.linspace(math.log(SIGMA_MIN), math.log(SIGMA_MAX), 9):
        z = rng.standard_normal((100_000, ACTION_DIM))
        logp = (-0.5 * z * z - log_sigma - half_log_2pi).sum(-1)
        assert logp.min() > LOGP_MIN and logp.max() < LOGP_MAX
    # the deterministic action of the narrowest policy is the largest logp there is
    assert ACTION_DIM * (-math.log(SIGMA_MIN) - half_log_2pi) == pytest.approx(LOGP_MAX)
    assert LOGP_MIN > -1e4 and LOGP_MAX < 20.0


def test_real_chunks_pass() -> None:
    for c in small_chunks(8):
        assert decode_chunk(encode_chunk(c), hidden=SMALL.lstm_hidden).seq == c.seq
    # a collision step, and r_mix of an intervened collision, are legal rewards
    ok = _mutated(lambda a: a["reward"].__setitem__(slice(0, 2), [-25.0, -30.0]))
    assert decode_chunk(ok, hidden=SMALL.lstm_hidden).reward[1] == -30.0


# --- codec rejections --------------------------------------------------------------------------------------------


def _set(name: str, value, index=0):
    def mutate(a: dict) -> None:
        a[name][index] = value

    return mutate


@pytest.mark.parametrize(
    "name, mutate, reason",
    [
        ("reward 3e38", _set("reward", 3e38), "out_of_range"),
        ("reward -1e4", _set("reward", -1e4), "out_of_range"),
        ("logp -1e4", _set("logp", -1e4), "out_of_range"),
        ("logp +50", _set("logp", 50.0), "out_of_range"),
        ("logp +inf", _set("logp", np.inf), "non_finite"),
        ("raw action 25", _set("action", [25.0, 0.0]), "out_of_range"),
        ("a_ref 1.5", _set("a_ref", [1.5, 0.0]), "out_of_range"),
        ("depth 1.5", _set("depth", 1.5), "out_of_range"),
        ("depth -0.1", _set("next_depth", -0.1), "out_of_range"),
        ("features 2", _set("features", 2.0), "out_of_range"),
        ("LSTM h 3", _set("state", 3.0, (0, 0)), "out_of_range"),
        ("LSTM c 1e6", _set("state", 1e6, (1, 0)), "out_of_range"),
        ("LSTM state 3e38", _set("state", 3e38, (3, 0)), "out_of_range"),
        ("g 2", _set("g", 2), "out_of_range"),
        ("terminated 7", _set("terminated", 7, -1), "out_of_range"),
    ],
)
def test_codec_rejects_physically_impossible_values(name: str, mutate, reason: str) -> None:
    assert reason_of(_mutated(mutate)) == reason, name


def test_action_flown_by_the_expert_is_inside_the_action_box() -> None:
    def at_intervened_step(a: dict) -> None:
        i = int(np.flatnonzero(a["g"] == 0)[0])
        a["g"][i] = 1  # the stored action of an intervened step is a_ref, in [-1, 1]
        a["action"][i] = [1.7, 0.0]

    assert reason_of(_mutated(at_intervened_step)) == "out_of_range"


def test_a_step_the_expert_flew_cannot_claim_a_policy_draw() -> None:
    def drawn_and_intervened(a: dict) -> None:
        i = int(np.flatnonzero(a["g"] == 0)[0])
        a["g"][i] = 1  # a_ref-free step: the action stays the policy's, in the box, so only the flags clash
        a["action"][i] = [0.5, 0.0]
        a["sampled"][i] = 1

    assert reason_of(_mutated(drawn_and_intervened)) == "bad_value"
    assert reason_of(_mutated(_set("sampled", 2))) == "out_of_range"


def test_a_chunk_from_before_action_repeat_decodes_with_every_policy_step_a_draw() -> None:
    chunk = small_chunks(1)[0]
    msg = msgpack.unpackb(encode_chunk(chunk), raw=False)
    del msg["sampled"]  # as an older actor's spool holds it
    old = decode_chunk(msgpack.packb(msg, use_bin_type=True), hidden=SMALL.lstm_hidden)
    np.testing.assert_array_equal(old.sampled, (chunk.g == 0).astype(np.uint8))


def test_rejections_are_counted_by_reason(caplog) -> None:
    rej = Rejections("traj_poison_test", logging.getLogger("test_poison"))
    payloads = [
        _mutated(_set("reward", 3e38)),
        _mutated(_set("logp", -1e4)),
        _mutated(_set("action", [-30.0, 0.0])),
        _with_extra_field("junk", 1),
        encode_chunk(small_chunks(1)[0]),  # a good one in between is accepted
    ]
    accepted = 0
    for p in payloads:
        try:
            decode_chunk(p, hidden=SMALL.lstm_hidden)
            accepted += 1
        except WireError as e:
            rej.count(e)
    assert accepted == 1
    assert rej.counts == {"out_of_range": 3, "unknown_field": 1}
    assert all(r in codec.REASONS for r in rej.counts)


# --- unknown fields and containers -------------------------------------------------------------------------------


def _with_extra_field(name: str, value) -> bytes:
    msg = msgpack.unpackb(encode_chunk(small_chunks(1)[0]), raw=False)
    msg[name] = value
    return msgpack.packb(msg, use_bin_type=True)


def test_megabytes_of_tiny_ints_under_an_unknown_field_are_refused_without_being_built() -> None:
    level = [1] * 15
    for _ in range(4):
        level = [level] * 15  # 15^5 = 759,375 one-byte ints
    junk = [level] * 4  # ~3 M ints
    data = _with_extra_field("junk", junk)
    assert 3.0e6 < len(data) < codec.MAX_BYTES["traj"]
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(WireError) as e:
            decode_chunk(data, hidden=SMALL.lstm_hidden)
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert e.value.reason == "unknown_field" and "junk" in e.value.detail
    # building 3 M ints in lists would take > 25 MB of pointers; refused, it costs the buffer copy at most
    assert peak < 16 * 2**20, peak
    assert elapsed < 2.0


def test_every_schema_refuses_an_unknown_field() -> None:
    good = {
        codec.decode_weights: codec.encode_weights(1, {"w": np.zeros(3, np.float32)}),
        codec.decode_expert_query: codec.encode_expert_query(
            codec.ExpertQuery("a", 1, 2, 3, np.zeros(3), np.zeros(3), np.zeros(3))
        ),
        codec.decode_expert_reply: codec.encode_expert_reply(
            codec.ExpertReply(1, 0, np.zeros(2, np.float32), 0.5)
        ),
        codec.decode_eval: codec.encode_eval(codec.EvalResult(1, 1.0, 2.0, 0.1, 0.0, 1.0, 1)),
        codec.decode_ack: codec.encode_ack("a", [1, 2, 5]),
        codec.decode_chunk: encode_chunk(small_chunks(1)[0]),
    }
    for decode, data in good.items():
        decode(data)  # the untouched message is fine
        msg = msgpack.unpackb(data, raw=False)
        with pytest.raises(WireError) as e:
            decode(msgpack.packb({**msg, "extra": 0}, use_bin_type=True))
        assert e.value.reason == "unknown_field", decode.__name__


def test_an_unknown_key_inside_an_array_object_is_refused() -> None:
    msg = msgpack.unpackb(encode_chunk(small_chunks(1)[0]), raw=False)
    msg["reward"]["note"] = "x"
    assert reason_of(msgpack.packb(msg, use_bin_type=True)) == "unknown_field"


def test_a_container_where_a_number_belongs_is_refused_before_it_is_built() -> None:
    level = [0] * 15
    for _ in range(3):
        level = [level] * 15
    assert reason_of(_with_extra_field("seq", level)) == "bad_value"


# --- wide trees in known fields: bounded by the schema before anything is built ----------------------------------

# A message's error text is logged (once per reason) and kept: it says what a value is, never spells it out.
MAX_MESSAGE_CHARS = 200


@pytest.mark.parametrize(
    ("where", "reason"),
    [("shape", "bad_shape"), ("data", "bad_value"), ("field", "bad_value"), ("scalar", "bad_value")],
)
def test_a_wide_tree_in_a_known_field_is_refused_with_a_counted_reason_and_a_short_message(
    where: str, reason: str
) -> None:
    from iarl.bench.transport import wide_tree_chunk

    good = encode_chunk(small_chunks(1)[0])
    # ~3 M small ints in lists of 16 (msgpack's own limit lets every list through), under the 4 MiB limit
    data, ints = wide_tree_chunk(good, where)
    assert ints > 3_000_000 and 3.9e6 < len(data) <= codec.MAX_BYTES["traj"]
    rej = Rejections("traj_wide_tree_test", logging.getLogger("test_poison"))
    tracemalloc.start()
    try:
        with pytest.raises(WireError) as e:
            decode_chunk(data, hidden=SMALL.lstm_hidden)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    rej.count(e.value)
    assert rej.counts == {reason: 1}
    assert len(str(e.value)) <= MAX_MESSAGE_CHARS, str(e.value)
    # building the tree would take > 25 MB of list pointers: refused, it costs the payload's copy at most
    assert peak < 2 * len(data), peak
    assert decode_chunk(good, hidden=SMALL.lstm_hidden).seq == 0  # the field's good value is fine


def _tree(width: int, depth: int) -> list:
    node: list = list(range(width))
    for _ in range(depth):
        node = [node] * width
    return node


def _good_messages() -> dict[str, tuple[bytes, object]]:
    """A valid message of every schema, with its decoder."""
    return {
        "traj": (encode_chunk(small_chunks(1)[0]), lambda b: decode_chunk(b, hidden=SMALL.lstm_hidden)),
        "weights": (codec.encode_weights(1, {"w": np.zeros(3, np.float32)}), codec.decode_weights),
        "expert_query": (
            codec.encode_expert_query(codec.ExpertQuery("a", 1, 2, 3, np.zeros(3), np.zeros(3), np.zeros(3))),
            codec.decode_expert_query,
        ),
        "expert_reply": (
            codec.encode_expert_reply(codec.ExpertReply(1, 0, np.zeros(2, np.float32), 0.5)),
            codec.decode_expert_reply,
        ),
        "expert_batch_query": (
            codec.encode_expert_batch_query(
                codec.ExpertBatchQuery(
                    "a", 1, np.arange(2), np.array([3, 4]), np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)),
                    np.zeros((2, 3)),
                )
            ),
            codec.decode_expert_batch_query,
        ),
        "expert_batch_reply": (
            codec.encode_expert_batch_reply(
                codec.ExpertBatchReply(1, np.arange(2), np.array([0, 1]), np.zeros((2, 2)), np.array([0.1, 0.9]))
            ),
            codec.decode_expert_batch_reply,
        ),
        "eval": (
            codec.encode_eval(codec.EvalResult(1, 1.0, 2.0, 0.1, 0.0, 1.0, 2, {"r_nt": [1.0, 2.0]})),
            codec.decode_eval,
        ),
        "ack": (codec.encode_ack("a", [1, 2, 5]), codec.decode_ack),
        "grant_request": (codec.encode_grant_request(codec.GrantRequest("a", 1, 0)), codec.decode_grant_request),
        "grant": (codec.encode_grant(codec.Grant(1, 2, 100, "open")), codec.decode_grant),
        "episode": (
            codec.encode_episode(codec.EpisodeEnd("a", 1, 2, 3, 40, 5, True, False, False, -1.5)),
            codec.decode_episode,
        ),
        "telemetry": (
            codec.encode_telemetry(
                codec.Telemetry(
                    actor="a", backend="sim", episode=1, step=2, scenario=3, version=4, t=1.7e9,
                    pos=np.zeros(3), vel=np.zeros(3), att=np.zeros(3),
                    depth=np.zeros((DEPTH_H, DEPTH_W), np.uint8), action=np.zeros(2), a_ref=np.zeros(2),
                    g=0, p=0.1, reward=0.0, interventions=0,
                )
            ),
            codec.decode_telemetry,
        ),
    }  # fmt: skip


def _places(msg: dict) -> list[tuple[str, ...]]:
    """Every place of a message where a value sits: each field, and each key of its array objects and maps (a
    series of eval's per_scene, a tensor of weights and the keys of its array object)."""
    out: list[tuple[str, ...]] = []
    for name, value in msg.items():
        out.append((name,))
        if isinstance(value, dict):
            for key, inner in value.items():
                out.append((name, key))
                if isinstance(inner, dict):
                    out.extend((name, key, k) for k in inner)
    return out


def _put(msg: dict, place: tuple[str, ...], value: object) -> dict:
    out = dict(msg)
    if len(place) == 1:
        out[place[0]] = value
    else:
        out[place[0]] = _put(msg[place[0]], place[1:], value)
    return out


def test_every_schema_refuses_a_wide_tree_anywhere_without_building_it() -> None:
    """Every message family's decoder goes through the same walk: a tree of small ints, as large as the
    schema's byte limit lets it be, put in place of any value of a valid message is refused with a reason of
    REASONS and a short message, and what it builds stays a small part of the payload."""
    from iarl.wire.schemas import CONTAINER_LIMITS, SCHEMA_VERSIONS

    goods = _good_messages()
    assert set(goods) >= set(SCHEMA_VERSIONS)
    for schema, (good, decode) in goods.items():
        decode(good)  # the untouched message is fine
        msg = msgpack.unpackb(good, raw=False)
        budget = min(codec.MAX_BYTES[schema], 4 * 2**20) - len(good) - 64
        width = min(16, CONTAINER_LIMITS[schema][1])
        depth = 0
        while len(msgpack.packb(_tree(width, depth + 1))) <= budget:
            depth += 1
        tree = _tree(width, depth)
        for place in _places(msg):
            data = msgpack.packb(_put(msg, place, tree), use_bin_type=True)
            tracemalloc.start()
            try:
                with pytest.raises(WireError) as e:
                    decode(data)
                _, peak = tracemalloc.get_traced_memory()
            finally:
                tracemalloc.stop()
            where = f"{schema} {'.'.join(place)}"
            assert e.value.reason in codec.REASONS, where
            assert len(str(e.value)) <= MAX_MESSAGE_CHARS, (where, str(e.value))
            assert peak < 2 * len(data) + 2**20, (where, peak)


def test_a_big_binary_where_a_name_or_a_number_belongs_is_refused_without_being_spelled_out() -> None:
    big = b"\xff" * (3 * 2**20)
    msg = msgpack.unpackb(encode_chunk(small_chunks(1)[0]), raw=False)
    for place, want in (
        (("actor",), "bad_value"),
        (("schema",), "bad_schema"),
        (("seq",), "bad_value"),
        (("reward", "dtype"), "bad_dtype"),
    ):
        reason, message = reason_and_message(msgpack.packb(_put(msg, place, big), use_bin_type=True))
        assert reason == want, place
        assert len(message) <= MAX_MESSAGE_CHARS, (place, message)


def reason_and_message(data: bytes) -> tuple[str, str]:
    with pytest.raises(WireError) as e:
        decode_chunk(data, hidden=SMALL.lstm_hidden)
    return e.value.reason, str(e.value)


def test_a_field_refused_before_the_schema_name_is_bad_schema_and_after_it_keeps_its_reason() -> None:
    msg = msgpack.unpackb(encode_chunk(small_chunks(1)[0]), raw=False)
    assert list(msg)[:2] == ["schema", "v"]  # what every encoder writes first
    after = {**msg, "junk": 1}
    before = {"junk": 1, **msg}
    assert reason_of(msgpack.packb(after, use_bin_type=True)) == "unknown_field"
    assert reason_of(msgpack.packb(before, use_bin_type=True)) == "bad_schema"
    # a field of the schema in another order is fine: only what is refused depends on where it stands
    reordered = {k: msg[k] for k in [*list(msg)[2:], "schema", "v"]}
    assert decode_chunk(msgpack.packb(reordered, use_bin_type=True), hidden=SMALL.lstm_hidden).seq == 0
    # a version read before a wrong schema name is still a schema error, and a wrong version after a right one
    assert reason_of(msgpack.packb({"v": 9, **msg, "schema": "weights"}, use_bin_type=True)) == "bad_schema"
    assert reason_of(msgpack.packb({**msg, "v": 9}, use_bin_type=True)) == "bad_version"
    assert reason_of(msgpack.packb({k: v for k, v in msg.items() if k != "v"}, use_bin_type=True)) == (
        "bad_version"
    )
    # a list at the top is no message, whatever it holds: refused without walking it
    assert reason_of(msgpack.packb([_tree(16, 4)] * 3)) == "bad_schema"


def test_the_schema_walk_bounds_agree_with_the_decoders() -> None:
    from iarl.wire import msg_control, msg_eval, schemas

    assert schemas.MAX_SERIES_LEN == msg_eval.MAX_SCENES
    assert schemas.MAX_ACK_ITEMS == msg_control.MAX_ACK_RANGES
    assert schemas.CONTAINER_LIMITS["weights"][2] == schemas.MAX_TENSORS
    assert schemas.CONTAINER_LIMITS["eval"][2] == schemas.MAX_SERIES
    # the longest legal eval series and ack still decode, and one more item is refused
    n = msg_eval.MAX_SCENES
    e = codec.decode_eval(
        codec.encode_eval(codec.EvalResult(1, 0.0, 0.0, 0.0, 0.0, 0.0, n, {"r": [0.5] * n}))
    )
    assert len(e.per_scene["r"]) == n
    acked = list(range(0, 2 * msg_control.MAX_ACK_RANGES, 2))  # every seq its own range
    assert len(codec.decode_ack(codec.encode_ack("a", acked)).ranges) == msg_control.MAX_ACK_RANGES
    msg = msgpack.unpackb(codec.encode_ack("a", acked), raw=False)
    msg["seqs"].append(10**9)
    with pytest.raises(WireError) as err:
        codec.decode_ack(msgpack.packb(msg, use_bin_type=True))
    assert err.value.reason == "bad_value"


def test_describe_says_what_a_value_is_in_a_few_words() -> None:
    from iarl.wire.fields import describe

    assert describe(3) == "3" and describe(None) == "None"
    assert describe("x" * 1000) == repr("x" * 32) + "..."
    assert describe(b"\x00" * 10**6) == "1000000 bytes"
    assert describe([[1] * 10] * 10**5) == "a list of 100000"
    assert describe({"a": 1}) == "a map of 1"


# --- the clamped ratio -------------------------------------------------------------------------------------------


def test_clamped_ratio_gives_the_same_losses_on_ordinary_data(monkeypatch) -> None:
    b = small_batch()
    algo = make_algorithm("iarl", SMALL, small_cfg(), seed=3)
    algo.update(b)  # move off the behaviour policy so the ratios are not all 1
    t = algo.prepare(b)
    rows = torch.arange(b.n_rows)
    clamped = algo.losses(b, rows, t)
    monkeypatch.setattr(iarl_mod, "LOG_RATIO_CLAMP", math.inf)  # the formula before the clamp
    unclamped = algo.losses(b, rows, t)
    assert (clamped["ratio"] - 1).abs().max() > 1e-3
    for k in ("policy_loss", "surrogate", "kl_mb", "imitation_loss", "value_loss", "ratio_mean", "ratio"):
        assert torch.equal(clamped[k], unclamped[k]), k


def test_clamped_ratio_stays_finite_for_an_absurd_behaviour_logp(monkeypatch) -> None:
    b = small_batch()
    on = ~b.g
    b.logp[on.nonzero()[0, 0]] = -1e4  # past validation, straight to the algorithm
    algo = make_algorithm("iarl", SMALL, small_cfg(), seed=3)
    t = algo.prepare(b)
    out = algo.losses(b, torch.arange(b.n_rows), t)
    assert torch.isfinite(out["ratio"]).all() and out["ratio"].max() <= math.exp(20.0) * 1.0001
    monkeypatch.setattr(iarl_mod, "LOG_RATIO_CLAMP", math.inf)
    assert not torch.isfinite(algo.losses(b, torch.arange(b.n_rows), t)["ratio"]).all()  # what it was


# --- updates that would go non-finite roll back ----------------------------------------------------------------


def _state_copy(algo) -> dict:
    return {
        "model": {k: v.clone() for k, v in algo.model.state_dict().items()},
        "opt": {
            k: {i: {n: x.clone() for n, x in st.items()} for i, st in o.state_dict()["state"].items()}
            for k, o in algo.optimizers().items()
        },
        "extra": dict(algo.extra_state()),
        "iterations": algo.iterations,
    }


def _assert_same_state(algo, before: dict) -> None:
    for k, v in algo.model.state_dict().items():
        assert torch.equal(v, before["model"][k]), k
        assert torch.isfinite(v).all(), k
    for k, o in algo.optimizers().items():
        st = o.state_dict()["state"]
        assert st.keys() == before["opt"][k].keys()
        for i, s in st.items():
            for n, x in s.items():
                assert torch.equal(x, before["opt"][k][i][n]), (k, i, n)
    assert algo.extra_state() == before["extra"]
    assert algo.iterations == before["iterations"]


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@pytest.mark.parametrize(
    "name, device", [("iarl", "cpu"), ("ppo", "cpu"), pytest.param("iarl", "cuda", marks=CUDA)]
)
def test_update_that_produces_nan_rolls_back(name: str, device: str, monkeypatch, caplog) -> None:
    b = small_batch()
    algo = make_algorithm(name, SMALL, small_cfg(device=device), seed=1)
    assert algo.update(b)["trained"] == 1.0  # optimizer moments and value statistics now exist
    algo.beta = 0.25
    before = _state_copy(algo)
    real = type(algo).losses

    def nan_losses(self, *args, **kw):
        out = real(self, *args, **kw)
        out["policy_loss"] = out["policy_loss"] * float("nan")
        return out

    monkeypatch.setattr(type(algo), "losses", nan_losses)
    with caplog.at_level(logging.WARNING, logger="iarl.algos.base"):
        stats = algo.update(b)
    assert stats["trained"] == 0.0 and stats["rejected"] == 1.0 and stats["rejected_total"] == 1.0
    assert all(math.isfinite(v) for v in stats.values())
    _assert_same_state(algo, before)
    assert algo.beta == 0.25 and algo.rejected_batches == 1
    assert any("rejected a batch" in r.getMessage() for r in caplog.records)
    # and it trains on as before
    monkeypatch.setattr(type(algo), "losses", real)
    assert algo.update(b)["trained"] == 1.0
    assert not algo.non_finite_state()


def test_a_huge_but_finite_reward_past_validation_is_rolled_back(caplog) -> None:
    b = small_batch()
    b.reward[3] = 3e38  # the attack of issue 11, fed to the algorithm directly
    b.r_mix[3] = 3e38
    algo = make_algorithm("iarl", SMALL, small_cfg(), seed=1)
    algo.update(small_batch(seed=1))
    before = _state_copy(algo)
    with caplog.at_level(logging.WARNING, logger="iarl.algos.base"):
        stats = algo.update(b)
    assert stats["trained"] == 0.0 and stats["rejected"] == 1.0
    # 3e38 is finite: the batch passed the up-front check, training overflowed, and the update was undone
    assert any("rolled back" in r.getMessage() for r in caplog.records)
    _assert_same_state(algo, before)  # value-normaliser statistics included
    assert all(math.isfinite(v) for v in algo.value_norm.state_dict().values())


def test_a_non_finite_batch_is_refused_before_training(monkeypatch) -> None:
    b = small_batch()
    b.logp[0] = float("inf")
    algo = make_algorithm("iarl", SMALL, small_cfg(), seed=1)
    before = _state_copy(algo)

    def must_not_train(self, batch):
        raise AssertionError("trained on a non-finite batch")

    monkeypatch.setattr(type(algo), "_update", must_not_train)
    stats = algo.update(b)
    assert stats["trained"] == 0.0 and stats["rejected"] == 1.0
    _assert_same_state(algo, before)
    assert algo.frames == b.n_steps  # received, counted, not trained on


def test_an_exception_inside_an_update_rolls_back_and_propagates(monkeypatch) -> None:
    b = small_batch()
    algo = make_algorithm("iarl", SMALL, small_cfg(epochs=2), seed=1)
    algo.update(b)
    before = _state_copy(algo)
    real = type(algo).losses
    calls = []

    def fail_later(self, *args, **kw):
        calls.append(1)
        if len(calls) > 1:  # after one optimizer step has changed the weights
            raise RuntimeError("boom")
        return real(self, *args, **kw)

    monkeypatch.setattr(type(algo), "losses", fail_later)
    with pytest.raises(RuntimeError, match="boom"):
        algo.update(b)
    _assert_same_state(algo, before)


@pytest.mark.parametrize("name", ["sl", "dagger"])
def test_imitation_update_that_overflows_rolls_back(name: str) -> None:
    cfg = small_cfg(dagger_aggregate_frames=10, sl_epochs=1)
    algo = make_algorithm(name, SMALL, cfg, seed=1)
    algo.update(Batch.from_chunks(small_chunks(4), cfg))
    before = _state_copy(algo)
    parts = list(getattr(algo, "parts", []))
    b = Batch.from_chunks(small_chunks(4, seed=2), cfg)
    b.a_ref[:] = 1e30  # finite, past validation; squared it is inf in float32
    stats = algo.update(b)
    assert stats["trained"] == 0.0 and stats["rejected"] == 1.0
    _assert_same_state(algo, before)
    if name == "dagger":
        assert algo.parts == parts  # the poisoned batch did not join the aggregate
