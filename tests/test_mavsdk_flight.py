"""The real-drone path end to end: MAVSDK actors flying `iarl sitl`, the PX4-like MAVLink vehicle emulator, on
127.0.0.1 with a router and a learner (this module's `cluster`, started once). One flight, in which the pilot
takes over and hands back, serves in order the end-to-end test (the take-over recorded as g = 1 with the pilot's
sticks as a_ref, accepted by the learner), the pilot console's telemetry, the tilt clamp and the spool across a
learner outage; three more flights show the stale-depth hold, the geofence and the hand-back by switch.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from cluster_util import Proc, sample_value, try_scrape, wait_for
from mavsdk_util import (
    check_alive,
    mavsdk_cluster,
    mode_events,
    read_record,
    setpoints,
    start_flight,
)

EPS = 1e-6
CLAMP = 0.1


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A router, a learner and the test's Tap (mavsdk_util.mavsdk_cluster), started once for this module."""
    yield from mavsdk_cluster(tmp_path_factory)


TAKEOVER_AT, TAKEOVER_FOR = 4.0, 3.0


@pytest.fixture(scope="module")
def flight(cluster):
    """Scene 0, the pilot takes over 4 s after the first OFFBOARD for 3 s flying pi_ref's a_ref."""
    f = start_flight(
        cluster, "drone0",
        ["--scene", "0", "--takeover", f"{TAKEOVER_AT}:{TAKEOVER_FOR}", "--handover-after", "1"],
        ["--arm", "--max-learner-gap", "0"],
    )  # fmt: skip
    procs = [f["sitl"], f["actor"], cluster["procs"]["learner"]]

    def handed_back_and_flying():
        check_alive(f["sitl"], f["actor"])
        rec = read_record(f["record"])
        take = [e for e in mode_events(rec) if e["by"] == "pilot" and e["to"] == "ALTCTL"]
        back = [e for e in rec if e["type"] == "handback_switch" and take and e["t"] > take[0]["t"]]
        return back and any(e["t"] > back[0]["t"] + 2.0 for e in setpoints(rec))

    wait_for(handed_back_and_flying, 150, "the pilot's take-over and hand-back, then 2 s of flight", procs)
    return f


@pytest.mark.slow
def test_end_to_end_arms_flies_offboard_and_records_the_pilots_takeover_as_g1_with_its_sticks(
    cluster, flight
):
    rec = read_record(flight["record"])
    modes = mode_events(rec)
    arm = next(e for e in rec if e["type"] == "arm")
    # the actor takes the vehicle only on the pilot's hand-back (the mode switch to OFFBOARD), which the vehicle
    # refuses without a setpoint stream, as PX4: the actor sends a setpoint and commands OFFBOARD on seeing it
    entry = next(e for e in modes if e["to"] == "OFFBOARD")
    handover = [e for e in rec if e["type"] == "handback_switch" and e["t"] < entry["t"]][-1]
    refused = next(e for e in rec if e["type"] == "rejected" and e["t"] >= handover["t"])
    assert arm["by"] == "command" and arm["t"] <= handover["t"]
    assert refused["by"] == "pilot" and refused["t"] == handover["t"]
    assert entry["by"] == "command" and handover["t"] < entry["t"] < handover["t"] + 1.0
    assert not [e for e in setpoints(rec) if e["t"] < handover["t"]]  # nothing sent before the hand-back
    assert not [e for e in modes if e["to"] == "OFFBOARD" and e["by"] == "pilot"]
    entry = {"t": setpoints(rec)[0]["t"]}  # the first flown OFFBOARD (the take-over windows count from it)
    take = next(e for e in modes if e["by"] == "pilot" and e["to"] == "ALTCTL")
    back = next(e for e in rec if e["type"] == "handback_switch" and e["t"] > take["t"])
    assert take["t"] - entry["t"] == pytest.approx(TAKEOVER_AT, abs=0.3)
    # the actor stops sending once it sees the pilot's switch, and resumes after the hand-back
    assert not [e for e in setpoints(rec) if take["t"] + 0.2 < e["t"] < back["t"]]
    assert [e for e in setpoints(rec) if back["t"] < e["t"] < back["t"] + 1.0]
    assert not [e for e in modes if e["by"] == "failsafe"]

    tap = cluster["tap"]
    sticks = np.array([e["a_ref_rc"] for e in rec if e["type"] == "stick"])
    assert len(sticks) > 10 and np.abs(sticks).max() > 0.05  # pi_ref really moved the sticks

    def recorded_takeover():
        chunks = tap.of("drone0")
        g = np.concatenate([c.g for c in chunks]) if chunks else np.zeros(0)
        return chunks if g.sum() >= 0.6 * TAKEOVER_FOR * 10 and g[-1] == 0 else None

    chunks = wait_for(recorded_takeover, 60, "the take-over's chunks", [flight["actor"]])
    g = np.concatenate([c.g for c in chunks])
    a_ref = np.concatenate([c.a_ref for c in chunks])
    action = np.concatenate([c.action for c in chunks])
    assert 0.6 * TAKEOVER_FOR * 10 <= g.sum() <= 1.2 * TAKEOVER_FOR * 10 + 3
    ones = np.flatnonzero(g)
    assert (np.diff(ones) == 1).all() and g[: ones[0]].sum() == 0  # one contiguous intervention after g = 0
    # every a_ref under the pilot is a stick position the emulated pilot set (read back through RC_CHANNELS)
    # (the first step may still read the centred sticks the pilot had when flipping the switch)
    moved = [a for a in a_ref[ones] if a.any()]
    assert len(moved) >= len(ones) - 2
    for a in moved:
        assert np.abs(sticks - a).max(axis=1).min() < 1e-4
    assert np.array_equal(action[ones], a_ref[ones])  # a_mix is the pilot's action where g = 1
    assert not a_ref[g == 0].any()
    assert all(c.scenario == 1000 and c.state.shape[0] == 4 for c in chunks)

    def accepted():
        m = try_scrape(cluster["ports"]["learner"])
        return m is not None and (sample_value(m, "iarl_learner_chunks_accepted", actor="drone0") or 0) > 0

    wait_for(accepted, 30, "the learner to accept drone0's chunks", [cluster["procs"]["learner"]])


@pytest.mark.slow
def test_the_flight_is_on_the_pilot_consoles_telemetry_at_a_bounded_rate_with_the_pilots_sticks(
    cluster, flight
):
    from iarl.wire.telemetry import PERIOD_S

    tel = cluster["tap"].telemetry_of("drone0")
    assert len(tel) > 20, "the MAVSDK actor put no telemetry for the pilot console"
    msgs = [m for _, m in tel]
    assert {m.backend for m in msgs} == {"mavsdk"} and {m.scenario for m in msgs} == {-1}  # no known map
    span = tel[-1][0] - tel[0][0]
    assert len(tel) <= span / PERIOD_S + 3  # the tap's bound, 10 Hz, whatever the actor's step rate
    assert any(m.depth.max() > m.depth.min() for m in msgs)  # the camera's depth, not a blank image
    sticks = np.array([e["a_ref_rc"] for e in read_record(flight["record"]) if e["type"] == "stick"])
    piloted = [m for m in msgs if m.g == 1]
    assert piloted and all(m.p == 1.0 for m in piloted)  # the radio's pilot, not a probability
    moved = [m.a_ref for m in piloted if m.a_ref.any()]
    assert moved and all(np.abs(sticks - a).max(axis=1).min() < 1e-4 for a in moved)
    flown = [m for m in msgs if m.g == 0]
    assert flown and not any(m.a_ref.any() for m in flown)  # no pilot input while the policy flies
    # the position is the simulation's frame of the entry: the drone starts near the scene's start, flies on
    assert max(m.interventions for m in msgs) >= len(piloted)
    assert max(float(np.hypot(*(m.pos[:2] - msgs[0].pos[:2]))) for m in msgs) > 0.5


@pytest.mark.slow
def test_commanded_tilt_never_exceeds_the_clamp(flight):
    sp = setpoints(read_record(flight["record"]))
    tilt = np.array([[abs(e["roll"]), abs(e["pitch"])] for e in sp])
    assert len(tilt) > 50
    assert tilt.max() <= CLAMP + EPS
    assert (tilt >= CLAMP - 1e-4).any()  # the untrained policy's samples do hit the clamp


@pytest.mark.slow
def test_spool_delivers_every_chunk_exactly_once_across_a_learner_outage(cluster, flight):
    procs, tap = cluster["procs"], cluster["tap"]
    spool = flight["spool"]
    files = lambda: sorted(p.name for p in spool.glob("*.chunk"))  # noqa: E731
    procs["learner"].kill()  # a crash: no goodbye, no last ack
    down = time.monotonic()
    # chunks recorded while no learner runs pile up in the spool (those before the crash may still be there too:
    # nothing is acked before a checkpoint holds it)
    recorded_since_crash = lambda: [  # noqa: E731
        s for (actor, s), t in tap.first_seen.items() if actor == "drone0" and t > down
    ]
    wait_for(
        lambda: len(recorded_since_crash()) >= 2 and len(files()) >= 2,
        30,
        "chunks piling up in the spool",
        [flight["actor"]],
    )
    procs["learner"] = Proc("learner", cluster["learner_argv"], cluster["logs"])
    up = time.monotonic()
    wait_for(
        lambda: any(t > up for t, _ in tap.acked("drone0")),
        60,
        "acks from the restarted learner",
        [procs["learner"]],
    )
    during_outage = {s for (actor, s), t in tap.first_seen.items() if actor == "drone0" and down < t < up}
    # the learner acks a chunk only once the checkpoint holding its update is on disk: wait for the chunks
    # recorded during the outage to be trained, checkpointed and acknowledged (their files leave the spool)
    wait_for(
        lambda: during_outage and during_outage <= {s for t, s in tap.acked("drone0") if t > up},
        90,
        "the outage's chunks acknowledged after a checkpoint",
        [flight["actor"], procs["learner"]],
    )
    # a clean stop ends offboard, records the last chunk and waits a moment for acks; chunks of an iteration the
    # learner has not trained yet stay in the spool, unacknowledged, for the actor's next start
    assert flight["actor"].stop(timeout=20) == 0
    seq_of = lambda name: int(name.split("-v")[0])  # noqa: E731
    left = {seq_of(n) for n in files()}
    published = {c.seq for c in tap.of("drone0")}
    acks = tap.acked("drone0")
    first = {s for t, s in acks if t < down}  # acknowledged by the learner that crashed
    second = {s for t, s in acks if t > up}  # by the restarted one
    assert not left & (first | second), "an acknowledged chunk was kept in the spool"
    assert first | second | left == published  # every chunk recorded reached a learner or waits in the spool
    assert not first & second  # and once acknowledged, it was never taken again
    assert during_outage <= second  # recorded during the outage, delivered after it

    def second_learner_took_each_once():
        m = try_scrape(cluster["ports"]["learner"])
        count = m and sample_value(m, "iarl_learner_chunks_accepted", actor="drone0")
        acked = {s for t, s in tap.acked("drone0") if t > up}
        # each chunk counted once: every acknowledged one, plus at most the untrained ones left in the spool
        return count is not None and len(acked) <= count <= len(acked | left)

    wait_for(
        second_learner_took_each_once,
        5,
        "the restarted learner's count to match its acks and the spool",
        [procs["learner"]],
    )
    log = flight["actor"].text()
    assert "ending offboard, Hold" in log
    flight["sitl"].stop()


@pytest.fixture(scope="module")
def safety_flights(cluster):
    stale = start_flight(
        cluster,
        "stale",
        ["--scene", "empty", "--pilot-stick", "0,0", "--depth-pause", "3:5", "--handover-after", "1"],
        ["--arm", "--hold-timeout", "1.5"],
    )
    fence = start_flight(
        cluster,
        "fence",
        ["--scene", "empty", "--pilot-stick", "0,0", "--wind", "0.5,0", "--handover-after", "1"],
        ["--arm", "--geofence", "1.0"],
    )
    switch = start_flight(
        cluster, "switch",
        ["--armed", "--scene", "empty", "--pilot-stick", "0.4,-0.3", "--takeover", "2:2", "--handback", "channel", "--handback-channel", "7", "--handover-after", "1"],
        ["--handback-channel", "7"],
    )  # fmt: skip
    yield stale, fence, switch
    for f in (stale, fence, switch):
        f["actor"].stop()
        f["sitl"].stop()


@pytest.mark.slow
def test_stale_depth_makes_the_actor_hold_level_then_command_hold(cluster, safety_flights):
    stale, _, _ = safety_flights
    procs = [stale["sitl"], stale["actor"]]

    def held():
        check_alive(*procs)
        rec = read_record(stale["record"])
        return rec if any(e["to"] == "HOLD" for e in mode_events(rec)) else None

    rec = wait_for(held, 150, "the stale-depth Hold", procs)
    pause = next(e for e in rec if e["type"] == "depth_pause")["t"]
    hold = next(e for e in mode_events(rec) if e["to"] == "HOLD")
    assert hold["by"] == "command"  # the actor's, not the vehicle's offboard-loss failsafe
    assert (
        pause + 0.5 + 1.5 - 0.3 <= hold["t"] <= pause + 0.5 + 1.5 + 2.0
    )  # --max-obs-age, then --hold-timeout
    level = [e for e in setpoints(rec) if pause + 0.8 < e["t"] < hold["t"] - 0.1]
    assert len(level) >= 5 and all(abs(e["roll"]) < EPS and abs(e["pitch"]) < EPS for e in level)
    before = [e for e in setpoints(rec) if e["t"] < pause]
    assert any(abs(e["roll"]) > 0.01 for e in before)  # it was flying the policy until then
    assert "holding level: depth image" in stale["actor"].text()


@pytest.mark.slow
def test_leaving_the_geofence_ends_offboard(cluster, safety_flights):
    _, fence, _ = safety_flights
    procs = [fence["sitl"], fence["actor"]]

    def fenced():
        check_alive(*procs)
        rec = read_record(fence["record"])
        hold = [e for e in mode_events(rec) if e["to"] == "HOLD"]
        return (rec, hold[0]) if hold and rec[-1]["t"] > hold[0]["t"] + 1.0 else None

    rec, hold = wait_for(fenced, 150, "the geofence Hold", procs)
    assert hold["by"] == "command" and hold["from"] == "OFFBOARD"
    # heading north: forward is north, right is east; the wind pushes it east, out of the 1 m box
    off = [
        max(abs(e["ned"][0]), abs(e["ned"][1]))
        for e in rec
        if e["type"] == "state" and abs(e["t"] - hold["t"]) < 0.6
    ]
    assert off and max(off) >= 0.9
    assert not [e for e in setpoints(rec) if e["t"] > hold["t"] + 0.5]  # offboard ended: no more setpoints
    assert "geofence" in fence["actor"].text()
    for f in safety_flights:
        sp = setpoints(read_record(f["record"]))
        assert max(max(abs(e["roll"]), abs(e["pitch"])) for e in sp) <= CLAMP + EPS


@pytest.mark.slow
def test_pilot_hands_back_with_the_switch_and_the_actor_never_arms_unasked(cluster, safety_flights):
    switch = safety_flights[2]
    procs = [switch["sitl"], switch["actor"]]

    def handed_back():
        check_alive(*procs)
        rec = read_record(switch["record"])
        entries = [e for e in mode_events(rec) if e["to"] == "OFFBOARD" and e["by"] == "command"]
        return rec if len(entries) >= 2 and rec[-1]["t"] > entries[1]["t"] + 3.0 else None

    rec = wait_for(handed_back, 150, "the hand-back by switch and 3 s of flight after it", procs)
    assert not [e for e in rec if e["type"] == "arm" or (e["type"] == "command" and e["command"] == 400)]
    take = next(e for e in rec if e["type"] == "takeover")
    pulse = next(e for e in rec if e["type"] == "handback_switch" and e["t"] > take["t"])
    entry = [e for e in mode_events(rec) if e["to"] == "OFFBOARD" and e["by"] == "command"][1]
    assert pulse["t"] < entry["t"] < pulse["t"] + 1.0  # the actor restarted offboard on the switch
    assert next(e for e in setpoints(rec) if e["t"] > pulse["t"])["t"] <= entry["t"]  # a setpoint first

    def chunks_after_handback():
        chunks = cluster["tap"].of("switch")
        g = np.concatenate([c.g for c in chunks]) if chunks else np.zeros(0)
        return chunks if g.sum() >= 12 and g[-1] == 0 else None

    chunks = wait_for(chunks_after_handback, 30, "switch's chunks", procs)
    g = np.concatenate([c.g for c in chunks]).astype(bool)
    a_ref = np.concatenate([c.a_ref for c in chunks])[g]
    sticks = np.array([e["a_ref_rc"] for e in rec if e["type"] == "stick"])
    assert np.allclose(sticks, sticks[0]) and sticks[0] == pytest.approx([0.4, -0.3], abs=3e-3)
    moved = a_ref[a_ref.any(axis=1)]
    assert len(moved) >= g.sum() - 2 and np.allclose(moved, sticks[0], atol=1e-4)
    m = try_scrape(switch["metrics"])
    assert m is not None and sample_value(m, "iarl_actor_intervened_frames", actor="switch") == g.sum()
