"""The pilot's take-over against `iarl sitl` with PX4's refusal of a pilot's switch to Offboard without a setpoint
stream (the actor commands Offboard on the pilot's hand-back), with a router and a learner on 127.0.0.1 (this
module's `cluster`, started once): a take-over during a link outage, both ways or only the vehicle's half, is
never overridden by a Hold or any mode command, before or after the link's return; and at PX4's 10 Hz
RC_CHANNELS (a vehicle that ignores the actor's request for 20 Hz) every one of 20 take-overs is decided within
0.2 s of the switch.

Times: the emulator's record and the actor's log lines both carry time.monotonic() of this host (one clock,
CLOCK_MONOTONIC), so the actor's decision is placed on the emulator's clock; each flight is bounded by its
waits, and every process is stopped by its PID.
"""

from __future__ import annotations

import re
import time

import pytest
from cluster_util import wait_for
from mavsdk_util import (
    actor_proc,
    check_alive,
    free_udp_port,
    mavsdk_cluster,
    mode_events,
    read_record,
    setpoints,
    sitl_proc,
)

SET_MODE = 176  # MAV_CMD_DO_SET_MODE
# the untrained policy flies at random between the pilot's turns: no geofence or goal ends a flight early
FAR = ["--geofence", "100", "--goal", "100,0", "--max-learner-gap", "0"]
IN_FLIGHT_S = 0.05  # a setpoint sent just before the switch reached the actor may still be on its way


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A router, a learner and the test's Tap (mavsdk_util.mavsdk_cluster), started once for this module."""
    yield from mavsdk_cluster(tmp_path_factory)


def takeovers_seen(text: str) -> list[tuple[float, str, str]]:
    """(decided, how, mode) of each take-over the actor logged: when (monotonic) it gave up control, and
    whether it saw the switch in RC_CHANNELS or the mode in HEARTBEAT."""
    out = []
    for ln in text.splitlines():
        if "the pilot took over (" in ln:
            mode = ln.split("the pilot took over (")[1].split(",")[0]
            how = "RC_CHANNELS" if "seen in RC_CHANNELS" in ln else "HEARTBEAT"
            out.append((float(ln.split("monotonic ")[1].split(")")[0]), how, mode))
    return out


def commands(rec: list[dict], number: int) -> list[dict]:
    return [e for e in rec if e["type"] == "command" and e["command"] == number]


OUTAGES = (
    (2.0, 3.0, 2.5),
    (11.0, 3.0, 12.5),
)  # (at, for, the pilot's take-over), seconds after the first offboard
PILOT_FOR = 6.0


@pytest.fixture(scope="module")
def outages(cluster):
    """Two vehicles hovering armed, a fresh actor each (--link-timeout 1) taking them on the pilot's hand-over.
    Twice the link goes for 3 s, both ways on one vehicle, only the vehicle's messages on the other, and the
    pilot takes over during it: 0.5 s in (before the actor can tell the link is lost) and 1.5 s in (after),
    holds the vehicle 6 s, through the link's return, and hands back."""
    flights = {}
    for name, flag in (("both", "--blackout"), ("fromveh", "--blackout-from-vehicle")):
        udp = free_udp_port()
        argv = ["--armed", "--scene", "empty", "--pilot-stick", "0,0", "--handover-after", "1"]
        for at, dur, take in OUTAGES:
            argv += [flag, f"{at}:{dur}", "--takeover", f"{take}:{PILOT_FOR}"]
        actor = actor_proc(cluster, name, ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "90",
                                           "--link-timeout", "1", "--link-lost-exit", "0", *FAR])  # fmt: skip
        wait_for(
            lambda a=actor: "connecting to the vehicle" in a.text(), 150, f"{name}'s connect wait", [actor]
        )
        sitl, record = sitl_proc(cluster, name, udp, argv)
        flights[name] = {"sitl": sitl, "actor": actor, "record": record}
    procs = [p for f in flights.values() for p in (f["sitl"], f["actor"])]

    def both_outages_over():
        check_alive(*procs)
        for f in flights.values():
            rec = read_record(f["record"])
            takes = [e for e in rec if e["type"] == "takeover"]
            # the actor's OFFBOARD command after the pilot's second hand-back: both take-overs are whole
            handbacks = [
                e for e in rec if e["type"] == "handback_switch" and len(takes) > 1 and e["t"] > takes[1]["t"]
            ]
            if not handbacks or not [e for e in commands(rec, SET_MODE) if e["t"] > handbacks[0]["t"]]:
                return False
        return True

    wait_for(both_outages_over, 180, "both outages, the take-overs and the hand-backs", procs)
    time.sleep(1.0)
    for f in flights.values():
        f["rec"], f["log"] = read_record(f["record"]), f["actor"].text()
    yield flights
    for f in flights.values():
        f["actor"].stop()
        f["sitl"].stop()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["both", "fromveh"])
@pytest.mark.parametrize("outage", [0, 1])
def test_a_takeover_during_a_link_outage_is_never_overridden_by_hold_or_any_mode_command(
    outages, name, outage
):
    f = outages[name]
    rec, text = f["rec"], f["log"]
    lost = [e for e in rec if e["type"] == "blackout"][outage]
    back = [e for e in rec if e["type"] == "link_back"][outage]
    take = [e for e in rec if e["type"] == "takeover"][outage]
    handback = next(e for e in rec if e["type"] == "handback_switch" and e["t"] > take["t"])
    assert lost["direction"] == ("both" if name == "both" else "from_vehicle")
    assert lost["t"] < take["t"] < back["t"] < handback["t"] - 2.0  # taken during the outage, held past it
    # no Hold, no mode command of any kind reaches the vehicle from the take-over to the pilot's hand-back
    assert not [e for e in commands(rec, SET_MODE) if take["t"] <= e["t"] <= handback["t"]]
    held = [e for e in mode_events(rec) if take["t"] <= e["t"] <= handback["t"]]
    assert [(e["to"], e["by"]) for e in held] == [("ALTCTL", "pilot")]  # the pilot's mode, kept throughout
    states = [e for e in rec if e["type"] == "state" and take["t"] + 0.1 < e["t"] < handback["t"]]
    assert states and {e["mode"] for e in states} == {"ALTCTL"}
    if name == "fromveh" and outage == 0:
        # only the vehicle's half was down: what the actor sent still arrived (its level setpoints, until it
        # knew the link lost), so a Hold would have reached the vehicle the pilot had taken
        assert [e for e in setpoints(rec) if take["t"] < e["t"] < back["t"]]
    if name == "both":
        assert not [e for e in rec if e["type"] in ("setpoint", "command") and lost["t"] < e["t"] < back["t"]]
    # the actor said each loss once and, after each return, found the pilot's mode and commanded nothing
    assert text.count("vehicle link lost: no MAVLink") == 2
    assert text.count("after the link's return the vehicle is in ALTCTL: commanding nothing") == 2
    # and it flew again only on the pilot's hand-back: its OFFBOARD command follows the switch
    entry = next(e for e in commands(rec, SET_MODE) if e["t"] > handback["t"])
    assert entry["params"][1] == 6 and entry["t"] - handback["t"] < 1.5


TAKEOVERS, PERIOD, PILOT_S = 20, 2.2, 1.0


@pytest.fixture(scope="module")
def twenty(cluster):
    """A vehicle hovering armed whose RC_CHANNELS stay at PX4's 10 Hz (--fixed-rates: the actor's request for
    20 Hz is acknowledged and ignored); the pilot takes over 20 times, 1 s each, 2.2 s apart, and hands back
    by the mode switch, which the emulator refuses as PX4 does (no setpoint stream): the actor commands
    Offboard. About 50 s of flight."""
    udp = free_udp_port()
    argv = ["--armed", "--scene", "empty", "--pilot-stick", "0.3,0", "--handover-after", "1", "--fixed-rates"]
    for k in range(TAKEOVERS):
        argv += ["--takeover", f"{2.0 + PERIOD * k:.1f}:{PILOT_S}"]
    actor = actor_proc(cluster, "twenty", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "90",
                                           *FAR])  # fmt: skip
    wait_for(lambda: "connecting to the vehicle" in actor.text(), 150, "the actor's connect wait", [actor])
    sitl, record = sitl_proc(cluster, "twenty", udp, argv)

    def all_taken_and_handed_back():
        check_alive(sitl, actor)
        rec = read_record(record)
        takes = [e for e in rec if e["type"] == "takeover"]
        return len(takes) >= TAKEOVERS and rec[-1]["t"] > takes[-1]["t"] + PILOT_S + 1.0

    wait_for(all_taken_and_handed_back, 60 + TAKEOVERS * PERIOD * 2, "20 take-overs", [sitl, actor])
    yield {"rec": read_record(record), "log": actor.text()}
    actor.stop()
    sitl.stop()


@pytest.mark.slow
def test_every_one_of_20_takeovers_at_a_10hz_rc_stream_is_decided_within_200ms(twenty):
    rec, text = twenty["rec"], twenty["log"]
    rc = [e for e in rec if e["type"] == "interval" and e["message"] == 65]
    assert rc and rc[0]["us"] == pytest.approx(50_000)  # the actor asked for 20 Hz ...
    # ... and the vehicle kept 10 Hz (measured over 20 arrivals: their jitter can round it to 9 or 11)
    said = re.search(r"RC_CHANNELS arrive at (\d+) Hz though 20 Hz was asked", text)
    assert said and 8 <= int(said.group(1)) <= 12, text[-2000:]
    takes = [e for e in rec if e["type"] == "takeover"]
    seen = takeovers_seen(text)
    assert len(takes) == TAKEOVERS
    latencies, hows = [], []
    for take in takes:
        decided, how, mode = min((s for s in seen if s[0] >= take["t"] - 0.002), key=lambda s: s[0])
        # mostly the switch in RC_CHANNELS; now and then the 1 Hz HEARTBEAT, sent with the mode of the moment,
        # falls between the switch and the next RC_CHANNELS and comes first: decided on its arrival as well
        assert mode == "ALTCTL" and how in ("RC_CHANNELS", "HEARTBEAT")
        latencies.append(decided - take["t"])
        hows.append(how)
        back = next(e for e in rec if e["type"] == "handback_switch" and e["t"] > take["t"])
        # the vehicle's side of it: no setpoint arrived later than the decision (and one on its way)
        assert not [e for e in setpoints(rec) if decided + IN_FLIGHT_S < e["t"] < back["t"]]
        # the pilot's hand-back was refused by the vehicle (no setpoint stream), the actor commanded Offboard
        refused = next(e for e in rec if e["type"] == "rejected" and e["t"] >= back["t"])
        assert refused["by"] == "pilot" and refused["t"] - back["t"] < 0.01
        entry = next(e for e in commands(rec, SET_MODE) if e["t"] > back["t"])
        assert entry["params"][1] == 6 and entry["result"] == 0 and entry["t"] - back["t"] < 1.0
    print(f"take-over latency at 10 Hz RC_CHANNELS over {len(latencies)}: worst {max(latencies) * 1000:.0f} ms, "
          f"median {sorted(latencies)[len(latencies) // 2] * 1000:.0f} ms, best {min(latencies) * 1000:.0f} ms; "
          f"{hows.count('RC_CHANNELS')} seen in RC_CHANNELS, {hows.count('HEARTBEAT')} in HEARTBEAT")  # fmt: skip
    assert all(0.0 <= x <= 0.2 for x in latencies), latencies
    assert hows.count("RC_CHANNELS") >= TAKEOVERS // 2  # the switch, not the heartbeat, is what is watched
