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

The pilot's take-over always wins: every Hold the actor would command passes `hold_refusal` first, which wants
a fresh RC_CHANNELS showing the pilot's switch away from the pilot's modes, and no take-over seen. What the
actor cannot see it does not command: with the vehicle link lost (no RC_CHANNELS, no HEARTBEAT) a Hold might
reach a vehicle the pilot has just taken, so none is sent; the actor stops its setpoints instead, and PX4's own
offboard-loss failsafe (COM_OF_LOSS_T, then COM_OBL_ACT: set it to Hold) ends Offboard. That failsafe acts only
while the vehicle is still in Offboard, so it can never undo a pilot's switch. After the link's return, Hold
is commanded only if a HEARTBEAT sent after the return still shows Offboard and a fresh RC_CHANNELS shows the
switch away from the pilot's modes (`services.actor.mavsdk_machine`, `_after_link_return`).
Steps the pilot flies are recorded as expert data only in the air (`pilot_step_refusal`): a landed vehicle's
steps (sticks centred, on the ground) are no demonstration of the task.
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


def hold_refusal(
    *,
    link_up: bool,
    rc_age: float,
    max_rc_age: float,
    taken_over: bool,
    pilot_selects: str | None,
    pilot_mode: str | None,
) -> str | None:
    """Why the actor must not command Hold now (None: it may). `rc_age`: seconds since the last RC_CHANNELS;
    `taken_over`: the take-over guard saw the pilot's switch move; `pilot_selects`: the pilot's mode the switch
    gives the pilot now (None: none); `pilot_mode`: a pilot's mode a HEARTBEAT shows the vehicle in, one that
    counts (sent after the entry or the link's return), else None.

    A stale reading authorises nothing: the switch may have moved since, and PX4 acts on a command it receives
    whatever the switch says, so a Hold would take the vehicle from a pilot who has just taken it."""
    if not link_up:
        return "the vehicle link is lost: the pilot's switch cannot be seen"
    if rc_age > max_rc_age:
        return f"RC_CHANNELS {rc_age:.1f}s old: the pilot's switch cannot be seen"
    if taken_over:
        return "the pilot took over"
    if pilot_selects is not None:
        return f"the pilot's switch selects {pilot_selects}"
    if pilot_mode is not None:
        return f"the vehicle is in {pilot_mode}, the pilot's"
    return None


def pilot_step_refusal(*, armed: bool, in_air: bool, altitude: float, floor: float) -> str | None:
    """Why a step flown by the pilot is not recorded as expert data (None: it is). On the ground (PX4's land
    detector, EXTENDED_SYS_STATE), disarmed, or below `floor` (the bottom of --alt-band, where the policy never
    flies: the landing's last metre, and the land detector's delay after touch-down) the sticks demonstrate
    nothing of the task."""
    if not armed:
        return "disarmed"
    if not in_air:
        return "landed"
    if altitude < floor:
        return f"altitude {altitude:.2f} m below {floor:g} m (landing or landed)"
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

    def __init__(self, switch, on_seen=None) -> None:
        self.switch = switch  # iarl.mavlink.px4.ModeSwitch
        self.on_seen = on_seen  # called (on MAVSDK's thread) the moment a take-over is seen: wakes the actor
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
        if self._watch(rc, now) and self.on_seen is not None:
            self.on_seen()

    def _watch(self, rc: dict, now: float) -> bool:
        """True when this RC_CHANNELS is the take-over."""
        sw = self.switch
        with self.lock:
            if not self.active or self.seen_t is not None:
                return False
            slot = sw.slot(rc)
            if slot is not None and slot != self.entry_slot:
                mode = sw.slots[slot - 1]
                if mode is not None and mode != "OFFBOARD":
                    self.seen_t, self.seen_mode = now, mode
                    return True
                self.entry_slot = slot  # an unassigned slot or OFFBOARD: PX4 stays; watch from here
            offb = sw.offboard_on(rc)
            if self.entry_offb and offb is False:
                self.seen_t, self.seen_mode = now, "the offboard switch off"
                return True
            return False

    def moved_from_entry(self, rc: dict) -> bool:
        """The mode switch is in another slot than at the last entry (or there was none)."""
        with self.lock:
            slot = self.switch.slot(rc)
            return slot is not None and slot != self.entry_slot

    def seen(self) -> tuple[float, str] | None:
        with self.lock:
            return None if self.seen_t is None else (self.seen_t, self.seen_mode)

    def blocked(self) -> bool:
        with self.lock:
            return self.seen_t is not None
