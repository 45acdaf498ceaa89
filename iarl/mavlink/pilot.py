"""The emulator's safety pilot: takes the vehicle out of OFFBOARD, flies it with the sticks, hands it back.

When to take over: scripted windows (seconds after the vehicle first entered OFFBOARD) or the project's
simulated pilot rule (`iarl.expert.gate.SafetyPilot`: predicted clearance below a margin, with reaction delay,
minimum hold and hysteresis). What the sticks do meanwhile: the reference policy's a_ref (planner + MPC of
`iarl.expert.expert.Expert`) or a fixed deflection, written as PWMs with the vehicle's RC calibration, so an
actor that reads RC_CHANNELS and normalises them with RCx_MIN/TRIM/MAX recovers a_ref.

How to hand back: "mode" flips the mode switch (RC_MAP_FLTMODE) to its OFFBOARD slot (the emulator, as PX4,
refuses Offboard without a live setpoint stream and stays in the pilot's mode, so the actor commands Offboard on
seeing the switch), "channel" raises a hand-back switch channel for a second, on which the actor itself starts
offboard (see the actor's --handback-channel). Every mode change of the pilot moves the mode switch first, so
the next RC_CHANNELS (PX4's 10 Hz stream, or the rate the actor asked for) shows it while HEARTBEAT shows the
new mode up to a second later, as on PX4. A take-over window takes the vehicle from whatever mode the autopilot
is in (OFFBOARD, or HOLD after a failsafe), as a safety pilot does.

Scripted besides the windows: `handover_after` (the pilot hands the vehicle over that many seconds after it
is armed, and again every HANDOVER_RETRY_S while it has not been flown in OFFBOARD: an actor only takes
control on a hand-back it watched) and `land_at` (seconds after the start: the pilot takes over if need be,
lands and stays armed).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from iarl.mavlink.px4 import PILOT_MODES
from iarl.mavlink.vehicle import EmulatedVehicle
from iarl.sim.drone import DroneState

SWITCH_LOW, SWITCH_HIGH = 1100, 1900
HANDBACK_PULSE_S = 1.0
HANDOVER_RETRY_S = 3.0


@dataclass(frozen=True)
class Window:
    at: float  # seconds after the first OFFBOARD
    duration: float


def parse_window(text: str) -> Window:
    """`AT:DURATION` in seconds, e.g. `4:2.5`."""
    try:
        at, dur = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(
            f"invalid take-over window {text!r}: write AT:DURATION in seconds, e.g. 4:2.5"
        ) from None
    if at < 0 or dur <= 0:
        raise ValueError(f"invalid take-over window {text!r}: AT >= 0 and DURATION > 0")
    return Window(at, dur)


class EmulatedPilot:
    def __init__(
        self,
        vehicle: EmulatedVehicle,
        sticks: Callable[[DroneState], tuple[float, float]],
        *,
        windows: tuple[Window, ...] = (),
        rule: Any = None,
        geometry: Any = None,
        pilot_mode: str = "ALTCTL",
        handback: str = "mode",
        handback_channel: int = 0,
        on_event: Callable[[dict], None] | None = None,
        handover_after: float | None = None,
        land_at: tuple[float, ...] = (),
        handback_at: tuple[float, ...] = (),
        t0: float = 0.0,
        flies: bool = False,
    ) -> None:
        """`rule`: a SafetyPilot deciding from the true state and `geometry` (instead of `windows`). `flies`: the
        pilot flies the whole time, in its mode from the start, its sticks set every update (a recording
        session for `iarl actor --record`); it never hands over."""
        if handback not in ("mode", "channel"):
            raise ValueError("handback must be 'mode' or 'channel'")
        if handback == "channel" and handback_channel < 1:
            raise ValueError("a hand-back by channel needs the channel number")
        self.v, self.sticks, self.windows, self.rule, self.geometry = vehicle, sticks, windows, rule, geometry
        self.pilot_mode, self.handback, self.handback_channel = pilot_mode, handback, handback_channel
        self.on_event = on_event or (lambda _e: None)
        self.in_control = False
        self._pulse_until: float | None = None
        self.handover_after, self.t0 = handover_after, t0
        self.flies = flies
        self._armed_at: float | None = None
        self._next_handover: float | None = None
        self._landings = sorted(land_at)
        self._handbacks = sorted(handback_at)
        if handback_channel:
            vehicle.set_channel(handback_channel, SWITCH_LOW)

    def work_handback(self) -> None:
        """Work the hand-back input once more at the next update, as `handback_at` does (`iarl sitl`'s SIGUSR1,
        a test's trigger at a moment of its choosing)."""
        self._handbacks.insert(0, -math.inf)

    def wants_control(self, now: float) -> bool:
        v = self.v
        if self.rule is not None:
            return bool(self.rule.decide(v.state, self.geometry))
        t = now - v.first_offboard
        return any(w.at <= t < w.at + w.duration for w in self.windows)

    def _hand_over(self, now: float) -> None:
        """The hand-back input: the mode switch to OFFBOARD, or a pulse of the hand-back channel."""
        if self.handback == "mode":
            self.on_event({"type": "handback_switch", "t": now, "channel": self.v.mode_switch.channel})
            self.v.pilot_switch("OFFBOARD", now)  # refused without a setpoint stream: the actor commands it
        else:
            self.v.set_channel(self.handback_channel, SWITCH_HIGH)
            self._pulse_until = now + HANDBACK_PULSE_S
            self.on_event({"type": "handback_switch", "t": now, "channel": self.handback_channel})

    def _scripted(self, now: float) -> None:
        v = self.v
        if self._landings and now - self.t0 >= self._landings[0]:
            self._landings.pop(0)
            self.in_control = False
            v.set_sticks(None)
            if v.mode not in PILOT_MODES:
                v.pilot_switch(self.pilot_mode, now)
            v.land(now)
        if self._handbacks and now - self.t0 >= self._handbacks[0] and self._pulse_until is None:
            self._handbacks.pop(0)
            if self.handback == "mode" and v.mode_switch.selected(v.rc) == "OFFBOARD":
                v.pilot_switch(self.pilot_mode, now)  # the switch must come from below to be a transition
            self._hand_over(now)
        if self.handover_after is None or not v.in_air or v.first_offboard is not None:
            return
        if self._armed_at is None:
            self._armed_at = now
            self._next_handover = now + self.handover_after
        if now < self._next_handover or self._pulse_until is not None:
            return
        self._next_handover = now + HANDOVER_RETRY_S
        if self.handback == "mode" and v.mode_switch.selected(v.rc) == "OFFBOARD":
            v.pilot_switch(self.pilot_mode, now)  # not taken: back to the pilot's mode, to try again
            return
        self.on_event({"type": "handover", "t": now, "by": self.handback})
        self._hand_over(now)

    def _fly(self, now: float) -> None:
        """The pilot flying alone: in its mode, the sticks on pi_ref's a_ref while in the air."""
        v = self.v
        if not v.in_air:
            v.set_sticks(None)
            return
        if v.mode not in PILOT_MODES:
            v.pilot_switch(self.pilot_mode, now)
        self.in_control = True
        self._set_sticks(now)

    def _set_sticks(self, now: float) -> None:
        """The sticks on pi_ref's a_ref for the true state, and the stick event (with what RC_CHANNELS reads)."""
        v = self.v
        a_ref = tuple(float(x) for x in self.sticks(v.state))
        v.set_sticks(a_ref)
        self.on_event(
            {
                "type": "stick",
                "t": now,
                "a_ref": list(a_ref),
                "a_ref_rc": list(v.stick.a_ref(v.rc) or (0.0, 0.0)),
            }
        )

    def update(self, now: float) -> None:
        """Call at the decision rate (10 Hz)."""
        v = self.v
        if self._pulse_until is not None and now >= self._pulse_until:
            v.set_channel(self.handback_channel, SWITCH_LOW)
            self._pulse_until = None
        self._scripted(now)
        if self.flies:
            self._fly(now)
            return
        if v.first_offboard is None or not v.in_air:
            return
        want = self.wants_control(now)
        if want and not self.in_control and v.mode not in PILOT_MODES:
            self.in_control = True
            v.pilot_switch(self.pilot_mode, now)
            self.on_event({"type": "takeover", "t": now, "mode": v.mode})
        if not self.in_control:
            return
        if v.mode not in PILOT_MODES:  # someone else changed the mode: let go
            self.in_control = False
            v.set_sticks(None)
            return
        if want:
            self._set_sticks(now)
            return
        # hand back: sticks centred first, then the switch
        self.in_control = False
        v.set_sticks(None)
        self._hand_over(now)
