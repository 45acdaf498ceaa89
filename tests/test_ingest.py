"""The learner's ingest rules (services/learner/ingest.py) without Zenoh: what `Ingest.offer` accepts, drops and
counts, and the ack bookkeeping around checkpoints; then the same hooks on the learner's real Prometheus metrics,
the ack messages, and flow control's rule for when collected chunks make an iteration."""

from __future__ import annotations

import dataclasses
import tracemalloc
from collections import Counter

import msgpack
import numpy as np
import pytest
from algo_util import SMALL, small_cfg, small_chunks
from prometheus_client import REGISTRY

from iarl.config import SEQ_LEN
from iarl.flow import GrantLedger
from iarl.trajectory import STEP_ARRAYS, Chunk
from iarl.wire import codec, keys
from iarl.wire.codec import GrantRequest
from services.learner.ingest import (
    CUT_SLACK,
    FRAMES_PER_ROW,
    ROW_SLACK,
    Ingest,
    IngestMetrics,
    ack_messages,
)

RUN = "ingest-test"
HIDDEN = SMALL.lstm_hidden


class Recorder:
    """IngestMetrics hooks that remember what they were told."""

    def __init__(self) -> None:
        self.rejected: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()  # frames, by reason
        self.duplicates = 0
        self.accepted: list[tuple[str, int, int]] = []  # (actor, seq, lag)

    def hooks(self) -> IngestMetrics:
        def duplicate() -> None:
            self.duplicates += 1

        return IngestMetrics(
            reject=lambda reason, _detail: self.rejected.update([reason]),
            frames_dropped=lambda reason, n: self.dropped.update({reason: n}),
            duplicate=duplicate,
            accepted=lambda c, lag: self.accepted.append((c.actor, c.seq, lag)),
        )


def make_ingest(
    mode: str = "chunk",
    max_lag: int = 2,
    consumed: dict[str, set[int]] | None = None,
    grant_frames: int = 100,
) -> tuple[Ingest, Recorder]:
    rec = Recorder()
    ingest = Ingest(
        RUN,
        hidden=HIDDEN,
        state_rows=4 if mode == "chunk" else 0,
        max_lag=max_lag,
        consumed=consumed,
        metrics=rec.hooks(),
        grant_frames=grant_frames,
    )
    return ingest, rec


def chunks(mode: str = "chunk", n: int = 4) -> list[Chunk]:
    """`n` chunks, weights version 0: 40-step episodes, so actor-0's seqs 0 and 1 (25 and 15 steps, the second
    with an LSTM state or window context from the first), then actor-1's."""
    return small_chunks(n, small_cfg(mode))


def wire(chunk: Chunk) -> tuple[bytes, str]:
    """A chunk as the learner's queue hands it over: the message and the key it came on."""
    return codec.encode_chunk(chunk), keys.traj(RUN, chunk.actor)


def offer(ingest: Ingest, chunk: Chunk, version: int = 0):
    return ingest.offer(*wire(chunk), version)


# --- accept and dedup ------------------------------------------------------------------------------------------


def test_a_new_chunk_is_accepted_and_counted_with_its_lag() -> None:
    ingest, rec = make_ingest()
    c = chunks()[0]
    v = offer(ingest, dataclasses.replace(c, version=3), version=4)
    assert (v.outcome, v.reason, v.lag) == ("accepted", None, 1)
    assert v.chunk is not None and v.chunk.seq == c.seq and len(v.chunk) == len(c)
    np.testing.assert_array_equal(v.chunk.reward, c.reward)
    assert rec.accepted == [(c.actor, c.seq, 1)]
    assert not rec.rejected and not rec.dropped and rec.duplicates == 0


def test_a_second_copy_of_an_actor_seq_is_a_duplicate_and_another_actors_seq_is_not() -> None:
    ingest, rec = make_ingest()
    a0, a1 = chunks()[::2]  # the first chunks of actor-0 and actor-1: the same seq, two actors
    assert (a0.actor, a1.actor, a0.seq) == ("actor-0", "actor-1", a1.seq)
    assert offer(ingest, a0).outcome == "accepted"
    assert offer(ingest, a1).outcome == "accepted"  # dedup is by (actor, seq), not by seq
    again = offer(ingest, a0)
    assert (again.outcome, again.reason) == ("duplicate", None)
    assert rec.duplicates == 1 and rec.dropped == {"duplicate": len(a0)}
    assert len(rec.accepted) == 2
    # still waiting for its checkpoint: its ack follows the save, a re-ack now would ack an unsaved chunk
    assert ingest.take_acks() == {}


# --- acks after checkpoints ------------------------------------------------------------------------------------


def test_seqs_are_acked_only_after_the_checkpoint_holding_them_is_saved() -> None:
    ingest, _ = make_ingest()
    batch = chunks(n=4)
    for c in batch:
        assert offer(ingest, c).outcome == "accepted"
    assert ingest.take_acks() == {}  # accepted is not acked
    ingest.mark_trained(batch)
    assert ingest.take_acks() == {}  # trained is not acked either: a crash now would lose the update
    saved = ingest.checkpoint_seqs()
    assert saved == {"actor-0": {0, 1}, "actor-1": {0, 1}}
    ingest.checkpoint_saved(saved)
    acks = ingest.take_acks()
    assert {a: sorted(s) for a, s in acks.items()} == {"actor-0": [0, 1], "actor-1": [0, 1]}
    assert ingest.take_acks() == {}  # handed over once
    assert ingest.consumed == saved


def test_a_duplicate_of_a_consumed_seq_is_acked_again() -> None:
    ingest, rec = make_ingest()
    c = chunks()[0]
    offer(ingest, c)
    ingest.mark_trained([c])
    ingest.checkpoint_saved(ingest.checkpoint_seqs())
    ingest.take_acks()  # the first ack went out, and was lost (say): the spooling actor resends
    v = offer(ingest, c)
    assert v.outcome == "duplicate" and rec.duplicates == 1
    assert ingest.take_acks() == {c.actor: [c.seq]}


def test_a_resumed_learner_re_acks_what_its_checkpoint_holds_and_trains_none_of_it_again() -> None:
    c = chunks()[0]
    ingest, rec = make_ingest(consumed={c.actor: {c.seq}})
    assert offer(ingest, c).outcome == "duplicate"
    assert ingest.take_acks() == {c.actor: [c.seq]}
    assert rec.accepted == []
    # the restored set is the ingest's own copy: bookkeeping does not write into the caller's dict
    given = {c.actor: {c.seq}}
    ingest2, _ = make_ingest(consumed=given)
    ingest2.mark_trained([dataclasses.replace(c, seq=c.seq + 5)])
    ingest2.checkpoint_saved(ingest2.checkpoint_seqs())
    assert given == {c.actor: {c.seq}}


def test_after_a_failed_save_nothing_is_acked_and_the_next_checkpoint_still_holds_the_iteration() -> None:
    ingest, _ = make_ingest()
    first, second = chunks(n=4)[:2], chunks(n=4)[2:]
    for c in first:
        offer(ingest, c)
    ingest.mark_trained(first)
    ingest.checkpoint_seqs()  # the save fails: checkpoint_saved is not called
    assert ingest.take_acks() == {}
    # a resent copy of an unsaved chunk is a duplicate (trained once) and is not acked yet
    assert offer(ingest, first[0]).outcome == "duplicate"
    assert ingest.take_acks() == {}
    for c in second:
        offer(ingest, c)
    ingest.mark_trained(second)
    saved = ingest.checkpoint_seqs()
    assert saved == {"actor-0": {0, 1}, "actor-1": {0, 1}}  # both iterations
    ingest.checkpoint_saved(saved)
    assert {a: sorted(s) for a, s in ingest.take_acks().items()} == {"actor-0": [0, 1], "actor-1": [0, 1]}


def test_ack_messages_split_a_long_outage_into_messages_that_each_fit() -> None:
    step = codec.MAX_ACK_RANGES // 2
    gappy = list(range(0, 2 * (step + 3), 2))  # step + 3 ranges of one seq each: two messages
    out = list(ack_messages({"a": gappy, "b": [3, 4, 5]}))
    assert [actor for actor, _ in out] == ["a", "a", "b"]
    decoded = [codec.decode_ack(payload) for _, payload in out]
    assert all(d.actor == actor for d, (actor, _) in zip(decoded, out, strict=True))
    got_a = {s for d in decoded[:2] for lo, hi in d.ranges for s in range(lo, hi + 1)}
    assert got_a == set(gappy)
    assert decoded[2].ranges == ((3, 5),)


# --- lag -------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("chunk_version", "outcome"), [(1, "accepted"), (0, "rejected"), (4, "rejected")])
def test_chunks_past_max_lag_or_from_a_future_version_are_stale(chunk_version: int, outcome: str) -> None:
    ingest, rec = make_ingest(max_lag=2)
    c = dataclasses.replace(chunks()[0], version=chunk_version)
    v = offer(ingest, c, version=3)  # lag 2 (the bound) is kept, 3 is past it, -1 is a version not made yet
    assert v.outcome == outcome
    if outcome == "rejected":
        assert v.reason == "stale"
        assert rec.rejected == {"stale": 1} and rec.dropped == {"stale": len(c)}
        # dropped, not seen: the same seq flown again by newer weights is still accepted
        assert offer(ingest, dataclasses.replace(c, version=3), version=3).outcome == "accepted"
    else:
        assert v.lag == 2 and not rec.rejected


# --- the key, the sequence mode, the state rows ----------------------------------------------------------------


def test_a_chunk_published_on_another_actors_key_is_rejected() -> None:
    ingest, rec = make_ingest()
    c = chunks()[0]
    payload, _ = wire(c)
    v = ingest.offer(payload, keys.traj(RUN, "actor-1"), 0)
    assert (c.actor, v.outcome, v.reason) == ("actor-0", "rejected", "bad_value")
    # a key of another run, or of another shape, names no actor: rejected the same way, never raised
    assert ingest.offer(payload, keys.traj("other-run", c.actor), 0).reason == "bad_value"
    assert ingest.offer(payload, f"iarl/{RUN}/traj/{c.actor}/x", 0).reason == "bad_value"
    assert rec.rejected == {"bad_value": 3} and rec.accepted == []
    assert offer(ingest, c).outcome == "accepted"  # nothing of it was marked seen


@pytest.mark.parametrize(("learner_mode", "actor_mode"), [("chunk", "window"), ("window", "chunk")])
def test_a_chunk_of_the_other_sequence_mode_is_rejected(learner_mode: str, actor_mode: str) -> None:
    ingest, rec = make_ingest(learner_mode)
    c = chunks(actor_mode)[1]
    assert c.state.shape[0] == (4 if actor_mode == "chunk" else 0)
    v = offer(ingest, c)
    assert (v.outcome, v.reason) == ("rejected", "bad_shape")
    assert rec.rejected == {"bad_shape": 1}
    # its own mode is accepted
    assert offer(ingest, chunks(learner_mode)[1]).outcome == "accepted"


def test_chunk_mode_needs_the_lstm_state_rows_of_the_learners_width() -> None:
    ingest, rec = make_ingest("chunk")
    c = chunks("chunk")[0]
    assert c.state.shape == (4, HIDDEN)
    assert offer(ingest, c).outcome == "accepted"  # state present
    absent = dataclasses.replace(c, seq=10, state=np.zeros((0, HIDDEN), np.float32))
    assert offer(ingest, absent).reason == "bad_shape"
    wider = dataclasses.replace(c, seq=11, state=np.zeros((4, HIDDEN * 2), np.float32))
    assert offer(ingest, wider).reason == "bad_shape"  # another net's LSTM: the codec refuses it
    assert rec.rejected == {"bad_shape": 2}
    # window mode carries no state: rows 0 are what it wants
    window, _ = make_ingest("window")
    assert offer(window, dataclasses.replace(chunks("window")[0], seq=12)).outcome == "accepted"


# --- short chunks: memory follows frames, not chunks -----------------------------------------------------------


def steps(c: Chunk, t: int, end: str | None = None, **kw: object) -> Chunk:
    """`c` kept to its first `t` steps (`kw` replaces other fields); `end`: "terminated" or "truncated" on its last
    step, an episode's end, else none (a cut, as an actor makes when its grant is spent)."""
    arrays = {name: getattr(c, name)[:t].copy() for name in STEP_ARRAYS}
    arrays["terminated"] = np.zeros(t, np.uint8)
    arrays["truncated"] = np.zeros(t, np.uint8)
    if end is not None:
        arrays[end][-1] = 1
    return dataclasses.replace(c, **arrays, **kw)


@pytest.mark.parametrize("kind", ["cut", "episode_end", "alternating"])
def test_3000_one_frame_chunks_are_refused_counted_and_hold_no_memory(kind: str) -> None:
    """One iteration of 3,000 valid one-frame chunks grew a learner by 980 MB: each became a row of SEQ_LEN steps
    (here in window mode, each also carries its 24 frames of context, ~130 kB decoded)."""
    ingest, rec = make_ingest("window")
    base = chunks("window")[1]
    assert base.context_depth.shape[0] == SEQ_LEN - 1
    key = keys.traj(RUN, base.actor)
    # valid messages, packed once: each offer below changes only the seq and episode numbers
    one_frame = {end: _fields(steps(base, 1, end, t0=SEQ_LEN)) for end in (None, "terminated", "truncated")}
    held: list[Chunk] = []  # what Collection would hold for the iteration
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for i in range(3000):
            end = {"cut": None, "episode_end": "terminated", "alternating": (None, "truncated")[i % 2]}[kind]
            payload = msgpack.packb(
                one_frame[end] | {"seq": 1000 + i, "episode": 1000 + i}, use_bin_type=True
            )
            v = ingest.offer(payload, key, 0)
            if v.outcome == "accepted":
                held.append(v.chunk)
            else:
                assert v.reason == "short_chunk", v
        grown, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    n = len(held)
    # cuts: at most CUT_SLACK + one per 100 frames + one per episode end; rows (of any kind): at most ROW_SLACK
    # + one per FRAMES_PER_ROW frames, which stops the episode ends too
    row_cap = max(r for r in range(1, 100) if r <= ROW_SLACK + r / FRAMES_PER_ROW)
    assert n == {"cut": CUT_SLACK, "episode_end": row_cap, "alternating": row_cap}[kind]
    assert rec.rejected == {"short_chunk": 3000 - n}
    assert rec.dropped == {"short_chunk": 3000 - n}  # one frame each
    assert len(rec.accepted) == n
    # held: a few chunks of 130 kB; before this rule, 3,000 of them (~400 MB)
    assert grown - before < 100 * 2**20, grown - before
    assert peak - before < 100 * 2**20, peak - before


def test_a_cut_chunk_and_an_episode_end_short_chunk_are_still_accepted() -> None:
    ingest, rec = make_ingest()
    full = chunks()[0]
    assert len(full) == SEQ_LEN
    stream = [
        # a joining actor's first grant is the epoch's last few frames: it flies 3 and its grant is spent
        steps(full, 3, seq=0, episode=0, t0=0),
        steps(full, 22, "terminated", seq=1, episode=0, t0=3),  # then the episode ends: a collision
        *(dataclasses.replace(full, seq=2 + i, episode=1, t0=25 * i) for i in range(3)),
        steps(full, 10, seq=5, episode=1, t0=75),  # a slice of 100 frames after the 3: spent, cut
        steps(full, 7, "truncated", seq=6, episode=1, t0=85),  # the next slice: the episode hits its limit
    ]
    for c in stream:
        v = offer(ingest, c)
        assert (v.outcome, v.reason) == ("accepted", None), (c.seq, v)
    assert [seq for _, seq, _ in rec.accepted] == [c.seq for c in stream]
    assert not rec.rejected and not rec.dropped
    # the same actor cutting more often than its frames explain is refused, and only its short chunks are
    for i in range(CUT_SLACK + 2):
        offer(ingest, steps(full, 1, seq=10 + i, episode=2, t0=i))
    assert rec.rejected["short_chunk"] >= 1
    assert offer(ingest, dataclasses.replace(full, seq=30, episode=2, t0=20)).outcome == "accepted"
    # another actor, or the next epoch (a new learner version), has its own count
    other = dataclasses.replace(steps(full, 1, seq=40, episode=2, t0=0), actor="actor-1")
    assert offer(ingest, other).outcome == "accepted"
    assert offer(ingest, steps(full, 1, seq=41, episode=2, t0=30, version=1), version=1).outcome == "accepted"


def _fly(seed: int, *, hold: bool, drones: int = 4, epochs: int = 10, slice_frames: int = 100) -> list:
    """What actors publish, in order, as (learner version, chunk): each drone flies grant slices of
    `slice_frames` frames, its chunk split every SEQ_LEN steps, at an episode's end and at a cut when a slice is
    spent; the last slice of a drone's epoch may be partial. With `hold` (IARL) an episode's chunks are published
    only at its end and a collided one (half of them) never; episodes last 6..600 steps, half of them under 40."""
    rng = np.random.default_rng(seed)
    base = chunks()[0]
    out: list[tuple[int, Chunk]] = []
    state = [{"seq": 0, "episode": 0, "t": 0, "len": 0, "rows": 0, "t0": 0, "held": [], "crash": False}]
    state = [dict(state[0], held=[]) for _ in range(drones)]

    def new_episode(d: dict) -> None:
        d["episode"] += 1
        d["t"] = d["rows"] = d["t0"] = 0
        d["len"] = int(rng.integers(6, 40) if rng.random() < 0.5 else rng.integers(40, 601))
        d["crash"] = bool(rng.random() < 0.5)

    def flush(d: dict, name: str, version: int, learner: int, end: str | None) -> None:
        if d["rows"] == 0:
            return
        c = steps(base, d["rows"], end, actor=name, seq=d["seq"], episode=d["episode"], t0=d["t0"])
        c = dataclasses.replace(c, version=version)
        d["seq"] += 1
        d["t0"] += d["rows"]
        d["rows"] = 0
        if not hold:
            out.append((learner, c))
            return
        d["held"].append(c)
        if end is not None:
            if not d["crash"]:
                out.extend((learner, h) for h in d["held"])
            d["held"] = []

    for d in state:
        new_episode(d)
    for version in range(epochs):
        for i, d in enumerate(state):
            name = f"actor-{i}"
            n_slices = int(rng.integers(1, 6))
            for k in range(n_slices):
                frames = slice_frames if k < n_slices - 1 else int(rng.integers(1, slice_frames + 1))
                for _ in range(frames):
                    d["t"] += 1
                    d["rows"] += 1
                    if d["t"] == d["len"]:
                        flush(d, name, version, version, "terminated" if d["crash"] else "truncated")
                        new_episode(d)
                    elif d["rows"] == SEQ_LEN:
                        flush(d, name, version, version, None)
                flush(d, name, version, version, None)  # the grant is spent: cut
    return out


@pytest.mark.parametrize("hold", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_chunk_actors_make_is_accepted(seed: int, hold: bool) -> None:
    """Chunks as actors cut them (grant slices spent, episodes ending, IARL's held and dropped episodes) all pass
    the short-chunk bounds: the rule refuses only what no actor makes."""
    ingest, rec = make_ingest(max_lag=10)
    stream = _fly(seed, hold=hold)
    cuts = sum(1 for _, c in stream if len(c) < SEQ_LEN and not c.ends_episode)
    ends = sum(1 for _, c in stream if c.ends_episode and len(c) < SEQ_LEN)
    assert cuts > 20 and ends > 20  # the stream has plenty of both
    for learner_version, c in stream:
        v = offer(ingest, c, version=learner_version)
        assert (v.outcome, v.reason) == ("accepted", None), (c.actor, c.seq, len(c), v)
    assert not rec.rejected and len(rec.accepted) == len(stream)


# --- unknown and invalid messages, counted by reason -----------------------------------------------------------


def _fields(chunk: Chunk) -> dict:
    return msgpack.unpackb(codec.encode_chunk(chunk), raw=False)


def test_unknown_and_invalid_messages_are_counted_by_reason_and_never_raise() -> None:
    ingest, rec = make_ingest()
    c = chunks()[0]
    key = keys.traj(RUN, c.actor)
    with_extra = _fields(c) | {"command": "rm -rf"}
    other_schema = _fields(c) | {"schema": "weights"}
    newer = _fields(c) | {"v": 99}
    missing = {k: v for k, v in _fields(c).items() if k != "reward"}
    bad_reward = _fields(c)
    r = np.frombuffer(bad_reward["reward"]["data"], np.float32).copy()
    r[0] = np.nan
    bad_reward["reward"] = bad_reward["reward"] | {"data": r.tobytes()}
    cases = {
        b"": "not_msgpack",
        b"\xc1 not msgpack": "not_msgpack",
        msgpack.packb([1, 2, 3]): "bad_schema",
        msgpack.packb(other_schema, use_bin_type=True): "bad_schema",
        msgpack.packb(newer, use_bin_type=True): "bad_version",
        msgpack.packb(with_extra, use_bin_type=True): "unknown_field",
        msgpack.packb(missing, use_bin_type=True): "missing_field",
        msgpack.packb(bad_reward, use_bin_type=True): "non_finite",
        b"\x00" * (codec.MAX_BYTES["traj"] + 1): "oversized",
    }
    for payload, reason in cases.items():
        v = ingest.offer(payload, key, 0)
        assert (v.outcome, v.reason) == ("rejected", reason), (payload[:20], v)
    assert rec.rejected == Counter(cases.values())
    assert rec.accepted == [] and rec.duplicates == 0 and not rec.dropped
    assert ingest.seen == {} and ingest.take_acks() == {}


# --- the learner's own metrics ---------------------------------------------------------------------------------


def _sample(name: str, **labels: str) -> float:
    return REGISTRY.get_sample_value(name, labels) or 0.0


def test_the_learners_hooks_keep_its_metric_names_and_labels() -> None:
    from services.learner.learner_metrics import LearnerMetrics

    names = [
        ("iarl_learner_chunks_accepted_total", {"actor": "actor-0"}),
        ("iarl_learner_frames_received_total", {}),
        ("iarl_learner_chunks_duplicate_total", {}),
        ("iarl_learner_frames_dropped_total", {"reason": "duplicate"}),
        ("iarl_learner_frames_dropped_total", {"reason": "stale"}),
        ("iarl_rejected_total", {"kind": "traj", "reason": "stale"}),
        ("iarl_rejected_total", {"kind": "traj", "reason": "not_msgpack"}),
        ("iarl_learner_policy_lag_versions_count", {}),
    ]
    before = {(n, tuple(sorted(lab.items()))): _sample(n, **lab) for n, lab in names}
    ingest = Ingest(
        RUN, hidden=HIDDEN, state_rows=4, max_lag=2, metrics=LearnerMetrics.create().ingest_hooks()
    )
    c = dataclasses.replace(chunks()[0], version=1)
    offer(ingest, c, version=2)  # accepted, lag 1
    offer(ingest, c, version=2)  # duplicate
    offer(ingest, dataclasses.replace(c, seq=7), version=9)  # stale
    ingest.offer(b"junk", keys.traj(RUN, c.actor), 2)  # not msgpack
    after = {(n, tuple(sorted(lab.items()))): _sample(n, **lab) for n, lab in names}
    delta = {n + str(dict(lab)): after[(n, lab)] - before[(n, lab)] for n, lab in before}
    assert delta == {
        "iarl_learner_chunks_accepted_total{'actor': 'actor-0'}": 1,
        "iarl_learner_frames_received_total{}": len(c),
        "iarl_learner_chunks_duplicate_total{}": 1,
        "iarl_learner_frames_dropped_total{'reason': 'duplicate'}": len(c),
        "iarl_learner_frames_dropped_total{'reason': 'stale'}": len(c),
        "iarl_rejected_total{'kind': 'traj', 'reason': 'stale'}": 1,
        "iarl_rejected_total{'kind': 'traj', 'reason': 'not_msgpack'}": 1,
        "iarl_learner_policy_lag_versions_count{}": 1,
    }
    assert _sample("iarl_learner_policy_lag") == 1  # a gauge: the lag of the last accepted chunk


# --- forming an iteration under flow control -------------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_an_iteration_forms_on_enough_frames_or_once_the_granted_frames_are_flown_and_settled() -> None:
    from services.learner.main import SETTLE_MAX_S, SETTLE_QUIET_S, Collection

    clock = Clock()
    ledger = GrantLedger(slice_frames=100, lease_s=10, clock=clock)
    ledger.open(0, 100)
    col = Collection(ledger, iteration_frames=100, now=0.0)
    batch = chunks(n=4)  # 25 + 15 + 25 + 15 frames
    assert not col.ready(0.0, queue_empty=True)  # nothing granted yet
    ledger.request(GrantRequest("actor-0", 0, 0))
    for c in batch[:3]:
        col.add(c, now=0.5)
    assert col.frames == 65 and not col.ready(0.5, queue_empty=True)  # the grant is not flown yet
    # the grant is flown: collection is complete with 65 frames in (more than half an iteration)
    ledger.request(GrantRequest("actor-0", ledger.epoch, 100))
    seen = 0.5 + SETTLE_QUIET_S / 2  # when the loop first sees it complete
    assert not col.ready(seen, queue_empty=True)  # a chunk came a moment ago
    assert not col.ready(0.5 + SETTLE_QUIET_S * 2, queue_empty=False)  # something still queued
    assert col.ready(0.5 + SETTLE_QUIET_S * 2, queue_empty=True)  # settled: train
    assert col.ready(seen + SETTLE_MAX_S + 0.01, queue_empty=False)  # settling waits at most SETTLE_MAX_S
    chunks_, frames = col.take()
    assert (len(chunks_), frames, col.frames, col.chunks) == (3, 65, 0, [])
    assert col.received == 65

    # a short iteration (under half) asks for the rest instead of training
    ledger.open(1, 100)
    col.restart(10.0)
    ledger.request(GrantRequest("actor-0", 0, 0))
    ledger.request(GrantRequest("actor-0", ledger.epoch, 100))
    col.add(batch[3], now=10.0)
    assert not col.ready(11.0, queue_empty=True)
    assert ledger.target == 100 + (100 - 15) and not ledger.complete()
    # enough frames make an iteration whatever the ledger says
    for c in batch[:3]:
        col.add(c, now=11.5)
    assert col.frames == 80 and not col.ready(11.5, queue_empty=True)
    col.add(batch[0], now=11.6)
    assert col.frames == 105 and col.ready(11.6, queue_empty=False)
