"""The real-drone path's transitions, each against its own `iarl sitl` emulator and a fresh MAVSDK actor on
127.0.0.1 with a router and a learner (this module's `cluster`, started once): a fresh actor next to an armed
vehicle in HOLD waits for the pilot's hand-back, a take-over at a 1 Hz HEARTBEAT is labelled from the switch and
stops the setpoints, a landing refuses the next hand-back; --arm arms only once everything is present and
disarms on exit; a hand-back refused in the air says why once; link blackout and a killed vehicle (no mode
command sent blind); a second actor on the vehicle's port, SIGINT in the connect wait, an unreadable channel map,
and a PX4 without the optional RC_MAP_OFFB_SW (one request, no retries).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from cluster_util import wait_for
from mavsdk_util import (
    RUN,
    actor_proc,
    check_alive,
    free_udp_port,
    mavsdk_cluster,
    mode_events,
    read_record,
    setpoints,
    sitl_proc,
)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A router, a learner and the test's Tap (mavsdk_util.mavsdk_cluster), started once for this module."""
    yield from mavsdk_cluster(tmp_path_factory)


IN_FLIGHT_S = (
    0.05  # a setpoint the actor sent just before the pilot's switch reached it may still be on its way
)


def takeovers_seen(text: str) -> list[tuple[float, float, str]]:
    """(arrived, detected, mode) of each take-over the actor saw in RC_CHANNELS, monotonic: the switch reached
    the actor at `arrived` (its guard blocks every setpoint from then on), its 10 Hz loop noticed at `detected`.
    On a loaded machine the switch's RC_CHANNELS can take tens of milliseconds to reach the actor's callback,
    and a setpoint sent meanwhile is no fault of the actor's."""
    out = []
    for ln in text.splitlines():
        if "the pilot took over (" in ln and "seen in RC_CHANNELS " in ln:
            mode = ln.split("the pilot took over (")[1].split(",")[0]
            after = float(ln.split("seen in RC_CHANNELS ")[1].split("s after")[0])
            detected = float(ln.split("monotonic ")[1].split(")")[0])
            out.append((detected - after, detected, mode))
    return out


def commands(rec: list[dict], number: int) -> list[dict]:
    return [e for e in rec if e["type"] == "command" and e["command"] == number]


@pytest.fixture(scope="module")
def transitions(cluster):
    """Armed in HOLD at start with a fresh actor; the pilot hands over 8 s in (channel 7), takes over 3 s
    after the first OFFBOARD for 2 s with fixed sticks, hands back, then lands armed at 24 s and works the
    hand-back switch again at 26 s. HEARTBEAT at 1 Hz. The emulator starts once the actor waits for it: the
    landing's time counts from the emulator's start, and an actor still loading (a loaded machine) would
    otherwise meet the landing during the take-over."""
    udp = free_udp_port()
    actor = actor_proc(cluster, "trans", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                          "--handback-channel", "7", "--max-learner-gap", "0"])  # fmt: skip
    wait_for(lambda: "connecting to the vehicle" in actor.text(), 150, "the actor's connect wait", [actor])
    sitl, record = sitl_proc(cluster, "trans", udp, [
        "--armed", "--start-mode", "HOLD", "--scene", "empty", "--pilot-stick", "0.5,-0.4", "--takeover", "3:2",
        "--handback", "channel", "--handback-channel", "7", "--handover-after", "8", "--land-at", "24",
        "--handback-at", "26"])  # fmt: skip

    def refused_after_landing():
        check_alive(sitl, actor)
        return "hand-back refused: on the ground" in actor.text()

    wait_for(refused_after_landing, 90, "the refused hand-back after the landing", [sitl, actor])
    time.sleep(1.0)
    yield {"rec": read_record(record), "log": actor.text(), "actor": actor, "sitl": sitl}
    actor.stop()
    sitl.stop()


@pytest.mark.slow
def test_fresh_actor_next_to_an_armed_vehicle_in_hold_waits_for_the_pilots_handback(transitions):
    rec, text = transitions["rec"], transitions["log"]
    handover = next(e for e in rec if e["type"] == "handback_switch")
    sp = setpoints(rec)
    # the actor was up and watching while the vehicle sat armed in HOLD, and did nothing
    assert text.index("waiting for the pilot's hand-back (vehicle in HOLD)") < text.index("entering offboard")
    assert sp and not [e for e in sp if e["t"] < handover["t"]]
    assert not [e for e in commands(rec, 176) if e["t"] < handover["t"]]  # no mode change either
    assert mode_events(rec)[0]["from"] == "HOLD" and mode_events(rec)[0]["by"] == "command"
    assert rec.index(sp[0]) < rec.index(mode_events(rec)[0])  # a setpoint first, then OFFBOARD
    assert mode_events(rec)[0]["t"] - sp[0]["t"] < 0.5


@pytest.mark.slow
def test_takeover_at_1hz_heartbeat_is_labelled_from_the_switch_within_200ms_and_stops_setpoints(
    cluster, transitions
):
    rec, text = transitions["rec"], transitions["log"]
    take = next(e for e in rec if e["type"] == "takeover")
    back = next(e for e in rec if e["type"] == "handback_switch" and e["t"] > take["t"])
    arrived, detected = next((a, d) for a, d, mode in takeovers_seen(text) if mode == "ALTCTL")
    assert 0.0 <= detected - take["t"] <= 0.2  # from RC_CHANNELS, not the next 1 Hz heartbeat
    assert take["t"] - 0.002 <= arrived <= detected  # (the log has milliseconds)
    # no setpoint at all reaches the vehicle after the switch reached the actor, until the pilot hands back
    assert not [e for e in setpoints(rec) if arrived + IN_FLIGHT_S < e["t"] < back["t"]]
    assert (
        len([e for e in setpoints(rec) if take["t"] < e["t"] < back["t"]]) <= 1
    )  # one was on its way at most
    first = setpoints(rec)[0]["t"]

    def chunks_through_takeover():
        chunks = cluster["tap"].of("trans")
        g = np.concatenate([c.g for c in chunks]) if chunks else np.zeros(0)
        return chunks if g.sum() >= 15 and not g[np.argmax(g) :].all() else None

    chunks = wait_for(chunks_through_takeover, 30, "trans's chunks", [transitions["actor"]])
    g = np.concatenate([c.g for c in chunks]).astype(bool)
    a_ref = np.concatenate([c.a_ref for c in chunks])
    start = int(np.argmax(g))
    ones = start + np.flatnonzero(np.cumprod(g[start:]))  # the first take-over's contiguous run
    # g = 0 steps only while the policy flew: (switch - first setpoint) / 0.1 s, to within 0.2 s
    assert ones[0] <= round((take["t"] - first) / 0.1) + 2
    assert 15 <= len(ones) <= 2.0 * 10 + 3
    assert np.allclose(a_ref[ones], [0.5, -0.4], atol=3e-3)  # the sticks are a_ref from the first g = 1 step


@pytest.mark.slow
def test_pilot_lands_armed_and_raises_the_switch_no_offboard_and_the_refusal_logged(cluster, transitions):
    rec, text = transitions["rec"], transitions["log"]
    landed = next(e for e in rec if e["type"] == "landed")
    assert landed["armed"]
    # the pilot switched to a pilot's mode and landed at once: nothing from the actor once it had the switch
    seen = [a for a, _d, _mode in takeovers_seen(text) if a <= landed["t"] + 0.2]
    assert seen, "the actor never saw the pilot take over for the landing"
    assert not [e for e in setpoints(rec) if e["t"] > seen[-1] + IN_FLIGHT_S]
    assert not [e for e in commands(rec, 176) if e["t"] > landed["t"] and e["params"][1] == 6]
    assert not [e for e in mode_events(rec) if e["t"] > landed["t"] and e["to"] == "OFFBOARD"]
    assert text.count("hand-back refused: on the ground") == 1
    # the landing's steps are no expert data: the episode ends once the vehicle is down, none starts after
    ends = [ln for ln in text.splitlines() if "ended (not recording under the pilot: " in ln]
    assert len(ends) == 1 and "m below 0.5 m (landing or landed)" in ends[0]
    assert " starts" not in text.split(ends[0], 1)[1]

    def landing_episode():
        chunks = cluster["tap"].of("trans")
        last = [c for c in chunks if c.ends_episode]
        return [c for c in chunks if c.episode == last[-1].episode] if last else None

    g = np.concatenate(
        [c.g for c in wait_for(landing_episode, 30, "the landing's chunks", [transitions["actor"]])]
    )
    trailing = len(g) - int(np.flatnonzero(g == 0)[-1]) - 1  # the landing take-over's g = 1 steps
    assert trailing <= 2, f"{trailing} steps of the landing recorded as expert data"


@pytest.mark.slow
def test_arm_without_depth_or_a_range_sensor_never_arms_and_says_what_is_missing(cluster):
    udp = free_udp_port()
    sitl, record = sitl_proc(
        cluster, "noarm", udp, ["--no-zenoh", "--scene", "empty", "--pilot", "none", "--ranges", "left,front"]
    )
    actor = actor_proc(
        cluster, "noarm", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60", "--arm"]
    )
    wait_for(lambda: "not arming (--arm)" in actor.text(), 60, "the actor's reason not to arm", [actor])
    time.sleep(3.0)
    assert actor.stop() == 0
    rec, text = read_record(record), actor.text()
    line = next(ln for ln in text.splitlines() if "not arming (--arm)" in ln)
    assert "no depth image" in line and "right (orientation 90" in line
    assert text.count("not arming (--arm)") == 1  # said once, not every tick
    assert not commands(rec, 400) and not [e for e in rec if e["type"] == "arm"]
    assert "armed" not in [ln.rsplit(" ", 1)[-1] for ln in text.splitlines()]
    sitl.stop()


@pytest.mark.slow
def test_arm_arms_once_everything_is_present_and_disarms_on_exit_when_it_never_left_the_ground(cluster):
    udp = free_udp_port()
    # --arm-on-ground: arming leaves the emulated vehicle armed and idle on the ground (no instant take-off)
    sitl, record = sitl_proc(
        cluster, "armexit", udp, ["--scene", "empty", "--pilot", "none", "--arm-on-ground"]
    )
    actor = actor_proc(cluster, "armexit", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                            "--arm", "--max-learner-gap", "0"])  # fmt: skip

    def armed():
        check_alive(sitl, actor)
        return [ln for ln in actor.text().splitlines() if ln.endswith(" INFO armed")]

    wait_for(armed, 90, "the actor to arm the vehicle", [sitl, actor])
    time.sleep(2.0)  # armed on the ground: the actor must neither take off nor enter offboard
    assert actor.stop() == 0
    time.sleep(0.5)
    sitl.stop()
    rec, text = read_record(record), actor.text()
    arming = [e for e in rec if e["type"] in ("arm", "disarm")]
    assert [(e["type"], e["by"]) for e in arming] == [("arm", "command"), ("disarm", "command")]
    assert not [e for e in rec if e["type"] == "state" and e["armed"] and e["t"] > arming[1]["t"] + 0.6]
    # it armed only once depth, the three ranges, position, RC and weights were all there, and said so once
    assert text.count("arming: depth, ranges, position, RC and weights are present") == 1
    assert "not arming (--arm)" not in text or text.index("not arming (--arm)") < text.index("arming: depth")
    assert text.count(" INFO armed") == 1
    if "no heartbeat yet" in text:  # the armed state is known only from HEARTBEAT: no arming before one
        assert text.index("no heartbeat yet") < text.index("arming: depth")
    assert "disarm: accepted (armed by this actor, it never left the ground)" in text
    assert not setpoints(rec) and not [e for e in commands(rec, 176) if e["params"][1] == 6]


@pytest.fixture(scope="module")
def refused_in_the_air(cluster):
    """Two vehicles hovering armed, each with a fresh actor the pilot hands back to twice (SIGUSR1 to `iarl
    sitl`): one actor's --alt-band is above the hover height, the other vehicle's camera never publishes."""
    flights = {}
    for name, sitl_args, actor_args in (
        ("highband", [], ["--alt-band", "1.5,3"]),
        ("nodepth", ["--no-zenoh"], []),
    ):
        udp = free_udp_port()
        sitl, record = sitl_proc(cluster, name, udp, ["--armed", "--scene", "empty", "--pilot-stick", "0,0",
                                                      "--handback", "channel", "--handback-channel", "7", *sitl_args])  # fmt: skip
        actor = actor_proc(cluster, name, ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                           "--handback-channel", "7", "--max-learner-gap", "0", *actor_args])  # fmt: skip
        flights[name] = {"sitl": sitl, "actor": actor, "record": record}
    procs = [p for f in flights.values() for p in (f["sitl"], f["actor"])]

    def watching():
        check_alive(*procs)
        return all("not fit to fly:" in f["actor"].text() for f in flights.values())

    wait_for(watching, 90, "both actors watching their vehicle", procs)
    time.sleep(1.0)
    for _ in range(2):  # the pilot raises the hand-back switch (held 1 s), twice
        for f in flights.values():
            os.kill(f["sitl"].pid, signal.SIGUSR1)
        time.sleep(3.0)
    for f in flights.values():
        check_alive(f["sitl"], f["actor"])
        f["log"] = f["actor"].text()
        f["rec"] = read_record(f["record"])
    yield flights
    for f in flights.values():
        f["actor"].stop()
        f["sitl"].stop()


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, reason",
    [("highband", "m outside the band 1.5..3 m (--alt-band)"), ("nodepth", "no depth image yet")],
)
def test_a_refused_handback_in_the_air_is_logged_with_its_reason_once_and_sends_no_offboard_entry(
    refused_in_the_air, name, reason
):
    f = refused_in_the_air[name]
    rec, text = f["rec"], f["log"]
    pulses = [e for e in rec if e["type"] == "handback_switch"]
    assert len(pulses) == 2
    assert all(e["ned"][2] < -0.9 for e in rec if e["type"] == "state")  # hovering: in the air all along
    refusals = [ln for ln in text.splitlines() if "hand-back refused" in ln]
    assert len(refusals) == 2 and all(reason in ln for ln in refusals)  # one line per hand-back, not per tick
    assert not setpoints(rec)  # not even the level setpoint that precedes an entry
    assert not [e for e in commands(rec, 176) if e["params"][1] == 6]  # no DO_SET_MODE OFFBOARD
    assert not [e for e in rec if e["type"] == "mode"]


@pytest.mark.slow
def test_link_blackout_and_a_killed_vehicle_say_link_lost_once_each_and_command_nothing_blind(cluster):
    udp = free_udp_port()
    sitl, record = sitl_proc(cluster, "link", udp, ["--armed", "--scene", "empty", "--pilot-stick", "0,0",
                                                    "--handover-after", "1", "--blackout", "2:4"])  # fmt: skip
    # --drain-timeout 1: the flight's last chunk stays unacknowledged (the learner trains per 100 frames)
    actor = actor_proc(cluster, "link", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                         "--link-timeout", "1", "--link-lost-exit", "5", "--max-learner-gap", "0",
                                         "--drain-timeout", "1"])  # fmt: skip
    wait_for(
        lambda: "vehicle link back" in actor.text(), 90, "the blackout and the link's return", [sitl, actor]
    )
    time.sleep(2.0)
    rec = read_record(record)
    blackout = next(e for e in rec if e["type"] == "blackout")
    back = next(e for e in rec if e["type"] == "link_back")
    assert [e for e in setpoints(rec) if e["t"] < blackout["t"]]  # the actor was flying when the link went
    assert not [e for e in setpoints(rec) if e["t"] > back["t"]]  # no flying again without a hand-back
    # no mode command while the pilot's switch could not be seen, nor after: PX4's offboard-loss failsafe
    # (COM_OF_LOSS_T, 1 s here) ended Offboard, and the actor found the vehicle in HOLD after the return
    assert not [e for e in commands(rec, 176) if e["t"] > blackout["t"]]
    failsafe = [e for e in mode_events(rec) if e["by"] == "failsafe"]
    assert [(e["from"], e["to"]) for e in failsafe] == [("OFFBOARD", "HOLD")]
    assert blackout["t"] + 1.0 - 0.1 <= failsafe[0]["t"] <= blackout["t"] + 1.0 + 0.2
    sitl.kill()
    killed = time.monotonic()
    wait_for(lambda: ": giving up" in actor.text(), 30, "the actor to give up", [actor], every=0.05)
    # --link-timeout, --link-lost-exit, --drain-timeout and a margin: the actor's own decision, timed at its
    # error line; the interpreter's exit after it (torch's teardown) takes seconds more on a loaded machine
    took = time.monotonic() - killed
    assert 1.0 + 5.0 - 0.2 <= took <= 1.0 + 5.0 + 1.0 + 2.0
    assert actor.proc.wait(timeout=30) == 2
    text = actor.text()
    lost = [ln for ln in text.splitlines() if "vehicle link lost: no MAVLink" in ln]
    assert len(lost) == 2  # once per loss
    assert "setpoints stopped and no mode command" in lost[0] and "the pilot had control" in lost[1]
    assert text.count("after the link's return the vehicle is in HOLD: commanding nothing") == 1
    assert "vehicle link lost for 5s (--link-lost-exit 5): giving up" in text
    # every stream stopped together: the hold is the link's, never a sensor's, however the streams' last
    # messages were spaced (the 10 Hz ranges used to go stale before the 1 s link timeout and take the blame)
    assert "range sensor" not in text and "ultrasonic" not in text and "position or attitude" not in text
    assert "RC_CHANNELS stale" not in text
    holds = [ln for ln in text.splitlines() if "holding level:" in ln]
    assert len(holds) <= 1 and all("vehicle link silent" in ln for ln in holds)
    assert len([ln for ln in text.splitlines() if "WARNING" in ln or "ERROR" in ln]) <= 6


@pytest.mark.slow
def test_second_actor_on_the_port_exits_with_one_line_and_sigint_in_the_connect_wait_stops_within_1s(cluster):
    udp = free_udp_port()
    first = actor_proc(
        cluster, "porta", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60"]
    )
    wait_for(
        lambda: "connecting to the vehicle" in first.text(), 60, "the first actor's connect wait", [first]
    )
    second = subprocess.run(
        [sys.executable, "-m", "services.actor.mavsdk_backend", "--actor", "portb", "--system-address",
         f"udpin://127.0.0.1:{udp}", "--run", RUN, "--connect", cluster["endpoint"]],
        capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    lines = [ln for ln in (second.stdout + second.stderr).splitlines() if ln.strip()]
    assert second.returncode == 2 and len(lines) == 1 and "already uses the vehicle connection" in lines[0]
    time.sleep(1.0)
    t = time.monotonic()
    os.kill(first.pid, signal.SIGINT)
    assert first.proc.wait(timeout=10) == 0
    assert time.monotonic() - t <= 1.0


@pytest.mark.slow
def test_an_unreadable_channel_map_is_one_line_and_no_flight(cluster):
    udp = free_udp_port()
    sitl, record = sitl_proc(
        cluster,
        "nomap",
        udp,
        ["--armed", "--scene", "empty", "--pilot", "none", "--hide-param", "RC_MAP_ROLL"],
    )
    actor = actor_proc(
        cluster, "nomap", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60"]
    )
    assert actor.proc.wait(timeout=60) == 2
    text = actor.text()
    assert "cannot read the vehicle parameter RC_MAP_ROLL" in text and "not flying" in text
    assert "Traceback" not in text and not setpoints(read_record(record))
    sitl.stop()


@pytest.mark.slow
def test_a_vehicle_without_the_optional_offboard_switch_parameter_costs_one_request_and_no_retries(cluster):
    udp = free_udp_port()
    # a PX4 without RC_MAP_OFFB_SW: it answers nothing for that name (MAVSDK's read would retry six times, 3 s)
    sitl, record = sitl_proc(cluster, "nooffb", udp, ["--armed", "--scene", "empty", "--pilot", "none", "--no-zenoh",
                                                      "--hide-param", "RC_MAP_OFFB_SW"])  # fmt: skip
    actor = actor_proc(
        cluster, "nooffb", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60"]
    )
    wait_for(lambda: "vehicle found" in actor.text(), 90, "the actor's vehicle parameters", [sitl, actor])
    time.sleep(0.5)
    assert actor.stop() == 0
    sitl.stop()
    rec, text = read_record(record), actor.text()
    asked = [e for e in rec if e["type"] == "param_read" and e["name"] == "RC_MAP_OFFB_SW"]
    assert len(asked) == 1 and not asked[0]["answered"]  # one request, never repeated
    assert "vehicle parameter RC_MAP_OFFB_SW: no answer to its one request, this vehicle has none" in text
    took = float(text.split("vehicle found (parameters read in ")[1].split("s)")[0])
    assert took < 3.0  # all the parameters in less than the six retries alone took
    found = next(ln for ln in text.splitlines() if "vehicle found" in ln)
    assert "mode switch ch5" in found and "offboard switch" not in found  # flies with the mode switch alone
