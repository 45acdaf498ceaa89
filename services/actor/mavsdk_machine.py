"""The real-drone actor's state machine (docs/architecture.md, "Real drones"): one method per `State`, run once
per decision (10 Hz) with a `Snapshot` of the vehicle; the transitions are drawn in services/actor/mavsdk_safety.py.

Before the states, every tick: the Zenoh inputs are drained, the link is watched (a lost link overrides every
state: `_watch_link`), and --arm is looked after (`_arming`). Every way into offboard goes through
`_try_entry`, the one entry gate; every way out to PX4's Hold through `_hold`, after which the actor waits for
a hand-back it watched. Every Hold passes `hold_refusal` (services/actor/mavsdk_safety.py) on a snapshot taken
just before it goes out: the pilot's take-over always wins, and a Hold the actor cannot know to be safe (the
link lost, RC_CHANNELS stale, the pilot's switch in a pilot's mode) is not sent; the setpoints stop instead and
PX4's offboard-loss failsafe, which acts only on a vehicle still in Offboard, ends it.

A take-over in RC_CHANNELS is decided when the message arrives: the take-over guard (MAVSDK's thread) blocks
the setpoints and wakes the loop, which makes the pilot's first step at once and steps on from there, instead
of at the next 10 Hz tick; a HEARTBEAT showing a pilot's mode, when it comes first, wakes it too.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from typing import Any

from services.actor.mavsdk_episodes import Episodes
from services.actor.mavsdk_safety import (
    Fitness,
    HandbackWatcher,
    Notice,
    State,
    TakeoverGuard,
    entry_refusal,
    hold_refusal,
    pilot_step_refusal,
    reason_key,
)
from services.actor.mavsdk_telemetry import US_NAMES, Snapshot
from services.actor.mavsdk_uplink import Uplink
from services.actor.mavsdk_vehicle import Vehicle
from services.common import ServiceError

log = logging.getLogger("actor")

ENTRY_CONFIRM_S = 3.0  # how long the OFFBOARD command may take to be acknowledged and show in HEARTBEAT
HANDBACK_PWM = 1700  # a hand-back switch above this is "on", below 1300 "off"
HANDBACK_OFF_PWM = 1300
HB_PERIOD_S = (
    1.5  # a heartbeat this much after an event is surely from after it (PX4 sends HEARTBEAT at 1 Hz)
)
LINK_RECHECK_S = 2.5  # after the link's return, how long to wait for a HEARTBEAT (1 Hz) sent after it
RC_RATE_CHECK_N = 20  # RC_CHANNELS messages whose spacing tells the rate the vehicle streams them at
LINK_SILENT = "vehicle link silent"  # a hold's reason while nothing comes from the vehicle
IN_CONTROL = (
    State.FLYING,
    State.HOLDING,
    State.ENTERING,
)  # the states in which the actor commands the vehicle


def hold_reason(problem: str) -> str:
    """A short metric label for a hold's cause."""
    for word, label in (
        ("depth", "depth"),
        ("position", "telemetry"),
        ("range", "ranges"),
        ("learner", "learner"),
        ("link", "link"),
        ("RC_CHANNELS", "rc"),
    ):
        if word in problem:
            return label
    return "other"


class MavsdkActor:
    """Flies `vehicle` with the policy of `episodes`, inputs and chunks through `uplink`, until `stop`."""

    def __init__(
        self,
        args: argparse.Namespace,
        stop: threading.Event,
        *,
        vehicle: Vehicle,
        uplink: Uplink,
        episodes: Episodes,
        m: dict,
        guard: TakeoverGuard,
        stick: Any,  # iarl.mavlink.px4.StickMap
        switch: Any,  # iarl.mavlink.px4.ModeSwitch
        hover: float,
        sim: Any,  # iarl.config.SimConfig
    ) -> None:
        self.args, self.stop, self.m, self.sim = args, stop, m, sim
        self.vehicle, self.uplink, self.episodes = vehicle, uplink, episodes
        self.guard, self.stick, self.switch, self.hover = guard, stick, switch, hover
        # --record: the pilot flies every step and the actor only records (it starts as if the pilot had taken over)
        self.recording = bool(getattr(args, "record", False))
        self.state = State.PILOT if self.recording else State.WAITING
        self.frame: Any = None  # iarl.mavlink.frames.EntryFrame, fixed by the first entry
        self.goal: tuple[float, float] = sim.goal  # in the simulation's frame; placed by the first entry
        self.yaw_hold = 0.0  # the heading held in offboard (the entry's)
        self.d_target = 0.0  # the altitude held in offboard (NED down of the entry)
        self.hold_since = 0.0  # when HOLDING began, and why
        self.hold_problem = ""
        self.enter_sent_t = 0.0  # when the OFFBOARD command went out
        self.hb_confirmed = False  # a heartbeat showed OFFBOARD since then
        self.handback = HandbackWatcher(self._handback_on)
        self.wait_notice, self.arm_notice = Notice(), Notice()
        self.link_lost_since: float | None = None
        self.link_quiet = False  # nothing from the vehicle for half of --max-obs-age, at the last tick
        self.link_back_t = -math.inf  # when the vehicle was last heard again after such a silence
        self.had_control = False  # the actor was in control when the link was lost
        self.silence_t = -math.inf  # the last message from the vehicle before the link was lost
        self.recheck_until: float | None = None  # after the link's return: the vehicle's mode still to check
        # set by the take-over guard when RC_CHANNELS shows the pilot's switch, or by a HEARTBEAT with a new
        # pilot's mode (it can come first: PX4 sends it with the mode of the moment, RC_CHANNELS on its period)
        self.wake = threading.Event()
        if guard is not None:
            guard.on_seen = self.wake.set
        if vehicle is not None:
            vehicle.tel.on_mode_hook = self._on_mode
        self.rc_rate_said = False
        self.started_t = time.monotonic()
        self.we_armed, self.left_ground = False, False
        self.arm_sent_t: float | None = None
        self.handlers = {
            State.WAITING: self._waiting,
            State.ENTERING: self._entering,
            State.FLYING: self._flying,
            State.HOLDING: self._holding,
            State.PILOT: self._piloting,
        }

    # --- the loop ---------------------------------------------------------------------------------------------
    def fly(self) -> None:
        """Every loop is bounded by `stop`: one tick per decision period, until stopped or --max-episodes."""
        a, v = self.args, self.vehicle
        if not v.tel.snapshot().armed and not a.arm:
            log.info("waiting for the pilot to arm (pass --arm to let the actor arm)")
        dt = self.sim.dt
        tick = time.monotonic()
        while not self.stop.is_set() and not (a.max_episodes and self.episodes.episodes >= a.max_episodes):
            tick += dt
            if self._sleep_until(tick):
                tick = time.monotonic()  # the pilot's first step is now; the steps go on 0.1 s apart from it
            if time.monotonic() - tick > 1.0:  # far behind (a long stall): resynchronise
                tick = time.monotonic()
            now = time.monotonic()
            self.uplink.drain()
            self.uplink.send_spooled()
            self._track_link(now)
            if not self._watch_link(now):
                continue
            v.keep_rc_rate(now)
            self._say_rc_rate()
            s = v.tel.snapshot()
            self._after_link_return(now, s)
            self._arming(now, s)
            if self.we_armed and s.in_air:
                self.left_ground = True
            rc_fresh = now - s.rc_t <= a.max_obs_age
            edge = self.handback.update(s.rc, rc_fresh)
            self.handlers[self.state](now, s, rc_fresh, edge)

    def _on_mode(self, mode: str) -> None:
        from iarl.mavlink import px4

        if mode in px4.PILOT_MODES:
            self.wake.set()

    def _sleep_until(self, t: float) -> bool:
        """Wait until `t` (monotonic) or `stop`; True, early, when the take-over guard saw the pilot's switch
        in RC_CHANNELS (or a HEARTBEAT showed a pilot's mode) while the actor has the vehicle: the take-over is
        decided on the message's arrival (its period is the whole of the delay), not at the next tick. Slices
        of 50 ms keep `stop` honoured."""
        while not self.stop.is_set():
            left = t - time.monotonic()
            if left <= 0:
                return False
            if self.wake.wait(min(left, 0.05)):
                self.wake.clear()
                if self.state in IN_CONTROL:
                    return True
        return False

    # --- the states -------------------------------------------------------------------------------------------
    def _waiting(self, now: float, s: Snapshot, rc_fresh: bool, edge: bool) -> None:
        if edge:
            self._try_entry(now, s, "the pilot's hand-back")
            return
        refusal = self._gate(now, s) if s.hb_t > -math.inf else "no heartbeat yet"
        text = f"not fit to fly: {refusal}" if refusal else "waiting for the pilot's hand-back"
        self.wait_notice.say(reason_key(text), "%s (vehicle in %s)", text, s.mode)

    def _entering(self, now: float, s: Snapshot, rc_fresh: bool, edge: bool) -> None:
        if self._pilot_took_over(now, s, rc_fresh):
            return
        self._level()
        r = self.vehicle.ack("mode-OFFBOARD", self.enter_sent_t)
        if r == "accepted":
            self.state, self.hb_confirmed = State.FLYING, False
            log.info("offboard started")
            if self.episodes.episode is None:
                self.episodes.new(self.frame, self.goal)
        elif r is not None:
            log.warning("the vehicle refused offboard: %s", r)
            self._wait_for_handback()
        elif now - self.enter_sent_t > ENTRY_CONFIRM_S:
            log.warning("no answer to the offboard command within %.0fs: commanding Hold", ENTRY_CONFIRM_S)
            self._hold(now, "offboard not confirmed")

    def _flying(self, now: float, s: Snapshot, rc_fresh: bool, edge: bool) -> None:
        if self._pilot_took_over(now, s, rc_fresh):
            return
        problem = self._problem(now, s)
        if problem is not None:
            self._start_holding(now, problem)
            return
        outside = self._outside(s)
        if outside is not None:
            self.m["holds"].labels(actor=self.args.actor, reason="geofence").inc()
            log.warning("%s: ending offboard, Hold", outside)
            self._hold(now, "geofence")
            return
        if self.episodes.episode is None:
            self.episodes.new(self.frame, self.goal)
        flown = self.episodes.step(0, None, s, self.uplink.depth.frame.depth)
        if flown is None:  # the episode ended at the goal or the time limit
            self._hold(now, "episode over")
            return
        tilt = self.sim.max_tilt  # action 1.0 means the simulation's full tilt
        if not self._setpoint(float(flown[0]) * tilt, float(flown[1]) * tilt):
            # the switch arrived between the decision and its setpoint: that step is the pilot's
            a_ref = self.stick.a_ref(self.vehicle.tel.snapshot().rc)
            self.episodes.relabel_pending(a_ref if a_ref is not None else (0.0, 0.0))

    def _holding(self, now: float, s: Snapshot, rc_fresh: bool, edge: bool) -> None:
        if self._pilot_took_over(now, s, rc_fresh):
            return
        problem = self._problem(now, s)
        if problem is None:
            log.info("observations back after %.1fs: flying a new episode", now - self.hold_since)
            self.state = State.FLYING
            self.episodes.new(self.frame, self.goal)
        elif problem.startswith(LINK_SILENT):
            self._level()  # a Hold could not reach the vehicle: the link watch commands it at --link-timeout
        elif now - self.hold_since > self.args.hold_timeout:
            log.warning("still %s after %.1fs: ending offboard, Hold", problem, now - self.hold_since)
            self._hold(now, problem)
        else:
            self._level()

    def _piloting(self, now: float, s: Snapshot, rc_fresh: bool, edge: bool) -> None:
        from iarl.mavlink import px4

        if self.recording and s.mode not in px4.PILOT_MODES:
            if self.episodes.episode is not None:
                self._end_episode(f"not recording: the vehicle is in {s.mode}")
            return  # recording only: the actor never leaves this state, and never commands
        if (
            s.mode not in px4.PILOT_MODES
            and s.mode != "OFFBOARD"
            and s.hb_t > self._guard_seen_t() + HB_PERIOD_S
        ):
            self._end_episode(f"the pilot switched to {s.mode}")
            self._wait_for_handback()
            return
        if edge and self.recording:
            self.wait_notice.say(
                "record-handback", "recording: the hand-back is ignored, the pilot keeps the vehicle"
            )
        elif edge and self._try_entry(now, s, "the pilot's hand-back"):
            return
        a_ref = self.stick.a_ref(s.rc) if rc_fresh else None
        # a landed vehicle's steps (and the landing's last metre) are no demonstration: not expert data
        problem = self._problem(now, s) or pilot_step_refusal(
            armed=s.armed, in_air=s.in_air, altitude=s.altitude, floor=self.args.alt_band[0]
        )
        if problem is not None or a_ref is None:
            if self.episodes.episode is not None:
                self._end_episode(f"not recording under the pilot: {problem or 'no stick positions'}")
            return  # the pilot flies; the actor records nothing and commands nothing
        if self.episodes.episode is None:
            if self.frame is None:
                if not self.recording:
                    return  # no entry yet: no frame for the goal and the geofence
                self._fix_frame(s)  # recording: the first recorded step places the frame
            self.episodes.new(self.frame, self.goal)
        self.episodes.step(1, a_ref, s, self.uplink.depth.frame.depth)

    # --- the transitions ----------------------------------------------------------------------------------------
    def _try_entry(self, now: float, s: Snapshot, why: str) -> bool:
        """The one way into offboard: the gate, then a level setpoint and the OFFBOARD command. True: sent."""
        if self.recording:
            return False  # --record: the actor never takes the vehicle
        refusal = self._gate(now, s)
        if refusal is not None:
            log.warning("%s refused: %s", why, refusal)
            return False
        # the one mode command not judged by `hold_refusal`: it answers the pilot's own hand-back, seen this
        # tick in a fresh RC_CHANNELS (the gate wants it fresh). With the mode switch as the hand-back input,
        # the switch must still select Offboard in what arrived since this tick's snapshot; with
        # --handback-channel the mode switch stays in a pilot's slot by design, the hand-back switch decides
        latest = self.vehicle.tel.snapshot()
        if not self.args.handback_channel and self._handback_on(latest.rc) is not True:
            log.warning("%s refused: the pilot's switch left Offboard again", why)
            return False
        self._fix_frame(s)
        # the switch's position at entry: any move to a pilot mode from here is a take-over
        self.guard.arm(latest.rc)
        self._level()  # PX4 needs a setpoint before it enters offboard
        self.vehicle.set_mode("OFFBOARD")
        self.enter_sent_t, self.hb_confirmed = now, False  # heartbeats from before this entry say nothing
        self.state = State.ENTERING
        self.wait_notice.clear()
        log.info("%s: entering offboard", why)
        return True

    def _pilot_took_over(self, now: float, s: Snapshot, rc_fresh: bool) -> bool:
        """The pilot's switch (RC_CHANNELS, at once) or a pilot mode / another mode in HEARTBEAT (1 Hz): True
        when the actor gave up control here."""
        from iarl.mavlink import px4

        if s.mode == "OFFBOARD":
            self.hb_confirmed = True
        # a heartbeat right after the entry may predate it: a non-OFFBOARD one counts once OFFBOARD was
        # seen, or once a full heartbeat period and more has passed since the entry
        left = s.mode != "OFFBOARD" and (self.hb_confirmed or s.hb_t - self.enter_sent_t > HB_PERIOD_S)
        seen = self.guard.seen()
        if seen is not None or (left and s.mode in px4.PILOT_MODES):
            self.guard.arm_block()
            t_switch, what = seen if seen is not None else (s.hb_t, s.mode)
            self.state = State.PILOT
            log.info(
                "the pilot took over (%s, seen %s %.3fs after it arrived; monotonic %.3f): g = 1 from this step, no setpoints",
                what,
                "in RC_CHANNELS" if seen is not None else "in HEARTBEAT",
                now - t_switch,
                now,
            )
            self._piloting(now, s, rc_fresh, False)
            return True
        if left:
            self._end_episode(f"vehicle left offboard for {s.mode}")
            self._wait_for_handback()
            log.warning("the vehicle left offboard for %s: waiting for the pilot's hand-back", s.mode)
            return True
        return False

    def _start_holding(self, now: float, problem: str) -> None:
        """Level at once, the episode ended; PX4's Hold follows after --hold-timeout (`_holding`)."""
        self.m["holds"].labels(actor=self.args.actor, reason=hold_reason(problem)).inc()
        if problem.startswith(LINK_SILENT):
            # said once by the link watch ("vehicle link lost") at --link-timeout, if it lasts that long
            log.info("holding level: %s", problem)
        else:
            log.warning("holding level: %s", problem)
        self._end_episode(f"hold: {problem}")
        self.state, self.hold_since, self.hold_problem = State.HOLDING, now, problem
        self._level()

    def _hold(self, now: float, why: str) -> None:
        """End offboard into PX4's Hold (if `hold_refusal` allows); the actor waits for a fresh hand-back after
        it, sending no setpoints."""
        self._end_episode(f"hold: {why}")
        self._command_hold(why)
        self._wait_for_handback()

    def _command_hold(self, why: str) -> bool:
        """Command Hold, judged on a snapshot taken now, just before it goes out (an RC_CHANNELS that arrived
        since the tick's snapshot counts). Refused: said, and nothing sent; the actor's setpoints stop (it
        waits), so PX4's offboard-loss failsafe ends Offboard by itself, and only if the pilot has not taken
        the vehicle. True: sent."""
        now = time.monotonic()
        s = self.vehicle.tel.snapshot()
        refusal = self._hold_refusal(now, s)
        if refusal is not None:
            log.warning(
                "not commanding Hold (%s): %s; no setpoints, the vehicle's offboard-loss failsafe ends offboard",
                why,
                refusal,
            )
            return False
        self.vehicle.set_mode("HOLD")
        return True

    def _hold_refusal(self, now: float, s: Snapshot) -> str | None:
        from iarl.mavlink import px4

        # a HEARTBEAT counts once it is surely from after the entry (one showing OFFBOARD, or a full period on)
        counts = self.hb_confirmed or s.hb_t - self.enter_sent_t > HB_PERIOD_S
        return hold_refusal(
            link_up=self.link_lost_since is None and now - s.link_t <= self.args.link_timeout,
            rc_age=now - s.rc_t,
            max_rc_age=self.args.max_obs_age,
            taken_over=self.guard.blocked(),
            pilot_selects=self._pilot_selects(s.rc),
            pilot_mode=s.mode if s.mode in px4.PILOT_MODES and counts else None,
        )

    def _pilot_selects(self, rc: dict) -> str | None:
        """The pilot's mode that the pilot's switches give the pilot now (None: none). With the mode switch as
        the hand-back input any pilot's slot is the pilot's; with --handback-channel the pilot leaves the mode
        switch in a pilot's slot while the actor flies, so only a move from its slot at the entry counts. The
        offboard switch on (older PX4) selects Offboard whatever the mode switch says."""
        from iarl.mavlink import px4

        sw = self.switch
        offb = sw.offboard_on(rc)
        if offb:
            return None
        sel = sw.selected(rc)
        if sel in px4.PILOT_MODES and (not self.args.handback_channel or self.guard.moved_from_entry(rc)):
            return sel
        if offb is False and self.guard.entry_offb:
            return "the mode switch's mode (the offboard switch off)"
        return None

    def _wait_for_handback(self) -> None:
        """To WAITING: the take-over guard off, and a switch left on must be seen off again to count. A recording
        actor (--record) goes back to recording the pilot instead: it never waits to fly."""
        self.guard.disarm()
        self.state = State.PILOT if self.recording else State.WAITING
        self.handback.reset()

    def _end_episode(self, why: str) -> None:
        self.episodes.end(why, self.vehicle.tel.snapshot())

    # --- before the states: the link and --arm ----------------------------------------------------------------
    def _watch_link(self, now: float) -> bool:
        """False while the vehicle link is lost: said once, no command of any kind while it lasts, and past
        --link-lost-exit the actor gives up.

        Why no Hold while the link is lost: nothing from the vehicle means no RC_CHANNELS, so the actor cannot
        know the pilot has not just taken over, and a Hold reaching the vehicle (only the vehicle's half of the
        link may be down) would take it from them: PX4 obeys a command whatever the switch says, and acts on
        the switch only when it moves again. The actor stops its setpoints instead, and PX4's offboard-loss
        failsafe (COM_OF_LOSS_T, then COM_OBL_ACT) ends Offboard within a second or so; it acts only on a
        vehicle still in Offboard, so it never overrides a pilot. After the return, `_after_link_return`
        checks the vehicle's mode on fresh telemetry."""
        a, v = self.args, self.vehicle
        silent = now - v.tel.link_t()
        if silent > a.link_timeout:
            if self.link_lost_since is None:
                self._link_lost(now, silent)
            if a.link_lost_exit and now - self.link_lost_since > a.link_lost_exit:
                raise ServiceError(
                    f"vehicle link lost for {now - self.link_lost_since:.0f}s (--link-lost-exit {a.link_lost_exit:g}): giving up"
                )
            return False
        if self.link_lost_since is not None:
            log.info(
                "vehicle link back after %.1fs: %s; waiting for the pilot's hand-back",
                now - self.link_lost_since,
                "its mode is checked in the next HEARTBEAT"
                if self.had_control
                else "the pilot had control, commanding nothing",
            )
            self.link_lost_since = None
            if self.had_control:
                self.recheck_until = now + LINK_RECHECK_S
            self.had_control = False
            v.rc_rate_again()  # the vehicle may have rebooted meanwhile, forgetting the rate asked of it
        return True

    def _after_link_return(self, now: float, s: Snapshot) -> None:
        """After a lost link, the actor having had control: Hold once if a HEARTBEAT sent after the return
        still shows OFFBOARD (the link came back before PX4's failsafe acted) and `hold_refusal` allows it on an
        RC_CHANNELS from after the return. Any other mode (the failsafe's, or the pilot's) is left as it is."""
        if self.recheck_until is None:
            return
        if self.state is not State.WAITING:  # the pilot handed back since: the actor flies it again
            self.recheck_until = None
            return
        if s.hb_t <= self.silence_t or s.rc_t <= self.silence_t:
            if now > self.recheck_until:
                log.info("no HEARTBEAT within %.1fs of the link's return: commanding nothing", LINK_RECHECK_S)
                self.recheck_until = None
            return
        self.recheck_until = None
        if s.mode != "OFFBOARD":
            log.info("after the link's return the vehicle is in %s: commanding nothing", s.mode)
            return
        log.warning("after the link's return the vehicle is still in OFFBOARD, unflown: Hold")
        self._command_hold("offboard left unflown by the lost link")

    def _track_link(self, now: float) -> None:
        """Note when the vehicle is heard again after a silence: its streams resume one by one, and until
        --max-obs-age after that, one not back yet is still the link's outage, not its sensor's fault."""
        quiet = now - self.vehicle.tel.link_t() > self.args.max_obs_age / 2
        if self.link_quiet and not quiet:
            self.link_back_t = now
        self.link_quiet = quiet

    def _link_lost(self, now: float, silent: float) -> None:
        a = self.args
        self.link_lost_since = now
        self.silence_t = self.vehicle.tel.link_t()
        self.had_control = self.state in IN_CONTROL
        self.recheck_until = None
        log.warning(
            "vehicle link lost: no MAVLink from the vehicle for %.1fs (--link-timeout %.1f); %s",
            silent,
            a.link_timeout,
            "setpoints stopped and no mode command while the pilot's switch cannot be seen: the vehicle's "
            "offboard-loss failsafe ends offboard (COM_OBL_ACT), a pilot who takes over keeps it"
            if self.had_control
            else "the pilot had control: commanding nothing",
        )
        # a hold for the link's silence was counted when it began
        silent_hold = self.state is State.HOLDING and self.hold_problem.startswith(LINK_SILENT)
        if self.had_control and not silent_hold:
            self.m["holds"].labels(actor=a.actor, reason="link").inc()
        self._end_episode("vehicle link lost")
        self._wait_for_handback()

    def _arming(self, now: float, s: Snapshot) -> None:
        """--arm: arm once, only when everything needed to fly is present."""
        a, v = self.args, self.vehicle
        if not a.arm or self.we_armed:
            return
        if self.arm_sent_t is not None:
            r = v.ack("arm", self.arm_sent_t)
            if r == "accepted":
                self.we_armed = True
                log.info("armed")
                return
            if r is not None:
                self.arm_notice.say("refused " + r, "the vehicle refused to arm: %s", r)
                if now - self.arm_sent_t < 5.0:
                    return
            elif now - self.arm_sent_t < 5.0:
                return
        if s.hb_t == -math.inf:
            return  # no HEARTBEAT yet: whether the pilot armed it is not known
        if s.armed:
            return  # the pilot armed it: nothing to do
        missing = self.problems(now, s)
        if missing:
            self.arm_notice.say(reason_key("; ".join(missing)), "not arming (--arm): %s", "; ".join(missing))
            return
        self.arm_notice.say("arming", "arming: depth, ranges, position, RC and weights are present")
        self.arm_sent_t = now
        v.arm()

    # --- checks -----------------------------------------------------------------------------------------------
    def _handback_on(self, rc: dict) -> bool | None:
        """The pilot's hand-back input: the --handback-channel switch, else the mode switch at OFFBOARD."""
        ch = self.args.handback_channel
        if ch:
            pwm = rc.get(ch)
            if pwm is None or pwm in (0, 65535) or HANDBACK_OFF_PWM <= pwm <= HANDBACK_PWM:
                return None  # no signal, or between the positions: nothing seen
            return pwm > HANDBACK_PWM
        sel, offb = self.switch.selected(rc), self.switch.offboard_on(rc)
        if sel is None and offb is None:
            return None
        return sel == "OFFBOARD" or bool(offb)

    def _link_silent(self, now: float, s: Snapshot) -> str | None:
        """Nothing at all from the vehicle (HEARTBEAT, telemetry, RC, ranges) for over half of --max-obs-age:
        every stream stopped together, so the cause is the link, not one sensor. None while anything arrives."""
        quiet = now - s.link_t
        if quiet > self.args.max_obs_age / 2:
            return f"{LINK_SILENT}: no MAVLink from the vehicle for {quiet:.1f}s"
        return None

    def problems(self, now: float, s: Snapshot) -> list[str]:
        """Every reason the actor must not fly the policy now (empty: it may)."""
        a = self.args
        out = []
        silent = self._link_silent(now, s)
        if silent is not None:
            # the vehicle's streams did not go stale one by one: naming the first to pass --max-obs-age (the
            # ranges at 10 Hz often stop before the 20 Hz position) would blame a sensor for the link
            out.append(silent)
        if self.uplink.depth is None:
            out.append("no depth image yet (iarl/<run>/depth/<actor>)")
        else:
            d = self.uplink.depth
            age = max(now - d.arrived, time.time() - d.frame.stamp)
            self.m["obs_age"].set(age)
            if age > a.max_obs_age:
                out.append(f"depth image {age:.2f}s old")
        # a stream not heard since the link came back, less than --max-obs-age ago, is still the link's outage
        returning = now - self.link_back_t <= a.max_obs_age
        not_back: list[str] = []

        def stale(t: float, what: str, problem: str) -> None:
            if silent is not None or now - t <= a.max_obs_age:
                return
            if returning and t < self.link_back_t:
                not_back.append(what)
            else:
                out.append(problem)

        stale(min(s.pos_t, s.att_t), "LOCAL_POSITION_NED or ATTITUDE", "position or attitude stale")
        for i, t in enumerate(s.ranges_t):
            if t == -math.inf:
                out.append(f"no range sensor {US_NAMES[i]} (this drone needs left, front and right)")
            else:
                side = US_NAMES[i].split(" ")[0]
                stale(t, f"DISTANCE_SENSOR {side}", f"range sensor {side} stale")
        stale(s.rc_t, "RC_CHANNELS", "RC_CHANNELS stale: the pilot's switch cannot be watched")
        if not_back:  # (never with a silent link: nothing is measured against its return then)
            out.insert(
                0, f"vehicle link back {now - self.link_back_t:.1f}s ago, without {', '.join(not_back)} yet"
            )
        gone = self.uplink.learner_gone_for(now)
        if gone is not None:
            out.append(f"no learner for {gone:.0f}s")
        return out

    def _problem(self, now: float, s: Snapshot) -> str | None:
        p = self.problems(now, s)
        return p[0] if p else None

    def _gate(self, now: float, s: Snapshot) -> str | None:
        """The one entry gate (first entry, hand-back, restart): why not, or None."""
        return entry_refusal(
            Fitness(
                link_up=self.link_lost_since is None,
                armed=s.armed,
                in_air=s.in_air,
                altitude=s.altitude,
                alt_band=self.args.alt_band,
                outside=self._outside(s) if self.frame is not None else None,
                observations=self._problem(now, s),
                weights=self.episodes.version is not None,
            )
        )

    def _outside(self, s: Snapshot) -> str | None:
        fwd, right = self.frame.offset(s.north, s.east)
        if (
            max(abs(fwd), abs(right)) > self.args.geofence
            or abs(s.down - self.frame.d0) > self.args.geofence_height
        ):
            return f"geofence: {fwd:+.1f} m forward, {right:+.1f} m right, {self.frame.d0 - s.down:+.1f} m up of the entry point"
        return None

    def _say_rc_rate(self) -> None:
        """Once: the rate RC_CHANNELS arrives at, which bounds how late a take-over is seen."""
        from services.actor.mavsdk_vehicle import RC_RATE_HZ

        if self.rc_rate_said:
            return
        answer = self.vehicle.acks.get("rc-rate")  # (result, when): the rate applies from then on
        if answer is None and time.monotonic() - self.started_t < 5.0:
            return
        hz = self.vehicle.tel.rc_hz(RC_RATE_CHECK_N, answer[1] + 0.2 if answer else -math.inf)
        if hz is None:
            return
        self.rc_rate_said = True
        if hz < 0.8 * RC_RATE_HZ:
            log.warning(
                "RC_CHANNELS arrive at %.0f Hz though %.0f Hz was asked (%s): a take-over is seen up to %.0f ms "
                "after the switch moves",
                hz,
                RC_RATE_HZ,
                answer[0] if answer else "no answer",
                1000.0 / hz,
            )
        else:
            log.info("RC_CHANNELS arrive at %.0f Hz (asked %.0f Hz)", hz, RC_RATE_HZ)

    def _guard_seen_t(self) -> float:
        seen = self.guard.seen()
        return seen[0] if seen is not None else -math.inf

    # --- commands -----------------------------------------------------------------------------------------------
    def _setpoint(self, pitch_sim: float, roll_sim: float) -> bool:
        """Send a tilt in the simulation's sense (+ pitch forward, + roll right), clamped to --max-tilt; False
        (nothing sent) once the pilot's switch has been seen."""
        if self.guard.blocked():
            return False
        lim = self.args.max_tilt
        roll = min(lim, max(-lim, roll_sim))
        pitch = min(lim, max(-lim, pitch_sim))
        self.vehicle.send_attitude(roll, -pitch, self.yaw_hold, self._thrust(self.vehicle.tel.snapshot()))
        return True

    def _level(self) -> bool:
        return self._setpoint(0.0, 0.0)

    def _thrust(self, s: Snapshot) -> float:
        kp, kd = self.args.alt_gains
        lo, hi = self.args.thrust_range
        # down is positive: below the target (down > d_target) needs more thrust; sinking (v_down > 0) too
        return min(hi, max(lo, self.hover + kp * (s.down - self.d_target) + kd * s.v_down))

    def _fix_frame(self, s: Snapshot) -> None:
        """The first entry fixes the frame: the goal, the geofence, the heading and the altitude to hold."""
        if self.frame is not None:
            return
        from iarl.mavlink.frames import EntryFrame

        yaw = s.att[2]
        self.frame = EntryFrame(
            s.north, s.east, s.down, yaw, self.sim.start, self.sim.heading, self.sim.height
        )
        self.goal = self.frame.point(*self.args.goal)
        self.d_target = s.down
        self.yaw_hold = self.frame.yaw0
        log.info(
            "entry point: NED (%.2f, %.2f, %.2f), heading %.0f deg",
            s.north,
            s.east,
            s.down,
            math.degrees(yaw) % 360,
        )

    # --- the end ------------------------------------------------------------------------------------------------
    def shutdown(self) -> None:
        """On stop: the episode ended, offboard ended into Hold, and a vehicle this actor armed on the ground
        disarmed (each command's ack waited for at most 1 s)."""
        v = self.vehicle
        if self.episodes.episode is not None:
            self._end_episode("stopped")
        if self.state in IN_CONTROL:
            log.info("stopping: ending offboard, Hold")
            self._level()
            t = time.monotonic()
            if self._command_hold("stopping"):
                while v.ack("mode-HOLD", t) is None and time.monotonic() - t < 1.0:
                    time.sleep(0.05)
        if self.we_armed and not self.left_ground:
            t = time.monotonic()
            v.arm(False)
            while v.ack("disarm", t) is None and time.monotonic() - t < 1.0:
                time.sleep(0.05)
            log.info(
                "disarm: %s (armed by this actor, it never left the ground)",
                v.ack("disarm", t) or "no answer",
            )
