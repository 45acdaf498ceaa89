"""The real-drone actor's safety rules without processes: which steps under the pilot are expert data (a landed
vehicle's are not), when a Hold may go out (never on a stale RC_CHANNELS, never against the pilot's switch), what
the state machine commands through a lost link and after its return, that a take-over in RC_CHANNELS wakes the
decision loop at once, and the emulator's PX4 rules the actor is tested against (the pilot's switch to Offboard
refused without a setpoint stream, RC_CHANNELS a periodic stream whose rate SET_MESSAGE_INTERVAL sets).

The state machine runs here on a fake vehicle (the real `Telemetry` and take-over guard, a recorder of the
commands sent) and the real clock: each case sets when each stream last arrived, relative to now.
"""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import pytest

from iarl.mavlink import px4
from services.actor.mavsdk_safety import State, TakeoverGuard, hold_refusal, pilot_step_refusal

FLOOR = 0.5  # --alt-band's default bottom


@pytest.mark.parametrize(
    "armed, in_air, altitude, recorded",
    [
        (True, True, 1.0, True),  # flying at the policy's height: expert data
        (True, True, FLOOR, True),  # at the band's bottom still
        (True, True, 0.3, False),  # the landing's last metre (or the land detector not yet tripped)
        (True, True, 0.0, False),  # on the ground, before PX4's land detector says so
        (True, False, 0.0, False),  # landed, armed (the pilot's landing)
        (True, False, 1.0, False),  # the land detector says landed: believed whatever the altitude
        (False, False, 0.0, False),  # disarmed on the ground
        (False, True, 1.0, False),  # disarmed (a stale in-air flag): nothing flies
    ],
)
def test_steps_under_the_pilot_are_expert_data_only_in_the_air(armed, in_air, altitude, recorded):
    why = pilot_step_refusal(armed=armed, in_air=in_air, altitude=altitude, floor=FLOOR)
    assert (why is None) is recorded, why


OK = dict(link_up=True, rc_age=0.05, max_rc_age=0.5, taken_over=False, pilot_selects=None, pilot_mode=None)


@pytest.mark.parametrize(
    "change, words",
    [
        ({}, None),  # everything fresh, the switch away from the pilot's modes: Hold may go out
        ({"link_up": False}, "link is lost"),
        ({"rc_age": 0.6}, "RC_CHANNELS 0.6s old"),  # a stale reading authorises nothing
        ({"rc_age": math.inf}, "RC_CHANNELS"),  # never heard
        ({"taken_over": True}, "took over"),
        ({"pilot_selects": "POSCTL"}, "selects POSCTL"),
        ({"pilot_mode": "ALTCTL"}, "in ALTCTL"),
        ({"link_up": False, "pilot_selects": "POSCTL"}, "link is lost"),
    ],
)
def test_hold_is_refused_whenever_the_pilots_switch_is_not_seen_away_from_the_pilots_modes(change, words):
    why = hold_refusal(**(OK | change))
    assert why is None if words is None else words in why


# --- the state machine on a fake vehicle ----------------------------------------------------------------------


class FakeVehicle:
    """The real Telemetry; the commands the actor sends, recorded."""

    def __init__(self) -> None:
        from services.actor.mavsdk_telemetry import Telemetry

        self.tel = Telemetry()
        self.modes: list[str] = []
        self.setpoints = 0

    def set_mode(self, mode: str) -> bool:
        self.modes.append(mode)
        return True

    def send_attitude(self, *_a) -> None:
        self.setpoints += 1

    def ack(self, _name: str, _since: float) -> str | None:
        return None

    def keep_rc_rate(self, _now: float) -> None:
        pass

    def rc_rate_again(self) -> None:
        pass


class FakeEpisodes:
    def __init__(self) -> None:
        self.episode, self.episodes, self.version = None, 0, 1
        self.steps: list[tuple[int, float]] = []
        self.ended: list[str] = []

    def new(self, _frame, _goal) -> None:
        self.episode = object()

    def step(self, g, _a_ref, s, _depth):
        self.steps.append((g, s.altitude))
        return (0.0, 0.0)

    def end(self, why: str, _snap) -> None:
        if self.episode is not None:
            self.ended.append(why)
            self.episode = None

    def relabel_pending(self, _a) -> None:
        pass


SW = px4.ModeSwitch(5, px4.RcChannel(), ("POSCTL", "STABILIZED", "MANUAL", "ALTCTL", "HOLD", "OFFBOARD"))


def machine(handback_channel: int = 0):
    from iarl.config import SimConfig
    from services.actor.mavsdk_flags import build_parser
    from services.actor.mavsdk_machine import MavsdkActor

    args = build_parser().parse_args(["--actor", "t", "--max-learner-gap", "0", "--link-timeout", "1"])
    args.handback_channel = handback_channel
    depth = SimpleNamespace(frame=SimpleNamespace(stamp=time.time(), depth=None), arrived=time.monotonic())
    uplink = SimpleNamespace(depth=depth, learner_gone_for=lambda _now: None)
    counter = SimpleNamespace(inc=lambda: None)
    m = {
        "obs_age": SimpleNamespace(set=lambda _v: None),
        "holds": SimpleNamespace(labels=lambda **_k: counter),
    }
    v, eps = FakeVehicle(), FakeEpisodes()
    actor = MavsdkActor(
        args, threading.Event(), vehicle=v, uplink=uplink, episodes=eps, m=m, guard=TakeoverGuard(SW),
        stick=px4.StickMap(), switch=SW, hover=0.5, sim=SimConfig(),
    )  # fmt: skip
    return actor, v, eps


def hear(v: FakeVehicle, t: float, *, mode: str = "OFFBOARD", switch: str = "OFFBOARD", altitude: float = 1.0,
         in_air: bool = True, hb: bool = True) -> None:  # fmt: skip
    """Every stream of the vehicle heard at `t` (HEARTBEAT only with `hb`), the pilot's switch at `switch`."""
    tel = v.tel
    tel.rc, tel.rc_t = {1: 1500, 2: 1500, 5: SW.pwm_for(switch)}, t
    tel.pos, tel.pos_t, tel.att, tel.att_t = (0.0, 0.0, -altitude, 0.0, 0.0, 0.0), t, (0.0, 0.0, 0.0), t
    tel.ranges, tel.ranges_t = [4.0, 4.0, 4.0], [t, t, t]
    tel.armed, tel.in_air = True, in_air
    if hb:
        tel.mode, tel.hb_t = mode, t


def flying(handback_channel: int = 0):
    """The actor in control, flying offboard, its entry two heartbeats ago."""
    actor, v, eps = machine(handback_channel)
    now = time.monotonic()
    hear(v, now)
    actor.guard.arm(v.tel.snapshot().rc)
    actor.state, actor.enter_sent_t, actor.hb_confirmed = State.FLYING, now - 2.0, True
    return actor, v, eps


def lose_link(actor, v, silent_s: float) -> float:
    """The vehicle last heard `silent_s` ago; the link watch runs; returns now."""
    now = time.monotonic()
    hear(v, now - silent_s)
    actor._track_link(now)
    assert not actor._watch_link(now)
    return now


def link_back(actor, v, **heard) -> None:
    now = time.monotonic()
    hear(v, now, **heard)
    actor._track_link(now)
    assert actor._watch_link(now)
    actor._after_link_return(now, v.tel.snapshot())


@pytest.mark.parametrize("mode, switch", [("ALTCTL", "ALTCTL"), ("HOLD", "OFFBOARD"), ("POSCTL", "POSCTL")])
def test_a_lost_link_commands_nothing_and_its_return_leaves_the_pilots_or_the_failsafes_mode(mode, switch):
    actor, v, _eps = flying()
    lose_link(actor, v, 1.2)
    assert actor.state is State.WAITING and v.modes == []  # no Hold at the loss: the switch cannot be seen
    setpoints = v.setpoints
    for _ in range(3):  # the outage lasts: still nothing, whatever the period
        lose_link(actor, v, 3.0)
    assert v.modes == [] and v.setpoints == setpoints
    link_back(actor, v, mode=mode, switch=switch)  # the pilot took over meanwhile, or PX4's failsafe held it
    for _ in range(3):
        actor._after_link_return(time.monotonic(), v.tel.snapshot())
    assert v.modes == [] and actor.recheck_until is None


def test_after_the_links_return_a_vehicle_still_in_offboard_gets_one_hold_on_fresh_telemetry():
    actor, v, _eps = flying()
    lose_link(actor, v, 1.2)
    link_back(actor, v, hb=False)  # streams back, no HEARTBEAT since: the mode is not known yet
    assert v.modes == [] and actor.recheck_until is not None
    now = time.monotonic()
    hear(v, now, mode="OFFBOARD", switch="OFFBOARD")
    actor._after_link_return(now, v.tel.snapshot())
    actor._after_link_return(now, v.tel.snapshot())
    assert v.modes == ["HOLD"]  # once


def test_after_the_links_return_offboard_in_heartbeat_but_the_switch_at_a_pilots_mode_gets_no_hold():
    actor, v, _eps = flying()
    lose_link(actor, v, 1.2)
    link_back(actor, v, mode="OFFBOARD", switch="POSCTL")  # the switch moved after that HEARTBEAT went out
    assert v.modes == []


def test_no_heartbeat_after_the_links_return_gives_up_the_check_and_commands_nothing(monkeypatch):
    from services.actor import mavsdk_machine

    monkeypatch.setattr(mavsdk_machine, "LINK_RECHECK_S", 0.05)
    actor, v, _eps = flying()
    lose_link(actor, v, 1.2)
    link_back(actor, v, hb=False)
    time.sleep(0.1)
    actor._after_link_return(time.monotonic(), v.tel.snapshot())
    assert v.modes == [] and actor.recheck_until is None


@pytest.mark.parametrize(
    "handback_channel, switch, rc_age, sent",
    [
        (0, "OFFBOARD", 0.05, True),  # the switch at Offboard, fresh: Hold goes out
        (
            0,
            "POSCTL",
            0.05,
            False,
        ),  # the switch gives the pilot the vehicle (its RC_CHANNELS not watched yet)
        (0, "OFFBOARD", 0.7, False),  # RC_CHANNELS stale: the switch may have moved
        (7, "ALTCTL", 0.05, True),  # hand-back by channel 7: the switch left at its slot of the entry
        (7, "POSCTL", 0.05, False),  # ... moved from it to another pilot's mode
    ],
)
def test_every_hold_passes_the_pilots_switch_first(handback_channel, switch, rc_age, sent):
    actor, v, eps = machine(handback_channel)
    now = time.monotonic()
    hear(v, now, switch="ALTCTL" if handback_channel else "OFFBOARD")
    actor.guard.arm(v.tel.snapshot().rc)  # the entry, with the switch where it was
    actor.state, actor.enter_sent_t, actor.hb_confirmed = State.FLYING, now - 2.0, True
    hear(v, now - rc_age, switch=switch)
    actor.guard.disarm()  # this RC_CHANNELS reached no guard: the Hold's own check must see it
    actor._hold(now, "geofence")
    assert v.modes == (["HOLD"] if sent else [])
    assert actor.state is State.WAITING  # refused or not, the actor lets go and sends no more setpoints


def test_a_takeover_in_rc_channels_or_heartbeat_wakes_the_decision_loop_at_once():
    actor, v, _eps = flying()
    t = time.monotonic()
    threading.Timer(0.02, lambda: actor.guard.on_rc({5: SW.pwm_for("ALTCTL")}, time.monotonic())).start()
    assert actor._sleep_until(t + 2.0)  # woken: the take-over is decided now, not at the next tick
    assert time.monotonic() - t < 0.5 and actor.guard.blocked()
    t = time.monotonic()
    threading.Timer(
        0.02, lambda: v.tel.on_mode_hook("POSCTL")
    ).start()  # a HEARTBEAT with a pilot's mode first
    assert actor._sleep_until(t + 2.0) and time.monotonic() - t < 0.5
    actor.state = State.WAITING  # a wake while the actor has no vehicle is no reason to step early
    actor.wake.set()
    t = time.monotonic()
    assert not actor._sleep_until(t + 0.15) and time.monotonic() - t >= 0.14


def test_the_pilots_steps_stop_being_recorded_when_the_vehicle_lands():
    actor, v, eps = machine()
    actor.state, actor.frame = State.PILOT, object()
    for altitude, in_air in ((1.0, True), (1.0, True), (0.0, True), (0.0, False), (0.0, False)):
        now = time.monotonic()
        hear(v, now, mode="ALTCTL", switch="ALTCTL", altitude=altitude, in_air=in_air)
        actor._piloting(now, v.tel.snapshot(), True, False)
    assert eps.steps == [(1, 1.0), (1, 1.0)]  # in the air only
    assert len(eps.ended) == 1 and "altitude 0.00 m below 0.5 m" in eps.ended[0]
    assert v.modes == [] and v.setpoints == 0  # the pilot flies: nothing commanded


# --- the emulator's PX4 rules -----------------------------------------------------------------------------------


def _emulator(**kw):
    pytest.importorskip("pymavlink")
    from pymavlink.dialects.v20 import common as mav

    from iarl.mavlink.vehicle import EmulatedVehicle

    out: list[bytes] = []
    events: list[dict] = []
    v = EmulatedVehicle(out.append, on_event=events.append, now=0.0, armed=True, **kw)
    return v, mav.MAVLink(None, srcSystem=245, srcComponent=190), out, events, mav


def _rc_times(out: list[bytes], mav) -> list[float]:
    parser = mav.MAVLink(None)
    return [
        m.time_boot_ms / 1000
        for d in out
        for m in parser.parse_buffer(d) or []
        if m.get_type() == "RC_CHANNELS"
    ]


def test_emulator_refuses_the_pilots_switch_to_offboard_without_a_setpoint_stream_as_px4():
    from iarl.mavlink import frames

    v, gcs, _out, events, mav = _emulator(start_mode="ALTCTL")
    assert not v.pilot_switch("OFFBOARD", 1.0)
    assert v.mode == "ALTCTL" and v.mode_switch.selected(v.rc) == "OFFBOARD"  # the switch moved, PX4 did not
    assert events[-1] | {"t": 0} == {"type": "rejected", "t": 0, "mode": "OFFBOARD", "by": "pilot",
                                     "why": "no setpoint stream"}  # fmt: skip
    assert not v.pilot_switch("OFFBOARD", 1.1)  # no change of slot: PX4 does nothing
    sp = gcs.set_attitude_target_encode(0, 1, 1, 7, frames.euler_to_quaternion(0, 0, 0), 0, 0, 0, 0.5)
    v.pilot_switch("ALTCTL", 2.0)
    v.receive(sp.pack(gcs), 2.0)
    assert v.pilot_switch("OFFBOARD", 2.4) and v.mode == "OFFBOARD"  # a setpoint within 0.5 s: accepted
    v.pilot_switch("ALTCTL", 3.0)
    assert not v.pilot_switch("OFFBOARD", 3.0) and v.mode == "ALTCTL"  # 1 s after the last setpoint


@pytest.mark.parametrize("fixed, hz", [(False, 20.0), (True, 10.0)])
def test_emulator_streams_rc_channels_periodically_at_the_rate_asked_unless_its_rates_are_fixed(fixed, hz):
    v, gcs, out, _events, mav = _emulator(fixed_rates=fixed)
    t = 0.0
    while t < 1.0:  # a second at the default 10 Hz
        v.tick(t)
        t += 0.005
    ask = gcs.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 65, 50_000, 0, 0, 0, 0, 0)
    v.receive(ask.pack(gcs), t)
    out.clear()
    v.pilot_switch("POSCTL", t + 0.013)  # the switch moves between two messages: no message at once
    while t < 3.0:
        v.tick(t)
        t += 0.005
    times = _rc_times(out, mav)
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    assert len(times) == pytest.approx(2.0 * hz, abs=2)
    assert max(gaps) <= 1.0 / hz + 0.006 and min(gaps) >= 1.0 / hz - 0.006
