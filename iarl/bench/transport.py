"""Transport benchmark: what the codec and its validation cost on top of bare Zenoh, measured in the same run.

A router and two client sessions in this process talk over loopback TCP on a free port (explicit endpoints,
no scouting), the way the services do. Two phases push the same chunk for the same time:

- raw: `put` of pre-encoded bytes -> subscriber -> bounded queue -> consumer thread (no decoding);
- codec: `encode_chunk` + `put` -> subscriber -> bounded queue -> `decode_chunk` with every check.

The publisher keeps at most `WINDOW` chunks in flight (a credit the consumer returns), so nothing is dropped and
both phases measure delivered, fully-processed chunks. `ratio` = codec chunks/s over raw chunks/s.
Then a ~2 MB weights message (about 0.5 M float32 parameters, shaped like the policy and value nets) is
broadcast several times, one at a time, timing encode -> put -> subscriber -> decode (hash verified); and the
late-joiner path (`weights/latest` queryable + `query`) is timed too.

`rejection_cost` (no Zenoh; also part of `run`) times how long the decoder takes to refuse a chunk whose one known
field holds a tree of 16-item lists of small ints as large as the byte limit allows (4.2 MB, 3.4 M ints: in an
array object's shape, in its data, as the field itself, and in a number's place), against an accepted chunk's
decode. Building that tree in full to refuse it once took 0.4-0.7 s against 0.34 ms, and 60 of them in 6 s
starved a learner of every good chunk; the decoder now walks each field by its schema and stops at the first
container it cannot hold, so the ratio should stay near 1 (well within 10).
"""

from __future__ import annotations

import contextlib
import queue
import statistics
import threading
import time
from collections.abc import Callable
from importlib import metadata

import msgpack
import numpy as np
import zenoh

from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN, ModelConfig
from iarl.trajectory import Chunk
from iarl.wire import codec, keys
from iarl.wire import session as wire

RUN = "bench"
ACTOR = "a0"
WINDOW = 32  # chunks in flight: enough to keep the pipe full, far below the queue size, so nothing drops


def make_chunk(t: int = SEQ_LEN, hidden: int | None = None, seed: int = 0) -> Chunk:
    """A full-length chunk-mode chunk with random contents (the size the actors send)."""
    hidden = hidden or ModelConfig().lstm_hidden
    rng = np.random.default_rng(seed)
    f32 = np.float32
    g = (rng.random(t) < 0.2).astype(np.uint8)
    a_ref = rng.uniform(-1, 1, (t, 2)).astype(f32)
    # physically possible values (Chunk.check bounds them): the stored action is a_ref where the expert flew,
    # an LSTM hidden state lies in [-1, 1]
    action = np.where(g[:, None] == 1, a_ref, rng.standard_normal((t, 2))).astype(f32)
    return Chunk(
        actor=ACTOR,
        episode=1,
        seq=0,
        version=1,
        scenario=3,
        t0=0,
        depth=rng.random((t, DEPTH_H, DEPTH_W), dtype=f32),
        features=rng.random((t, N_FEATURES), dtype=f32),
        action=action,
        a_ref=a_ref,
        g=g,
        reward=rng.standard_normal(t).astype(f32),
        terminated=np.zeros(t, np.uint8),
        truncated=np.zeros(t, np.uint8),
        logp=rng.standard_normal(t).astype(f32),
        next_depth=rng.random((DEPTH_H, DEPTH_W), dtype=f32),
        next_features=rng.random(N_FEATURES, dtype=f32),
        state=np.tanh(rng.standard_normal((4, hidden))).astype(f32),
    )


def make_weights(seed: int = 0) -> dict[str, np.ndarray]:
    """Tensors shaped like two (policy, value) nets of conv x4 + projection + LSTM + head: ~0.5 M float32."""
    m = ModelConfig()
    rng = np.random.default_rng(seed)
    shapes: dict[str, tuple[int, ...]] = {}
    for net in ("policy", "value"):
        c_in = 1
        for i, c in enumerate(m.conv_channels):
            shapes[f"{net}.conv{i}.weight"] = (c, c_in, 5, 5)
            shapes[f"{net}.conv{i}.bias"] = (c,)
            c_in = c
        flat = m.conv_channels[-1] * 2 + N_FEATURES  # 30 x 45 after four 2x2 pools is 1 x 2
        shapes[f"{net}.embed.weight"] = (m.frame_embed, flat)
        shapes[f"{net}.embed.bias"] = (m.frame_embed,)
        h = m.lstm_hidden
        shapes[f"{net}.lstm.weight_ih_l0"] = (4 * h, m.frame_embed)
        shapes[f"{net}.lstm.weight_hh_l0"] = (4 * h, h)
        shapes[f"{net}.lstm.bias_ih_l0"] = (4 * h,)
        shapes[f"{net}.lstm.bias_hh_l0"] = (4 * h,)
        out = 2 if net == "policy" else 1
        shapes[f"{net}.head.weight"] = (out, h)
        shapes[f"{net}.head.bias"] = (out,)
    shapes["policy.log_sigma"] = (2,)
    return {name: (rng.standard_normal(s) * 0.05).astype(np.float32) for name, s in shapes.items()}


# where `wide_tree_chunk` puts the tree: an array object's shape (a list of at most 8 sizes), its data (bytes),
# the whole field (an array object), or a scalar field (a number)
WIDE_TREE_PLACES = ("shape", "data", "field", "scalar")
_TREE_WIDTH = 16  # the traj schema's msgpack max_array_len: the widest list msgpack itself lets through


def _tree(depth: int) -> list:
    """A complete tree of `_TREE_WIDTH`-item lists, `depth` levels above lists of small ints (shared sublists:
    cheap to build, packed in full)."""
    node: list = list(range(_TREE_WIDTH))
    for _ in range(depth):
        node = [node] * _TREE_WIDTH
    return node


def wide_tree_chunk(data: bytes, where: str = "shape", field: str | None = None) -> tuple[bytes, int]:
    """The valid `traj` message `data` with a tree of small ints put at `where` (`WIDE_TREE_PLACES`) of the
    known array `field` (default: the message's last, so the decoder reads every other field first; the scalar
    place uses `seq`), filled greedily to just under the schema's byte limit; the message and how many ints it
    holds. Every list is at most 16 items, so msgpack's own limits pass it."""
    msg = msgpack.unpackb(data, raw=False)
    if field is None:
        field = [k for k, v in msg.items() if isinstance(v, dict)][-1]
    budget = codec.MAX_BYTES["traj"] - len(data) - 64  # what the field's own bytes may grow by
    top: list = []
    ints = 0
    for depth in range(4, -1, -1):  # subtrees of 1 M, 65 k, ... ints, largest first, while they fit
        sub = _tree(depth)
        size = len(msgpack.packb(sub))
        while len(top) < _TREE_WIDTH and size <= budget:
            top.append(sub)
            budget -= size
            ints += _TREE_WIDTH ** (depth + 1)
    if where == "shape":
        msg[field] = {**msg[field], "shape": top}
    elif where == "data":
        msg[field] = {**msg[field], "data": top}
    elif where == "field":
        msg[field] = top
    elif where == "scalar":
        msg["seq"] = top
    else:
        raise ValueError(f"where must be one of {WIDE_TREE_PLACES}, not {where!r}")
    return msgpack.packb(msg, use_bin_type=True), ints


def _median_s(fn: Callable[[], object], reps: int) -> float:
    fn()  # warm: the first call pays for imports and caches
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def rejection_cost(reps: int = 30) -> dict:
    """Median seconds to refuse each wide-tree chunk (`wide_tree_chunk`) against an accepted chunk's decode,
    with the same checks the learner runs; `worst_ratio` is the largest rejection over acceptance."""
    chunk = make_chunk()
    hidden = chunk.state.shape[1]
    good = codec.encode_chunk(chunk)

    def decode(b: bytes) -> Chunk:
        return codec.decode_chunk(b, hidden=hidden, known_actors={ACTOR}, expect_actor=ACTOR)

    accept_s = _median_s(lambda: decode(good), reps)
    trees = {}
    for where in WIDE_TREE_PLACES:
        payload, ints = wide_tree_chunk(good, where)
        try:
            decode(payload)
            raise RuntimeError(f"the wide-tree chunk ({where}) was accepted")
        except codec.WireError as e:
            err = e

        def refuse(payload: bytes = payload) -> None:
            with contextlib.suppress(codec.WireError):
                decode(payload)

        reject_s = _median_s(refuse, reps)
        trees[where] = {
            "bytes": len(payload),
            "ints": ints,
            "reject_us": reject_s * 1e6,
            "ratio": reject_s / accept_s,
            "reason": err.reason,
            "message_chars": len(str(err)),
        }
    return {
        "accepted_bytes": len(good),
        "accepted_decode_us": accept_s * 1e6,
        "wide_tree": trees,
        "worst_ratio": max(t["ratio"] for t in trees.values()),
    }


def _throughput(
    pub: zenoh.Publisher,
    sub_session: zenoh.Session,
    key: str,
    make: Callable[[], bytes],
    consume: Callable[[bytes], object],
    seconds: float,
) -> dict:
    """Push `make()` through `pub` for `seconds`; the consumer thread applies `consume` to each payload."""
    q = wire.BoundedQueue(4 * WINDOW)
    credit = threading.Semaphore(WINDOW)
    done = threading.Event()
    counts = {"n": 0, "bytes": 0, "errors": 0}

    def consumer() -> None:
        while not done.is_set():
            try:
                m = q.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                consume(m.payload)
            except codec.WireError:
                counts["errors"] += 1
            counts["n"] += 1
            counts["bytes"] += len(m.payload)
            credit.release()

    sub = wire.subscribe_to_queue(sub_session, key, q)
    worker = threading.Thread(target=consumer, name="bench-consumer", daemon=True)
    worker.start()
    lost = 0
    try:
        time.sleep(0.1)  # let the subscription reach the router
        warmup_end = time.perf_counter() + min(0.3, seconds / 5)
        stop = warmup_end + seconds
        start_n = start_b = None
        while True:
            now = time.perf_counter()
            if start_n is None and now >= warmup_end:
                start_n, start_b, t0 = counts["n"], counts["bytes"], now
            if now >= stop:
                break
            if not credit.acquire(timeout=1.0):
                lost += 1  # a chunk never arrived; carry on with one credit fewer rather than hang
                continue
            pub.put(make())
        n, b, elapsed = counts["n"] - start_n, counts["bytes"] - start_b, time.perf_counter() - t0
    finally:
        done.set()
        worker.join(timeout=2.0)
        sub.undeclare()
    return {
        "chunks": n,
        "chunks_per_s": n / elapsed,
        "mb_per_s": b / elapsed / 1e6,
        "dropped": q.dropped,
        "lost": lost,
        "errors": counts["errors"],
    }


def _percentile(xs: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(xs), p))


def _weights_latency(pub_session: zenoh.Session, sub_session: zenoh.Session, n: int, seconds: float) -> dict:
    tensors = make_weights()
    shapes = {k: v.shape for k, v in tensors.items()}
    key = keys.weights(RUN)
    q = wire.BoundedQueue(1)
    sub = wire.subscribe_to_queue(sub_session, key, q)
    pub = wire.declare_publisher(pub_session, key)
    lat, enc, dec = [], [], []
    size = 0
    try:
        time.sleep(0.1)
        deadline = time.perf_counter() + seconds
        for version in range(1, n + 1):
            if time.perf_counter() > deadline and len(lat) >= 5:
                break
            t0 = time.perf_counter()
            data = codec.encode_weights(version, tensors)
            t1 = time.perf_counter()
            pub.put(data)
            try:
                m = q.get(timeout=2.0)
            except queue.Empty:
                continue
            t2 = time.perf_counter()
            w = codec.decode_weights(m.payload, shapes, min_version=version)
            t3 = time.perf_counter()
            assert w.version == version
            size = len(data)
            lat.append(t3 - t0)
            enc.append(t1 - t0)
            dec.append(t3 - t2)
        # late joiner: ask the learner's queryable for the current weights
        latest = codec.encode_weights(n + 1, tensors)
        qable = wire.serve_bytes(pub_session, keys.weights_latest(RUN), lambda: latest)
        time.sleep(0.1)
        qlat = []
        for _ in range(max(3, min(10, len(lat)))):
            t0 = time.perf_counter()
            got = wire.query(sub_session, keys.weights_latest(RUN), timeout_s=2.0)
            if got is not None:
                codec.decode_weights(got, shapes)
                qlat.append(time.perf_counter() - t0)
        qable.undeclare()
    finally:
        pub.undeclare()
        sub.undeclare()
    ms = 1e3
    return {
        "bytes": size,
        "params": int(sum(t.size for t in tensors.values())),
        "n": len(lat),
        "latency_ms_median": statistics.median(lat) * ms,
        "latency_ms_p95": _percentile(lat, 95) * ms,
        "encode_ms_median": statistics.median(enc) * ms,
        "decode_ms_median": statistics.median(dec) * ms,
        "latest_query_ms_median": statistics.median(qlat) * ms if qlat else None,
    }


def _query_round_trip(answer_session: zenoh.Session, ask_session: zenoh.Session, seconds: float) -> dict:
    """An expert-sized query and reply (the actor's per-step round trip), with zenoh's callback run direct on
    its own thread (as `wire.query` does) against its default handler thread; the two take turns in rounds."""
    reply = b"r" * 64

    def on_query(q: zenoh.Query) -> None:
        q.reply(q.key_expr, reply)
        q.drop()

    key = f"{keys.run_prefix(RUN)}/expert/{ACTOR}"
    qable = answer_session.declare_queryable(key, wire.direct(on_query))
    time.sleep(0.3)
    rounds: dict[str, list[float]] = {"direct": [], "indirect": []}
    per_round = max(0.1, seconds / 12)
    try:
        for _ in range(6):
            for mode in rounds:
                lat: list[float] = []
                end = time.monotonic() + per_round
                while time.monotonic() < end:
                    t0 = time.perf_counter()
                    if wire.query(
                        ask_session, key, timeout_s=2.0, payload=b"q" * 96, indirect=mode == "indirect"
                    ):
                        lat.append(time.perf_counter() - t0)
                rounds[mode].append(statistics.median(lat) * 1e3 if lat else float("nan"))
    finally:
        qable.undeclare()
    medians = {m: statistics.median(v) for m, v in rounds.items()}
    return {
        "round_medians_ms": rounds,
        "median_ms": medians,
        "indirect_over_direct": medians["indirect"] / medians["direct"],
    }


def run(seconds: float = 5.0) -> dict:
    """Measure chunk throughput (codec vs raw Zenoh) and weights-broadcast latency; return the figures."""
    rejection = rejection_cost()  # no Zenoh: first, on a quiet process
    port = wire.free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    phase = max(0.5, seconds * 0.4)
    router = wire.open_session("router", listen=[endpoint])
    sessions: list[zenoh.Session] = []
    try:
        pub_s = wire.open_session("client", [endpoint])
        sessions.append(pub_s)
        sub_s = wire.open_session("client", [endpoint])
        sessions.append(sub_s)
        chunk = make_chunk()
        data = codec.encode_chunk(chunk)
        key = keys.traj(RUN, ACTOR)
        pub = wire.declare_publisher(pub_s, key)
        hidden = chunk.state.shape[1]

        def decode(b: bytes) -> Chunk:
            return codec.decode_chunk(b, hidden=hidden, known_actors={ACTOR}, expect_actor=ACTOR)

        raw = _throughput(pub, sub_s, key, lambda: data, lambda b: None, phase)
        full = _throughput(pub, sub_s, key, lambda: codec.encode_chunk(chunk), decode, phase)
        pub.undeclare()

        reps = 50
        t0 = time.perf_counter()
        for _ in range(reps):
            codec.encode_chunk(chunk)
        enc_us = (time.perf_counter() - t0) / reps * 1e6
        t0 = time.perf_counter()
        for _ in range(reps):
            decode(data)
        dec_us = (time.perf_counter() - t0) / reps * 1e6

        weights = _weights_latency(pub_s, sub_s, n=30, seconds=max(0.5, seconds * 0.2))
        expert_query = _query_round_trip(pub_s, sub_s, max(1.0, seconds * 0.4))
    finally:
        for s in sessions:
            s.close()
        router.close()
    return {
        "seconds_per_phase": phase,
        "endpoint": endpoint,
        "zenoh_version": metadata.version("eclipse-zenoh"),
        "chunk_bytes": len(data),
        "chunk_steps": len(chunk),
        "window": WINDOW,
        "raw": raw,
        "codec": {**full, "encode_us": enc_us, "decode_us": dec_us},
        "ratio": full["chunks_per_s"] / raw["chunks_per_s"] if raw["chunks_per_s"] else None,
        "rejection": rejection,
        "weights": weights,
        "expert_query": expert_query,
    }
