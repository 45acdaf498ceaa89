"""Zenoh transport on loopback only: 127.0.0.1, free ports chosen at runtime, multicast scouting off.

Every wait is bounded; every subprocess is killed by PID in a finally.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cluster_util import kill_piped, read_line

from iarl import metrics
from iarl.bench.transport import make_chunk
from iarl.trajectory import Chunk
from iarl.wire import codec, keys
from iarl.wire import session as wire
from iarl.wire.session import BoundedQueue, SessionError

HIDDEN = 16
REPO = Path(__file__).resolve().parents[1]
RUN = "test"
SETTLE_S = 5.0  # upper bound for a declaration to reach the other side; loops poll and leave early


def endpoint() -> str:
    return f"tcp/127.0.0.1:{wire.free_tcp_port()}"


@pytest.fixture(scope="module")
def router_ep():
    ep = endpoint()
    router = wire.open_session("router", listen=[ep])
    try:
        yield ep
    finally:
        router.close()


@pytest.fixture
def pair(router_ep):
    a = wire.open_session("client", [router_ep], connect_timeout_s=3.0)
    b = wire.open_session("client", [router_ep], connect_timeout_s=3.0)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def assert_same_chunk(a: Chunk, b: Chunk) -> None:
    assert (a.actor, a.episode, a.seq, a.version, a.scenario, a.t0) == (
        b.actor,
        b.episode,
        b.seq,
        b.version,
        b.scenario,
        b.t0,
    )
    for name in ("depth", "features", "action", "a_ref", "g", "reward", "terminated", "truncated", "logp"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    for name in ("next_depth", "next_features", "state", "context_depth", "context_features"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def put_until_seen(pub_session, key: str, q: BoundedQueue, payload: bytes) -> None:
    """Subscriptions propagate asynchronously: put a probe until the subscriber sees one, then empty its queue."""
    deadline = time.monotonic() + SETTLE_S
    while time.monotonic() < deadline:
        wire.put(pub_session, key, payload)
        try:
            q.get(timeout=0.05)
            time.sleep(0.05)
            q.drain()
            return
        except queue.Empty:
            continue
    raise AssertionError(f"subscriber on {key} saw nothing within {SETTLE_S} s")


# --- bounded queue (no network) -----------------------------------------------------------------------------------


def test_bounded_queue_policies() -> None:
    drops = []
    q = BoundedQueue(3, "drop_oldest", on_drop=lambda: drops.append(1))
    assert all(q.offer(i) for i in range(10))
    assert q.drain() == [7, 8, 9] and q.dropped == 7 and len(drops) == 7 and q.offered == 10
    q = BoundedQueue(3, "drop_newest")
    assert [q.offer(i) for i in range(5)] == [True, True, True, False, False]
    assert q.drain() == [0, 1, 2] and q.dropped == 2
    q.offer("x")
    assert q.get(timeout=0.1) == "x"
    with pytest.raises(ValueError):
        BoundedQueue(0)
    with pytest.raises(ValueError):
        BoundedQueue(1, "block")


def test_config_validation() -> None:
    for bad in ("127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "foo/x:1", ""):
        with pytest.raises(ValueError, match="endpoint"):
            wire.make_config("client", [bad])
    with pytest.raises(ValueError, match="connect"):
        wire.make_config("client", [])
    with pytest.raises(ValueError, match="listen"):
        wire.make_config("router")
    with pytest.raises(ValueError, match="mode"):
        wire.make_config("broker", ["tcp/127.0.0.1:1"])
    with pytest.raises(ValueError, match="both"):
        wire.make_config("client", ["tcp/127.0.0.1:1"], user="u")
    with pytest.raises(ValueError, match="TLS"):
        wire.make_config("client", ["tls/localhost:1"], tls={"bogus": 1})
    cfg = wire.make_config("client", ["tcp/127.0.0.1:1"], connect_timeout_s=2.5)
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("scouting/gossip/enabled") == "false"
    assert cfg.get_json("connect/timeout_ms") == "2500"
    assert cfg.get_json("connect/exit_on_failure") == "true"
    assert "tcp/127.0.0.1:0" in wire.make_config("peer").get_json("listen/endpoints")


# --- pub/sub, queries, liveliness ----------------------------------------------------------------------------------


def test_chunk_pub_sub_arrives_intact(pair) -> None:
    a, b = pair
    q = BoundedQueue(16)
    rejected = []
    sub = wire.subscribe_to_queue(
        b, keys.traj_all(RUN), q, max_bytes=codec.MAX_BYTES["traj"], on_reject=lambda *r: rejected.append(r)
    )
    try:
        put_until_seen(a, keys.traj(RUN, "probe"), q, b"probe")
        chunks = [make_chunk(hidden=HIDDEN, seed=i) for i in range(3)]
        for i, c in enumerate(chunks):
            c.seq = i
            wire.put(a, keys.traj(RUN, c.actor), codec.encode_chunk(c))
        got = [q.get(timeout=SETTLE_S) for _ in chunks]
        for c, m in zip(chunks, got, strict=True):
            assert m.key == keys.traj(RUN, c.actor)
            actor = keys.actor_of_traj_key(RUN, m.key)
            assert_same_chunk(c, codec.decode_chunk(m.payload, hidden=HIDDEN, expect_actor=actor))
        # a payload over max_bytes is counted, not copied into the queue
        wire.put(a, keys.traj(RUN, "big"), b"\x00" * (codec.MAX_BYTES["traj"] + 1))
        assert wire.wait_until(lambda: rejected, SETTLE_S)
        assert rejected[0][0] == "oversized" and q.qsize() == 0
    finally:
        sub.undeclare()


def test_full_queue_drops_instead_of_blocking(pair) -> None:
    a, b = pair
    q = BoundedQueue(2, "drop_oldest")
    sub = wire.subscribe_to_queue(b, keys.eval_results(RUN), q)
    try:
        put_until_seen(a, keys.eval_results(RUN), q, b"probe")
        base = q.offered
        n = 200
        for i in range(n):
            wire.put(a, keys.eval_results(RUN), b"%d" % i)
        # nobody consumes: every sample still reaches the callback, which returns at once and counts the drop
        assert wire.wait_until(lambda: q.offered - base == n, SETTLE_S), q.offered - base
        assert q.qsize() == 2 and q.dropped >= n - 2
        assert [m.payload for m in q.drain()] == [b"198", b"199"]  # the newest are kept
    finally:
        sub.undeclare()


class StalledQueue(BoundedQueue):
    """A queue whose `offer` waits for `gate`: a consumer that has fallen behind (a learner mid-update on a slow
    machine copies slower than a flood arrives)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.gate = threading.Event()

    def offer(self, item) -> bool:
        self.gate.wait(timeout=30.0)
        return super().offer(item)


def test_a_stalled_subscriber_holds_zenoh_back_instead_of_zenoh_buffering_for_it(pair) -> None:
    """While the copying thread is stalled, zenoh keeps at most SUBSCRIBER_CHANNEL_SAMPLES samples for it: the
    rest of a flood sent with drop-on-congestion is dropped upstream, not held in the subscriber's memory (zenoh's
    default handler holds 256 samples, 1 GiB of 4 MiB chunks, outside every bound of ours)."""
    a, b = pair
    q = StalledQueue(1000, "drop_oldest")
    sub = wire.subscribe_to_queue(b, keys.eval_results(RUN), q)
    try:
        q.gate.set()
        put_until_seen(a, keys.eval_results(RUN), q, b"probe")
        q.drain()
        q.gate.clear()
        n, size = 200, 1 << 20  # fewer than the 256 that zenoh's default handler would hold
        for i in range(n):
            wire.put(a, keys.eval_results(RUN), i.to_bytes(4, "big") * (size // 4), block=False)
        time.sleep(1.0)  # the flood has either reached the subscriber's side or been dropped on the way
        q.gate.set()
        time.sleep(1.0)  # whatever zenoh and the sockets still hold drains into the queue
        delivered = q.qsize()
        print(f"{delivered} of {n} 1 MiB samples delivered through a stalled subscriber")
        assert delivered < n // 2, delivered
        assert delivered >= 1  # the newest still come through once the thread is back
    finally:
        q.gate.set()
        sub.undeclare()


def test_queryable_answers_and_deadlines(pair) -> None:
    a, b = pair
    latest: dict[str, bytes | None] = {"w": None}
    weights = codec.encode_weights(5, {"w": np.ones(4, np.float32)})
    served = wire.serve_bytes(a, keys.weights_latest(RUN), lambda: latest["w"])
    held = BoundedQueue(4, "drop_newest")
    silent = wire.queryable_to_queue(a, keys.expert(RUN, "silent"), held)
    experts = BoundedQueue(4, "drop_newest")
    expert = wire.queryable_to_queue(a, keys.expert(RUN, "actor-0"), experts)
    stop = threading.Event()

    def expert_worker() -> None:
        while not stop.is_set():
            try:
                query = experts.get(timeout=0.05)
            except queue.Empty:
                continue
            eq = codec.decode_expert_query(query.payload.to_bytes())
            reply = codec.ExpertReply(eq.query_id, 1, np.array([0.25, -0.5], np.float32), 0.75)
            query.reply(query.key_expr, codec.encode_expert_reply(reply))
            query.drop()

    worker = threading.Thread(target=expert_worker, daemon=True)
    worker.start()
    try:
        # no weights yet: the queryable declines, the query ends early with None
        assert wire.wait_until(lambda: wire.query(b, keys.weights_latest(RUN), timeout_s=0.5) is None, 1.0)
        latest["w"] = weights
        got = None
        deadline = time.monotonic() + SETTLE_S
        while got is None and time.monotonic() < deadline:
            got = wire.query(b, keys.weights_latest(RUN), timeout_s=0.5)
        assert got == weights and codec.decode_weights(got).version == 5

        q = codec.ExpertQuery("actor-0", 99, 1, 10, np.zeros(3), np.ones(3), np.zeros(3))
        data = wire.query(b, keys.expert(RUN, "actor-0"), timeout_s=2.0, payload=codec.encode_expert_query(q))
        assert data is not None
        r = codec.decode_expert_reply(data, query_id=99)
        assert r.g == 1 and r.p == 0.75 and np.array_equal(r.a_ref, [0.25, -0.5])

        # nobody serves this key at all
        t0 = time.monotonic()
        assert wire.query(b, keys.expert(RUN, "nobody"), timeout_s=0.5) is None
        assert time.monotonic() - t0 < 1.5
        # a queryable that takes the query and never answers: None at the deadline
        t0 = time.monotonic()
        assert wire.query(b, keys.expert(RUN, "silent"), timeout_s=0.4) is None
        elapsed = time.monotonic() - t0
        assert 0.35 <= elapsed < 1.5, elapsed
        assert held.qsize() >= 1
    finally:
        stop.set()
        worker.join(timeout=2.0)
        for qy in held.drain():
            qy.drop()
        for d in (served, silent, expert):
            d.undeclare()


def test_liveliness(router_ep) -> None:
    watcher = wire.open_session("client", [router_ep])
    actor = wire.open_session("client", [router_ep])
    asker = wire.open_session("client", [router_ep])  # no liveliness subscriber here: see alive_names
    try:
        events = BoundedQueue(16)
        sub = wire.watch_alive(watcher, RUN, "actor", events)
        token = wire.declare_alive(actor, RUN, "actor", "actor-3")  # held: a dropped token is undeclared
        assert events.get(timeout=SETTLE_S) == ("actor", "actor-3", True)
        assert wire.alive_names(asker, RUN, "actor", timeout_s=1.0) == ["actor-3"]
        actor.close()  # a dead session's token goes with it: seen, not waited on
        del token
        assert events.get(timeout=SETTLE_S) == ("actor", "actor-3", False)
        sub.undeclare()
    finally:
        for s in (actor, watcher, asker):
            if not s.is_closed():
                s.close()


# --- failures with a deadline and one clear line -------------------------------------------------------------------


def test_unreachable_router_fails_within_deadline() -> None:
    ep = endpoint()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(SessionError) as info:
        wire.open_session("client", [ep], connect_timeout_s=1.0)
    elapsed = time.monotonic() - t0
    assert info.value.kind == "unreachable"
    assert 0.9 <= elapsed < 2.5, elapsed
    msg = str(info.value)
    assert "\n" not in msg and ep in msg and "within 1 s" in msg and "iarl router" in msg
    # peers get the same deadline (zenoh would otherwise retry in the background forever)
    t0 = time.monotonic()
    with pytest.raises(SessionError):
        wire.open_session("peer", [ep], connect_timeout_s=0.5)
    assert time.monotonic() - t0 < 2.0


def test_port_in_use_in_process(router_ep) -> None:
    with pytest.raises(SessionError) as info:
        wire.open_session("router", listen=[router_ep])
    assert info.value.kind == "port_in_use"
    assert (
        str(info.value) == f"{router_ep} is in use: stop the other router or pass --listen with another port"
    )


def test_usrpwd_and_learner_only_weights(tmp_path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("learner:lpw\nactor:apw\n")
    ep = endpoint()
    acl = wire.learner_only_weights_acl(["learner"], wire.usrpwd_users(str(users)))
    router = wire.open_session("router", listen=[ep], usrpwd_file=str(users), access_control=acl)
    sessions = []
    try:
        learner = wire.open_session("client", [ep], user="learner", password="lpw")
        actor = wire.open_session("client", [ep], user="actor", password="apw")
        other = wire.open_session("client", [ep], user="actor", password="apw")
        sessions += [learner, actor, other]
        with pytest.raises(SessionError) as info:
            wire.open_session("client", [ep], user="actor", password="wrong", connect_timeout_s=0.5)
        assert info.value.kind == "unreachable" and "user/password" in str(info.value)
        with pytest.raises(SessionError):
            wire.open_session("client", [ep], connect_timeout_s=0.5)  # no credentials at all

        q = BoundedQueue(8)
        # (a session's own puts reach its own subscribers without the router, so listen from another session)
        sub = wire.subscribe_to_queue(other, keys.weights(RUN), q)
        put_until_seen(learner, keys.weights(RUN), q, b"probe")
        wire.put(actor, keys.weights(RUN), b"forged")  # denied at the router
        wire.put(learner, keys.weights(RUN), b"real")
        assert q.get(timeout=SETTLE_S).payload == b"real"
        time.sleep(0.2)
        assert q.qsize() == 0
        sub.undeclare()
    finally:
        for s in sessions:
            s.close()
        router.close()
    with pytest.raises(ValueError, match="not in the user/password file"):
        wire.learner_only_weights_acl(["nobody"], ["actor"])
    bad = tmp_path / "bad.txt"
    bad.write_text("no colon here\n")
    with pytest.raises(ValueError, match="line 1"):
        wire.make_config("router", listen=[ep], usrpwd_file=str(bad))


def test_metrics_port_in_use() -> None:
    port = wire.free_tcp_port()
    with socket.socket() as s:
        s.bind(("0.0.0.0", port))
        s.listen()
        with pytest.raises(metrics.MetricsPortInUse, match=f"metrics port {port} is in use"):
            metrics.start_metrics_server(port)
    assert metrics.start_metrics_server(0) is None


# --- the router service as a real subprocess -----------------------------------------------------------------------


def _spawn_router(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen(
        [sys.executable, "-m", "services.router.main", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_router_service_relays_and_stops_cleanly() -> None:
    ep = endpoint()
    procs: list[subprocess.Popen] = []
    sessions = []
    try:
        router = _spawn_router("--listen", ep)
        procs.append(router)
        line = read_line(router.stdout, 20.0)
        assert line is not None and line.startswith("iarl router listening on " + ep), line

        a = wire.open_session("client", [ep], connect_timeout_s=3.0)
        b = wire.open_session("client", [ep], connect_timeout_s=3.0)
        sessions += [a, b]
        q = BoundedQueue(4)
        wire.subscribe_to_queue(b, keys.ack(RUN, "actor-0"), q)
        put_until_seen(a, keys.ack(RUN, "actor-0"), q, b"probe")
        wire.put(a, keys.ack(RUN, "actor-0"), codec.encode_ack("actor-0", [1, 2, 3]))
        assert codec.decode_ack(q.get(timeout=SETTLE_S).payload).seqs() == [1, 2, 3]

        # a second router on the same port: one line, exit code 2, no traceback
        second = _spawn_router("--listen", ep)
        procs.append(second)
        out, err = second.communicate(timeout=20)
        assert second.returncode == 2, (out, err)
        assert err.strip() == f"{ep} is in use: stop the other router or pass --listen with another port", err
        assert "Traceback" not in err and out == ""

        for s in sessions:
            s.close()
        sessions.clear()
        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=10) == 0
        rest = router.stderr.read()
        assert "Traceback" not in rest, rest
    finally:
        for s in sessions:
            s.close()
        for p in procs:
            kill_piped(p)
            for stream in (p.stdout, p.stderr):
                if stream is not None:
                    stream.close()


def test_router_service_bad_flags() -> None:
    procs = []
    try:
        for args, needle in (
            (["--listen", "nonsense"], "invalid endpoint"),
            (["--listen", "tcp/127.0.0.1:0"], "explicit port"),
            (["--listen", endpoint(), "--usrpwd-file", "/nonexistent/users.txt"], "cannot read"),
            (["--listen", endpoint(), "--learner-user", "learner"], "--usrpwd-file"),
        ):
            p = _spawn_router(*args)
            procs.append(p)
            out, err = p.communicate(timeout=20)
            assert p.returncode == 2 and needle in err and len(err.strip().splitlines()) == 1, (args, err)
    finally:
        for p in procs:
            kill_piped(p)
