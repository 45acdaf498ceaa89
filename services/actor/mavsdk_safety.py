"""The real-drone actor's states and the checks between them, apart from MAVSDK and Zenoh so they read (and
test) as a state machine.

    WAITING --(the pilot's hand-back, watched: off -> on; the entry gate passes)--> ENTERING
    ENTERING --(DO_SET_MODE OFFBOARD accepted)--> FLYING          (refused / no ack in 3 s: Hold, WAITING)
    FLYING --(an observation stale)--> HOLDING --(back)--> FLYING  (still stale after --hold-timeout: Hold)
    FLYING --(the pilot's switch in RC_CHANNELS, or a pilot mode in HEARTBEAT)--> PILOT (g = 1, sticks = a_ref)
    PILOT --(the pilot's hand-back, watched; the gate passes)--> ENTERING
    any --(Hold commanded, geofence, the vehicle link lost, a mode the actor did not ask for)--> WAITING

WAITING is also where the actor starts: it never takes the vehicle by itself, only on a hand-back transition
it saw happen (the hand-back input seen off, then on), so an armed vehicle sitting in HOLD, or a hand-back
switch left high, is not a hand-back. The same gate (`entry_refusal`) guards every way into offboard.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from enum import Enum

log = logging.getLogger("actor")


class State(Enum):
    WAITING = "waiting for the pilot's hand-back"
    ENTERING = "entering offboard"
    FLYING = "flying the policy"
    HOLDING = "holding level"
    PILOT = "the pilot flies"


@dataclass(frozen=True)
class Fitness:
    """What the entry gate looks at, sampled at one instant."""

    link_up: bool
    armed: bool
    in_air: bool
    altitude: float  # metres above the local origin (home)
    alt_band: tuple[float, float]
    outside: str | None  # the geofence's complaint, None inside (or before the first entry fixes it)
    observations: str | None  # the stale or missing observation, None when all are fresh
    weights: bool


def entry_refusal(f: Fitness) -> str | None:
    """Why the actor must not enter offboard now (None: it may). One gate for the first entry, every hand-back
    and every restart."""
    if not f.link_up:
        return "vehicle link lost"
    if not f.armed:
        return "disarmed"
    if not f.in_air:
        return "on the ground"
    lo, hi = f.alt_band
    if not lo <= f.altitude <= hi:
        return f"altitude {f.altitude:.1f} m outside the band {lo:g}..{hi:g} m (--alt-band)"
    if f.outside is not None:
        return f.outside
    if f.observations is not None:
        return f.observations
    if not f.weights:
        return "no weights loaded"
    return None


class Notice:
    """Logs a condition when it starts or changes kind, not every tick: `say(key, text)` logs only when `key`
    differs from the last one said; `clear()` forgets it."""

    def __init__(self, level: int = logging.INFO) -> None:
        self.level, self.key = level, None

    def say(self, key: str, text: str, *args: object) -> bool:
        if key == self.key:
            return False
        self.key = key
        log.log(self.level, text, *args)
        return True

    def clear(self) -> None:
        self.key = None


def reason_key(reason: str) -> str:
    """A reason without its numbers, so '0.61 s old' and '0.72 s old' are one condition."""
    return "".join(c for c in reason if not (c.isdigit() or c in ".+-")).strip()


class HandbackWatcher:
    """The pilot's hand-back input as the actor watches it: True once per off -> on transition it saw.

    The input is the --handback-channel switch when given, else the mode switch selecting OFFBOARD (or the
    offboard switch on). `reset()` (at start-up and after every Hold) forgets the last position, so a switch
    already on must be seen off again before it counts."""

    def __init__(self, is_on) -> None:
        self.is_on = is_on  # rc dict -> True / False / None (no signal)
        self.was: bool | None = None

    def reset(self) -> None:
        self.was = None

    def update(self, rc: dict, fresh: bool) -> bool:
        on = self.is_on(rc) if fresh else None
        if on is None:
            return False  # no signal: nothing watched (and the last position stays)
        edge = on and self.was is False
        self.was = on
        return edge


class TakeoverGuard:
    """Sees the pilot's switch in RC_CHANNELS on MAVSDK's thread, the moment the message arrives, and from
    then on blocks every setpoint. `arm(rc)` at each entry into offboard records the switch's position there;
    a move of the mode switch to another assigned slot that is not OFFBOARD (PX4 changes mode on a change of
    slot), or the offboard switch going off, is the pilot's take-over."""

    def __init__(self, switch) -> None:
        self.switch = switch  # iarl.mavlink.px4.ModeSwitch
        self.lock = threading.Lock()
        self.active = False
        self.entry_slot: int | None = None
        self.entry_offb: bool | None = None
        self.seen_t: float | None = None
        self.seen_mode: str | None = None

    def arm(self, rc: dict) -> None:
        with self.lock:
            self.active = True
            self.entry_slot = self.switch.slot(rc)
            self.entry_offb = self.switch.offboard_on(rc)
            self.seen_t, self.seen_mode = None, None

    def arm_block(self) -> None:
        """A take-over seen elsewhere (HEARTBEAT): block the setpoints from now on too."""
        with self.lock:
            self.active = True
            if self.seen_t is None:
                import time

                self.seen_t, self.seen_mode = time.monotonic(), "heartbeat"

    def disarm(self) -> None:
        with self.lock:
            self.active = False

    def on_rc(self, rc: dict, now: float) -> None:
        sw = self.switch
        with self.lock:
            if not self.active or self.seen_t is not None:
                return
            slot = sw.slot(rc)
            if slot is not None and slot != self.entry_slot:
                mode = sw.slots[slot - 1]
                if mode is not None and mode != "OFFBOARD":
                    self.seen_t, self.seen_mode = now, mode
                    return
                self.entry_slot = slot  # an unassigned slot or OFFBOARD: PX4 stays; watch from here
            offb = sw.offboard_on(rc)
            if self.entry_offb and offb is False:
                self.seen_t, self.seen_mode = now, "the offboard switch off"

    def seen(self) -> tuple[float, str] | None:
        with self.lock:
            return None if self.seen_t is None else (self.seen_t, self.seen_mode)

    def blocked(self) -> bool:
        with self.lock:
            return self.seen_t is not None
