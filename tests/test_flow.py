"""Flow control (iarl.flow): the ledger's rules directly, then real actors and a real learner over Zenoh."""

from __future__ import annotations

import contextlib
import json
import threading
import time

import pytest
import zenoh
from cluster_util import Proc, free_port, sample_value, try_scrape, wait_for, wait_port

from iarl.flow import GrantLedger, UpdateYield
from iarl.process import cpu_seconds
from iarl.wire import codec, keys
from iarl.wire.codec import GrantRequest

# --- the ledger ----------------------------------------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_grants_come_in_slices_and_never_exceed_the_epoch() -> None:
    ledger = GrantLedger(slice_frames=100, lease_s=10)
    ledger.open(version=3, frames=250)
    g = ledger.request(GrantRequest("a", 0, 0))
    assert (g.state, g.limit, g.version, g.epoch) == ("open", 100, 3, 1)
    # asking again before the slice is flown gives nothing more: an actor is at most one slice ahead
    assert ledger.request(GrantRequest("a", 1, 40)).limit == 100
    b = ledger.request(GrantRequest("b", 0, 0))
    assert b.limit == 100
    assert ledger.request(GrantRequest("a", 1, 100)).limit == 150  # only 50 of the epoch's 250 were left
    assert not ledger.complete()
    spent = ledger.request(GrantRequest("b", 1, 100))
    assert (spent.state, spent.limit) == ("wait", 100)  # the epoch is fully granted
    assert ledger.request(GrantRequest("a", 1, 150)).state == "wait"
    assert ledger.complete()
    assert ledger.frames_granted == 250


def test_a_count_can_neither_shrink_nor_pass_its_grant() -> None:
    ledger = GrantLedger(slice_frames=100)
    ledger.open(0, 1000)
    ledger.request(GrantRequest("a", 0, 0))
    ledger.request(GrantRequest("a", 1, 10_000))  # claims far more than it was granted: capped at 100
    assert ledger.outstanding() == 100  # the second slice it got is not flown yet
    assert ledger.granted("a") == 200


def test_an_actor_joining_mid_epoch_gets_a_grant() -> None:
    ledger = GrantLedger(slice_frames=50)
    ledger.open(0, 1000)
    for flown in (0, 50, 100):
        ledger.request(GrantRequest("a", 1 if flown else 0, flown))
    late = ledger.request(GrantRequest("late", 0, 0))
    assert (late.state, late.limit) == ("open", 50)


def test_a_silent_actor_is_written_off_and_its_frames_go_to_others() -> None:
    clock = Clock()
    ledger = GrantLedger(slice_frames=100, lease_s=5, clock=clock)
    ledger.open(0, 200)
    ledger.request(GrantRequest("a", 0, 0))
    ledger.request(GrantRequest("b", 0, 0))
    ledger.request(GrantRequest("b", 1, 100))  # b done; a vanished holding 100
    assert not ledger.complete()
    clock.t = 6.0
    assert ledger.outstanding() == 0 and ledger.frames_written_off == 100
    assert ledger.request(GrantRequest("b", 1, 100)).limit == 200  # b gets a's slice
    assert not ledger.complete()
    ledger.request(GrantRequest("b", 1, 200))
    assert ledger.complete()


def test_closed_epoch_says_wait_and_a_new_epoch_starts_every_count_at_zero() -> None:
    ledger = GrantLedger(slice_frames=100)
    ledger.open(0, 100)
    ledger.request(GrantRequest("a", 0, 0))
    ledger.close()
    assert ledger.request(GrantRequest("a", 1, 100)).state == "wait"
    ledger.open(1, 100)
    g = ledger.request(GrantRequest("a", 1, 100))  # its count is of the old epoch
    assert (g.epoch, g.version, g.limit, g.state) == (2, 1, 100, "open")


def test_grant_messages_round_trip_and_reject_bad_states() -> None:
    g = codec.Grant(epoch=2, version=7, limit=300, state="open")
    assert codec.decode_grant(codec.encode_grant(g)) == g
    r = GrantRequest("actor0", 2, 120)
    assert codec.decode_grant_request(codec.encode_grant_request(r)) == r
    bad = codec._pack("grant", {"epoch": 1, "version": 0, "limit": 5, "state": "fly-anyway"})
    with pytest.raises(codec.WireError) as e:
        codec.decode_grant(bad)
    assert e.value.reason == "bad_value"


def test_update_yield_waits_while_the_learner_updates_and_at_most_max_wait_after_its_last_word() -> None:
    clock = Clock()
    turns = UpdateYield(max_wait_s=120.0, clock=clock)
    assert not turns.should_wait()  # nothing heard: a learner that never says is not waited for
    turns.on_status("collecting")
    assert not turns.should_wait()
    clock.t = 10.0
    turns.on_status("updating")
    clock.t = 129.0
    assert turns.should_wait()
    clock.t = 130.5
    assert not turns.should_wait()  # it said "updating" 120.5 s ago and nothing since: it died or hangs
    turns.on_status("updating")  # a new update: wait again
    assert turns.should_wait()
    for state in ("collecting", "done", "stopped"):
        turns.on_status("updating")
        turns.on_status(state)
        assert not turns.should_wait()


def test_update_yield_wait_returns_at_stop_and_adds_up_what_it_waited() -> None:
    turns = UpdateYield(max_wait_s=60.0)
    stop = threading.Event()
    turns.on_status("updating")
    threading.Timer(0.3, lambda: turns.on_status("collecting")).start()
    waited = turns.wait(stop, poll_s=0.01)
    assert 0.25 <= waited < 5.0 and turns.waited_s == waited
    turns.on_status("updating")
    threading.Timer(0.2, stop.set).start()
    assert turns.wait(stop, poll_s=0.01) < 5.0  # SIGINT is not held up by a learner mid-update
    assert turns.wait(stop) == pytest.approx(0.0, abs=0.05)


# --- real processes ------------------------------------------------------------------------------------------

pytest_slow = pytest.mark.slow


class FakeLearner:
    """A test-side learner: serves weights/latest and grants exactly what the test says, counts chunks."""

    def __init__(self, endpoint: str, run: str) -> None:
        from iarl.config import ModelConfig
        from iarl.policy.model import PolicyRunner
        from iarl.wire.session import open_session

        self.session = open_session("client", [endpoint], connect_timeout_s=5.0)
        self.run = run
        self.weights_queries = 0
        self.weights = codec.encode_weights(0, PolicyRunner(ModelConfig(), "chunk").export_weights())
        self.budget = 0  # frames each actor may fly in all
        self.requests = 0
        self.frames = 0
        self.lock = threading.Lock()
        self._q = [
            self.session.declare_queryable(keys.weights_latest(run), self._on_weights),
            self.session.declare_queryable(keys.grant_all(run), self._on_grant),
        ]
        self._sub = self.session.declare_subscriber(keys.traj_all(run), self._on_chunk)

    def _on_weights(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, self.weights)
        query.drop()
        with self.lock:
            self.weights_queries += 1

    def say(self, state: str) -> None:
        """Put a learner status message, as the learner does when an update starts and ends."""
        self.session.put(
            keys.status(self.run, "learner"), json.dumps({"state": state, "version": 0}).encode()
        )

    def _on_grant(self, query: zenoh.Query) -> None:
        req = codec.decode_grant_request(query.payload.to_bytes())
        with self.lock:
            self.requests += 1
            limit = self.budget
        state = "open" if limit > req.flown else "wait"
        query.reply(query.key_expr, codec.encode_grant(codec.Grant(1, 0, limit, state)))
        query.drop()

    def _on_chunk(self, sample: zenoh.Sample) -> None:
        chunk = codec.decode_chunk(sample.payload.to_bytes())
        with self.lock:
            self.frames += len(chunk)

    def close(self) -> None:
        self._sub.undeclare()
        for q in self._q:
            q.undeclare()
        self.session.close()


@contextlib.contextmanager
def _router_and_fake_learner(tmp_path, run: str):
    """A real router and a FakeLearner on it; yields (endpoint, procs, fake); the test appends its own
    processes to procs, and all of them are stopped, newest first, with the fake's session closed."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Proc("router", ["router", "--listen", endpoint], tmp_path)
    procs = [router]
    fake = None
    try:
        wait_port(port, 20, router)
        fake = FakeLearner(endpoint, run)
        yield endpoint, procs, fake
    finally:
        for p in reversed(procs):
            p.stop()
        if fake is not None:
            fake.close()


@pytest_slow
def test_an_actor_flies_exactly_its_grant_and_a_stalled_learner_stops_collection(tmp_path) -> None:
    mport = free_port()
    run = "flow1"
    with _router_and_fake_learner(tmp_path, run) as (endpoint, procs, fake):
        fake.budget = 200
        actor_argv = ["actor", "--actor", "a0", "--algo", "ppo", "--run", run, "--connect", endpoint]
        actor = Proc("actor", [*actor_argv, "--metrics-port", str(mport)], tmp_path)
        procs.append(actor)
        wait_for(lambda: fake.frames >= 200, 120, "the granted 200 frames", procs)
        # the learner now grants nothing more, as a stalled one would: collection must stop, not queue up
        asked = fake.requests
        time.sleep(3.0)
        flown = sample_value(try_scrape(mport) or {}, "iarl_actor_frames_total")
        assert fake.frames == 200
        assert flown == 200  # frames flown, not only frames published
        assert actor.alive() and fake.requests > asked  # still there, asking
        fake.budget = 300
        wait_for(lambda: fake.frames >= 300, 60, "the next 100 frames", procs)
        time.sleep(1.5)
        assert fake.frames == 300


@pytest_slow
def test_learner_grants_a_late_actor_mid_iteration_and_counts_lag_drops(tmp_path) -> None:
    from iarl.algos.batch import synthetic_chunks
    from iarl.config import AlgoConfig
    from iarl.wire.session import open_session

    port, lport = free_port(), free_port()
    endpoint, run = f"tcp/127.0.0.1:{port}", "flow2"
    common = ["--run", run, "--connect", endpoint]
    router = Proc("router", ["router", "--listen", endpoint], tmp_path)
    procs = [router]
    try:
        wait_port(port, 20, router)
        learner_argv = ["learner", "--algo", "ppo", "--preset", "smoke", "--iteration-frames", "100000"]
        learner_argv += ["--threads", "1", "--run-dir", str(tmp_path / "l"), "--metrics-port", str(lport)]
        procs.append(Proc("learner", learner_argv + common, tmp_path))
        procs.append(Proc("a0", ["actor", "--actor", "a0", "--algo", "ppo", *common], tmp_path))

        def accepted(actor: str) -> float:
            m = try_scrape(lport) or {}
            return sample_value(m, "iarl_learner_chunks_accepted_total", actor=actor) or 0.0

        wait_for(lambda: accepted("a0") > 0, 120, "a0's first chunks", procs)
        procs.append(
            Proc("a1", ["actor", "--actor", "a1", "--algo", "ppo", "--seed", "1", *common], tmp_path)
        )
        wait_for(lambda: accepted("a1") > 0, 120, "the late actor's chunks", procs)
        m = try_scrape(lport) or {}
        assert sample_value(m, "iarl_learner_version") == 0  # still inside the first iteration

        # a chunk from a version the learner has not made is outside the lag bound: dropped and counted
        chunk = synthetic_chunks(1, AlgoConfig(), seed=3)[0]
        chunk.actor, chunk.version = "ghost", 5
        s = open_session("client", [endpoint], connect_timeout_s=5.0)
        try:
            s.put(keys.traj(run, "ghost"), codec.encode_chunk(chunk))

            def stale() -> float:
                m = try_scrape(lport) or {}
                return sample_value(m, "iarl_learner_frames_dropped_total", reason="stale") or 0.0

            wait_for(lambda: stale() >= len(chunk), 30, "the stale chunk counted", procs)
            assert stale() == len(chunk)
        finally:
            s.close()
    finally:
        for p in reversed(procs):
            p.stop()


def _cpu_over(pid: int, seconds: float) -> float:
    start = cpu_seconds(pid)
    time.sleep(seconds)
    return cpu_seconds(pid) - start


@pytest_slow
def test_the_evaluator_pauses_while_the_learner_says_it_updates_and_at_most_max_yield(tmp_path) -> None:
    mport = free_port()
    run = "flow3"
    with _router_and_fake_learner(tmp_path, run) as (endpoint, procs, fake):
        argv = ["evaluator", "--run", run, "--connect", endpoint, "--nice", "0", "--max-yield", "6"]
        argv += ["--out", str(tmp_path / "eval.jsonl"), "--metrics-port", str(mport)]
        evaluator = Proc("evaluator", argv, tmp_path)
        procs.append(evaluator)
        # it asked for the latest weights, then flies the 10 test scenes twice (tens of seconds on 2 cores)
        wait_for(lambda: fake.weights_queries > 0, 120, "the evaluator's weights query", procs)
        assert _cpu_over(evaluator.pid, 1.5) > 0.5  # evaluating
        fake.say("updating")
        time.sleep(0.3)
        paused = _cpu_over(evaluator.pid, 3.0)
        assert paused < 0.3, f"the evaluator used {paused:.2f} s of CPU in 3 s while the learner updated"
        time.sleep(3.5)  # the learner said nothing more: after --max-yield 6 s it goes on by itself
        assert _cpu_over(evaluator.pid, 1.5) > 0.5
        fake.say("updating")
        time.sleep(0.3)
        assert _cpu_over(evaluator.pid, 1.5) < 0.2
        fake.say("collecting")  # the update is over: it resumes at once
        time.sleep(0.2)
        assert _cpu_over(evaluator.pid, 1.5) > 0.5
        assert not (tmp_path / "eval.jsonl").exists()  # all of it happened inside the first evaluation
        yielded = sample_value(try_scrape(mport) or {}, "iarl_eval_yield_seconds_total")
        assert yielded is not None and 7.0 < yielded < 12.0  # about 6 s, then about 1.8 s
