"""`iarl actor --backend mavsdk`: fly a real PX4 drone (or `iarl sitl`) with the current policy; the safety
pilot is the expert.

    python -m services.actor.mavsdk_backend --actor drone0 --system-address udpin://0.0.0.0:14540 --run myrun

Control: PX4 offboard ATTITUDE. The policy's (pitch, roll) in [-1, 1] mean +-0.1 rad as in the simulation
and are clamped to --max-tilt; yaw is held at the heading where the actor took control; thrust comes from
this actor's own altitude loop (attitude offboard does not hold altitude). A level setpoint is sent before
offboard is started, as PX4 requires.

The expert is the safety pilot. The actor never takes the vehicle by itself: after start-up, after any Hold
and after a lost link it flies only once it has watched the pilot's hand-back happen (the --handback-channel
switch, or the mode switch to its OFFBOARD slot, seen off then on), and only through one entry gate (armed,
in the air, inside --alt-band and the geofence, fresh depth / ranges / position / RC, weights loaded). A refused
entry is logged with its reason once. The take-over is read from RC_CHANNELS (the mode switch of RC_MAP_FLTMODE
with COM_FLTMODE1..6, or RC_MAP_OFFB_SW) the moment it arrives, besides HEARTBEAT (1 Hz on PX4): from then on
no setpoint goes out, the steps are g = 1 and the sticks (RC_MAP_ROLL / RC_MAP_PITCH with RCx_MIN / TRIM / MAX
/ REV / DZ) are a_ref. A channel map that cannot be read is said in one line and the actor does not fly.

Observations, built exactly as the simulation's (`iarl.sim.sensors.Sensors.encode`): the depth image of the
companion computer's camera from Zenoh (`iarl/<run>/depth/<actor>`, format in `iarl.mavlink.depth`), the
ultrasonic ranges from DISTANCE_SENSOR (orientation yaw 270 / none / yaw 90 = left / front / right), the
velocity from LOCAL_POSITION_NED rotated into the body frame, and the goal angle from the local position and
--goal, both placed in the simulation's frame by the pose where the actor first took control
(`iarl.mavlink.frames.EntryFrame`).

Safety: it arms only with --arm, only once everything needed to fly is present (depth, the three ranges,
position, RC, weights), and disarms on exit if it armed and the vehicle never left the ground. Stale
observations (depth older than --max-obs-age, ultrasonic, position or RC likewise) or a learner gone for
--max-learner-gap make it hold: a level setpoint at once, PX4's Hold mode after --hold-timeout. Leaving the
--geofence box around the entry point ends offboard and commands Hold. No MAVLink from the vehicle for
--link-timeout is "vehicle link lost" (said once): setpoints stop, Hold is commanded once every
LINK_HOLD_PERIOD_S (2 s) if the actor had control, and the actor exits after --link-lost-exit (or waits; 0).
One actor per vehicle connection: a second on the same port exits with one line. SIGINT / SIGTERM stop it
within a second in every wait.

Data: each chunk is written to the spool (services/actor/spool.py, one file per chunk, atomically) before it
is published on `iarl/<run>/traj/<actor>`, and resent until the learner acknowledges it on
`iarl/<run>/ack/<actor>`; then the file is deleted. A learner outage or an actor restart loses nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.actor.mavsdk_safety import (
    Fitness,
    HandbackWatcher,
    Notice,
    State,
    TakeoverGuard,
    entry_refusal,
    reason_key,
)
from services.actor.mavsdk_vehicle import US_NAMES, Interrupted, PortLock, Vehicle
from services.common import (
    ServiceError,
    add_standard_args,
    check_name,
    limit_threads,
    open_zenoh,
    run_service,
    setup_logging,
    start_metrics,
)

log = logging.getLogger("actor")

REAL_SCENARIO = 1000  # the chunk's scenario field for real flights (the simulation's scenes are 0..99)
ENTRY_CONFIRM_S = 3.0  # how long the OFFBOARD command may take to be acknowledged and show in HEARTBEAT
HANDBACK_PWM = 1700  # a hand-back switch above this is "on", below 1300 "off"
HANDBACK_OFF_PWM = 1300
LINK_HOLD_PERIOD_S = 2.0  # with the link lost, Hold is commanded at most once per this period
LINK_SILENT = "vehicle link silent"  # a hold's reason while nothing comes from the vehicle


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not two numbers A,B") from None
    return a, b


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text} must be positive")
    return v


def _non_negative(text: str) -> float:
    v = float(text)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{text} must be >= 0")
    return v


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The MAVSDK actor's own flags (the parser of `iarl actor` adds --actor, --seq-mode and the rest)."""
    own = p is None
    p = p or argparse.ArgumentParser(
        prog="iarl actor --backend mavsdk",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    if own:
        p.add_argument("--actor", required=True, help="this actor's name (its traj, ack and depth keys)")
        p.add_argument(
            "--seq-mode",
            choices=("chunk", "window"),
            default="chunk",
            help="must match the learner's (default: chunk)",
        )
        p.add_argument("--seed", type=int, default=0, help="seed of the exploration noise")
        p.add_argument(
            "--weights-wait",
            type=float,
            default=120.0,
            help="seconds to wait for the learner's weights at start (default: 120)",
        )
        p.add_argument(
            "--max-episodes",
            type=int,
            default=0,
            help="stop after this many episodes (0 = run until stopped)",
        )
    g = p.add_argument_group("vehicle (MAVSDK)")
    g.add_argument(
        "--system-address",
        default="udpin://0.0.0.0:14540",
        help="MAVSDK connection URL: udpin://HOST:PORT (listen), udpout://HOST:PORT, serial:///dev/ttyACM0:921600 (default: udpin://0.0.0.0:14540)",
    )
    g.add_argument(
        "--connect-wait",
        type=_positive,
        default=30.0,
        help="seconds to wait for the autopilot's heartbeat (default: 30)",
    )
    g.add_argument(
        "--arm",
        action="store_true",
        help="arm the vehicle if it is disarmed, once depth, the three ranges, position, RC and weights are all "
        "present; disarm on exit if it never left the ground (default: never arm; the pilot arms)",
    )
    g.add_argument(
        "--handback-channel",
        type=int,
        default=0,
        help="RC channel of the pilot's hand-back switch: switched from low (<1300) to high (>1700) while the "
        "actor watches, it hands the vehicle to the actor, which starts offboard itself (a real PX4 refuses an "
        "RC switch to Offboard without a setpoint stream). 0 = the mode switch (RC_MAP_FLTMODE) moved to the "
        "slot that selects Offboard is the hand-back. The actor never takes control without one",
    )
    g.add_argument(
        "--link-timeout",
        type=_positive,
        default=1.5,
        help="seconds without any MAVLink from the vehicle before the link is lost (default: 1.5)",
    )
    g.add_argument(
        "--link-lost-exit",
        type=_non_negative,
        default=30.0,
        help="exit (code 2) after the link has been lost this many seconds; 0 = wait for it forever (default: 30)",
    )
    g.add_argument(
        "--mavsdk-log",
        default="WARNING",
        help="lowest level of MAVSDK's own log lines to show (default: WARNING)",
    )
    c = p.add_argument_group("control and safety limits")
    c.add_argument(
        "--max-tilt",
        type=_positive,
        default=0.1,
        help="roll and pitch setpoints are clamped to this many radians (default: 0.1, the simulation's full action)",
    )
    c.add_argument(
        "--max-obs-age",
        type=_positive,
        default=0.5,
        help="hold when the depth image, ranges or position are older than this, seconds (default: 0.5)",
    )
    c.add_argument(
        "--hold-timeout",
        type=_positive,
        default=2.0,
        help="after this many seconds of holding level in offboard, end offboard and command Hold (default: 2)",
    )
    c.add_argument(
        "--max-learner-gap",
        type=_non_negative,
        default=10.0,
        help="hold when no learner has been alive for this many seconds (0 = keep flying with the last weights; default: 10)",
    )
    c.add_argument(
        "--geofence",
        type=_positive,
        default=10.0,
        help="half-width in metres of the box around the entry point, along and across the entry heading; leaving it ends offboard and commands Hold (default: 10)",
    )
    c.add_argument(
        "--geofence-height",
        type=_positive,
        default=1.5,
        help="metres above or below the entry altitude that also end offboard (default: 1.5)",
    )
    c.add_argument(
        "--alt-band",
        type=_pair,
        default=(0.5, 3.0),
        metavar="MIN,MAX",
        help="offboard is entered only between these heights in metres above home (default: 0.5,3)",
    )
    c.add_argument(
        "--goal",
        type=_pair,
        default=(12.0, 0.0),
        metavar="FORWARD,RIGHT",
        help="the goal in metres from the entry point along / across its heading; the episode succeeds past its forward distance (default: 12,0, as the simulation)",
    )
    c.add_argument(
        "--max-steps",
        type=int,
        default=600,
        help="steps per episode, as the simulation's 60 s (default: 600)",
    )
    c.add_argument(
        "--hover-thrust",
        type=float,
        help="normalised hover thrust (default: the vehicle's MPC_THR_HOVER, else 0.5)",
    )
    c.add_argument(
        "--thrust-range",
        type=_pair,
        default=(0.2, 0.8),
        metavar="MIN,MAX",
        help="thrust setpoints are clamped to this range (default: 0.2,0.8)",
    )
    c.add_argument(
        "--alt-gains",
        type=_pair,
        default=(0.3, 0.2),
        metavar="KP,KD",
        help="altitude loop: thrust per metre of error and per m/s of climb rate (default: 0.3,0.2)",
    )
    s = p.add_argument_group("spool")
    s.add_argument("--spool-dir", help="where unacknowledged chunks wait (default: runs/<run>/spool/<actor>)")
    s.add_argument(
        "--resend-after",
        type=_positive,
        default=2.0,
        help="seconds before an unacknowledged chunk is sent again, doubling up to 60 (default: 2)",
    )
    s.add_argument(
        "--resend-rate",
        type=_positive,
        default=20.0,
        help="at most this many resent chunks per second (default: 20)",
    )
    s.add_argument(
        "--spool-max-mb",
        type=_positive,
        default=1024.0,
        help="spool size limit; past it the oldest chunks are dropped (default: 1024)",
    )
    s.add_argument(
        "--max-lag",
        type=int,
        default=2,
        help="the learner's --max-lag: spooled chunks of weights older than its version minus this are moved "
        "to <spool-dir>/stale/ instead of being resent, since it would reject them (default: 2)",
    )
    s.add_argument(
        "--drain-timeout",
        type=_non_negative,
        default=3.0,
        help="on stop, seconds to wait for the last acknowledgements (default: 3)",
    )
    if own:
        add_standard_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, f"actor[{args.actor}]")
    return run_service("actor", lambda stop: run_actor(args, stop))


def _reason(problem: str) -> str:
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


# --- the actor -----------------------------------------------------------------------------------------------------


@dataclass
class Episode:
    recorder: object
    frame: object  # EntryFrame
    steps: int = 0
    pending: tuple | None = (
        None  # (stored action, a_ref, g, logp) of the step waiting for its next observation
    )
    last_obs: dict | None = None
    interventions: int = 0


class MavsdkActor:
    def __init__(self, args: argparse.Namespace, stop: threading.Event) -> None:
        self.args, self.stop = args, stop

    # every loop below is bounded by `stop` and a deadline
    def run(self) -> int:
        check_name(self.args.actor, "actor")  # a bad name is one line, not a traceback
        # the vehicle connection is this actor's alone: checked before anything is loaded or connected
        self.port_lock = PortLock(self.args.system_address)
        try:
            return self._run()
        except Interrupted:
            log.info("stopped while waiting")
            return 0
        finally:
            self.port_lock.release()

    def _run(self) -> int:
        limit_threads(1)
        import numpy as np

        from iarl import metrics
        from iarl.config import ModelConfig, SimConfig
        from iarl.mavlink import depth as depth_msg
        from iarl.policy.model import PolicyRunner
        from iarl.sim.sensors import Sensors
        from iarl.wire import codec, keys
        from iarl.wire.session import BoundedQueue, declare_alive, subscribe_to_queue, watch_alive
        from services.actor.shared import WeightsWatcher, actor_metrics, fetch_learner_weights
        from services.actor.spool import Spool

        args = self.args
        # imported here, before any flight, though only episodes use them: the first import of iarl.rollout
        # (it pulls in the expert) takes over a second, which stalled the first episode's setpoints past PX4's
        # COM_OF_LOSS_T and dropped the vehicle into its offboard-loss failsafe
        import iarl.rollout  # noqa: F401
        import iarl.sim.env  # noqa: F401

        if args.max_tilt > 0.35:
            raise ServiceError("--max-tilt above 0.35 rad (20 degrees) is not a safe limit for this policy")
        if not 0.0 <= args.thrust_range[0] < args.thrust_range[1] <= 1.0:
            raise ServiceError("--thrust-range must be MIN,MAX with 0 <= MIN < MAX <= 1")
        if args.handback_channel < 0 or args.handback_channel > 18:
            raise ServiceError("--handback-channel must be an RC channel 1..18 (0 = the mode switch)")
        if not args.alt_band[0] < args.alt_band[1]:
            raise ServiceError("--alt-band must be MIN,MAX metres with MIN < MAX")
        self.sim = SimConfig()
        self.sensors = Sensors(None, self.sim)  # encode() only: the ranges come from the vehicle
        self.np = np
        self.codec = codec
        start_metrics(args.metrics_port)
        lab = {"actor": args.actor}

        def counter(name: str, doc: str, labels: tuple = ()):
            return metrics.counter(name, doc, ["actor", *labels])

        self.m = actor_metrics(args.actor) | {
            "resent": counter("iarl_actor_chunks_resent_total", "spooled chunks sent again").labels(**lab),
            "acked": counter(
                "iarl_actor_chunks_acked_total", "spooled chunks acknowledged and deleted"
            ).labels(**lab),
            "retired": counter(
                "iarl_actor_chunks_retired_total", "spooled chunks too old for the learner, kept in stale/"
            ).labels(**lab),
            "holds": counter("iarl_actor_holds_total", "holds by reason", ("reason",)),
            "spool": metrics.gauge(
                "iarl_actor_spool_chunks", "chunks waiting for an acknowledgement", ["actor"]
            ).labels(**lab),
            "obs_age": metrics.gauge(
                "iarl_actor_depth_age_seconds", "age of the newest depth image", ["actor"]
            ).labels(**lab),
            "depth_rejects": metrics.Rejections("depth", log),
            "ack_rejects": metrics.Rejections("ack", log),
        }
        spool_dir = Path(args.spool_dir) if args.spool_dir else Path("runs") / args.run / "spool" / args.actor
        self.spool = Spool(
            spool_dir, resend_after_s=args.resend_after, max_bytes=int(args.spool_max_mb * 1024 * 1024)
        )
        self.runner = PolicyRunner(ModelConfig(), args.seq_mode)
        shapes = {k: v.shape for k, v in self.runner.export_weights().items()}
        self.rng = np.random.default_rng([args.seed, 0x1A21])

        session = open_zenoh(args)
        token = declare_alive(session, args.run, "actor", args.actor)
        weights_q = BoundedQueue(8, "drop_oldest")
        depth_q = BoundedQueue(4, "drop_oldest")
        ack_q = BoundedQueue(256, "drop_oldest")
        alive_q = BoundedQueue(64, "drop_oldest")
        status_q = BoundedQueue(4, "drop_oldest")
        self.watcher = WeightsWatcher(
            weights_q,
            shapes,
            self.m["rejects"],
            self.stop,
            learner_key=getattr(args, "learner_key", None),
            run=args.run,
        )
        subs = [
            subscribe_to_queue(
                session,
                keys.weights(args.run),
                weights_q,
                max_bytes=codec.MAX_BYTES["weights"],
                on_reject=self.m["rejects"].reject,
            ),
            subscribe_to_queue(
                session,
                depth_msg.depth_key(args.run, args.actor),
                depth_q,
                max_bytes=depth_msg.MAX_BYTES,
                on_reject=self.m["depth_rejects"].reject,
            ),
            subscribe_to_queue(
                session,
                keys.ack(args.run, args.actor),
                ack_q,
                max_bytes=codec.MAX_BYTES["ack"],
                on_reject=self.m["ack_rejects"].reject,
            ),
            watch_alive(session, args.run, "learner", alive_q),
            # the learner's status (JSON, once a second, sent from its ingest loop): its version, and that it
            # is subscribed, so a returning learner gets the spooled backlog at once
            subscribe_to_queue(
                session, f"{keys.run_prefix(args.run)}/status/learner", status_q, max_bytes=4096
            ),
        ]
        self.publisher = session.declare_publisher(keys.traj(args.run, args.actor))
        self.queues = {"depth": depth_q, "ack": ack_q, "alive": alive_q, "status": status_q}
        self.learner_version: int | None = None
        self.status_t = -math.inf
        self.depth = None  # (DepthFrame, monotonic arrival)
        self.learners: set[str] = set()
        self.learner_seen = time.monotonic()
        self.vehicle: Vehicle | None = None
        try:
            self._send_spooled()  # what a previous run left goes out first
            w = fetch_learner_weights(
                session,
                args.run,
                self.runner,
                args.weights_wait,
                self.stop,
                self.m["rejects"],
                watcher=self.watcher,
            )
            if w is None:
                return 0
            self.runner.load_weights(w.tensors)
            self.version = w.version
            self.m["version"].set(self.version)
            log.info(
                "weights version %d loaded; connecting to the vehicle on %s",
                self.version,
                args.system_address,
            )
            self.vehicle = Vehicle(args, self.stop)
            v = self.vehicle
            self.stick = v.stick_map()
            self.switch = v.mode_switch()
            if (
                not args.handback_channel
                and "OFFBOARD" not in self.switch.slots
                and not self.switch.offboard_channel
            ):
                raise ServiceError(
                    "no hand-back input: no COM_FLTMODE1..6 slot selects Offboard and no offboard switch is mapped; "
                    "assign Offboard to a mode-switch slot or pass --handback-channel"
                )
            self.hover = (
                args.hover_thrust
                if args.hover_thrust is not None
                else v.param_float("MPC_THR_HOVER", "hover thrust", 0.5)
            )
            self.guard = TakeoverGuard(self.switch)
            v.tel.on_rc_hook = self.guard.on_rc
            log.info(
                "vehicle found: RC roll ch%d, pitch ch%d; mode switch ch%d (slots %s)%s; hand-back by %s; hover thrust %.2f",
                self.stick.roll_channel,
                self.stick.pitch_channel,
                self.switch.channel,
                ",".join(m or "-" for m in self.switch.slots),
                f", offboard switch ch{self.switch.offboard_channel}" if self.switch.offboard_channel else "",
                f"channel {args.handback_channel}"
                if args.handback_channel
                else "the mode switch to OFFBOARD",
                self.hover,
            )
            self._fly()
        finally:
            self._shutdown()
            for sub in subs:
                sub.undeclare()
            self.publisher.undeclare()
            token.undeclare()
            session.close()
        log.info("stopped")
        return 0

    # --- inputs ---------------------------------------------------------------------------------------------
    def _drain(self) -> None:
        from iarl.mavlink import depth as depth_msg

        for msg in self.queues["depth"].drain():
            try:
                frame = depth_msg.decode_depth(msg.payload)
            except self.codec.WireError as e:
                self.m["depth_rejects"].reject(e.reason, e.detail)
                continue
            if self.depth is None or frame.stamp >= self.depth[0].stamp:
                self.depth = (frame, time.monotonic())
        for msg in self.queues["ack"].drain():
            try:
                ack = self.codec.decode_ack(msg.payload)
            except self.codec.WireError as e:
                self.m["ack_rejects"].reject(e.reason, e.detail)
                continue
            if ack.actor == self.args.actor:
                self.m["acked"].inc(self.spool.ack_ranges(ack.ranges))
        for _role, name, alive in self.queues["alive"].drain():
            (self.learners.add if alive else self.learners.discard)(name)
        if self.learners:
            self.learner_seen = time.monotonic()
        for msg in self.queues["status"].drain():
            try:
                version = json.loads(msg.payload)["version"]
            except (ValueError, KeyError, TypeError):
                continue
            if not isinstance(version, int) or isinstance(version, bool) or version < 0:
                continue
            now = time.monotonic()
            if now - self.status_t > 3.0 and len(self.spool):  # a learner is (back) up: the backlog goes now
                log.info(
                    "a learner is up at version %d: resending %d spooled chunks", version, len(self.spool)
                )
                self.spool.reset_backoff()
            self.status_t, self.learner_version = now, version
            retired = self.spool.retire(version - self.args.max_lag)
            if retired:
                self.m["retired"].inc(len(retired))
                log.warning(
                    "%d spooled chunks are older than the learner's version %d allows (--max-lag %d): kept in %s",
                    len(retired),
                    version,
                    self.args.max_lag,
                    self.spool.dir / "stale",
                )
        self.m["spool"].set(len(self.spool))

    def _send_spooled(self) -> None:
        limit = max(1, round(self.args.resend_rate * self.sim.dt))
        for _seq, data in self.spool.take_due(limit):
            self.publisher.put(data)
            self.m["resent"].inc()

    def _snapshot(self):
        t = self.vehicle.tel
        with t.lock:
            return (
                t.mode,
                t.pos,
                t.pos_t,
                t.att,
                t.att_t,
                dict(t.rc),
                t.rc_t,
                list(t.ranges),
                list(t.ranges_t),
            )

    def _link_silent(self, now: float) -> str | None:
        """Nothing at all from the vehicle (HEARTBEAT, telemetry, RC, ranges) for over half of --max-obs-age:
        every stream stopped together, so the cause is the link, not one sensor. None while anything arrives."""
        quiet = now - self.vehicle.tel.link_t()
        if quiet > self.args.max_obs_age / 2:
            return f"{LINK_SILENT}: no MAVLink from the vehicle for {quiet:.1f}s"
        return None

    def _problems(self, now: float) -> list[str]:
        """Every reason the actor must not fly the policy now (empty: it may)."""
        a = self.args
        _mode, _pos, pos_t, _att, att_t, _rc, rc_t, _r, ranges_t = self._snapshot()
        out = []
        silent = self._link_silent(now)
        if silent is not None:
            # the vehicle's streams did not go stale one by one: naming the first to pass --max-obs-age (the
            # ranges at 10 Hz often stop before the 20 Hz position) would blame a sensor for the link
            out.append(silent)
        if self.depth is None:
            out.append("no depth image yet (iarl/<run>/depth/<actor>)")
        else:
            frame, arrived = self.depth
            age = max(now - arrived, time.time() - frame.stamp)
            self.m["obs_age"].set(age)
            if age > a.max_obs_age:
                out.append(f"depth image {age:.2f}s old")
        if silent is None and now - min(pos_t, att_t) > a.max_obs_age:
            out.append("position or attitude stale")
        for i, t in enumerate(ranges_t):
            if t == -math.inf:
                out.append(f"no range sensor {US_NAMES[i]} (this drone needs left, front and right)")
            elif silent is None and now - t > a.max_obs_age:
                out.append(f"range sensor {US_NAMES[i].split(' ')[0]} stale")
        if silent is None and now - rc_t > a.max_obs_age:
            out.append("RC_CHANNELS stale: the pilot's switch cannot be watched")
        if a.max_learner_gap and not self.learners and now - self.learner_seen > a.max_learner_gap:
            out.append(f"no learner for {now - self.learner_seen:.0f}s")
        return out

    def _problem(self, now: float) -> str | None:
        p = self._problems(now)
        return p[0] if p else None

    def _gate(self, now: float) -> str | None:
        """The one entry gate (first entry, hand-back, restart): why not, or None."""
        v = self.vehicle
        _mode, pos, *_ = self._snapshot()
        return entry_refusal(
            Fitness(
                link_up=self.link_lost_since is None,
                armed=v.tel.armed,
                in_air=v.tel.in_air,
                altitude=-pos[2],
                alt_band=self.args.alt_band,
                outside=self._outside() if self.frame is not None else None,
                observations=self._problem(now),
                weights=self.version is not None,
            )
        )

    def _state(self, frame):
        _mode, pos, _pt, att, _at, *_ = self._snapshot()
        return frame.state(*pos, *att)

    def _observe(self, state, ranges) -> dict:
        from iarl.sim.sensors import goal_angle

        s = state
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        scalars = self.np.array(
            [s.vx * cy + s.vy * sy, s.vx * sy - s.vy * cy, *ranges, goal_angle(s, self.goal)],
            dtype=self.np.float64,
        )
        return self.sensors.encode(self.depth[0].depth, scalars)

    # --- commands -----------------------------------------------------------------------------------------------
    def _thrust(self) -> float:
        _mode, pos, *_ = self._snapshot()
        kp, kd = self.args.alt_gains
        lo, hi = self.args.thrust_range
        # down is positive: below the target (pos[2] > d_target) needs more thrust; sinking (v_down > 0) too
        return min(hi, max(lo, self.hover + kp * (pos[2] - self.d_target) + kd * pos[5]))

    def _setpoint(self, pitch_sim: float, roll_sim: float) -> bool:
        """Send a tilt in the simulation's sense (+ pitch forward, + roll right), clamped to --max-tilt; False
        (nothing sent) once the pilot's switch has been seen."""
        if self.guard.blocked():
            return False
        lim = self.args.max_tilt
        roll = min(lim, max(-lim, roll_sim))
        pitch = min(lim, max(-lim, pitch_sim))
        self.vehicle.send_attitude(roll, -pitch, self.yaw_hold, self._thrust())
        return True

    def _level(self) -> bool:
        return self._setpoint(0.0, 0.0)

    def _fix_frame(self) -> None:
        """The first entry fixes the frame: the goal, the geofence, the heading and the altitude to hold."""
        if self.frame is not None:
            return
        from iarl.mavlink.frames import EntryFrame

        _mode, pos, _pt, att, *_ = self._snapshot()
        self.frame = EntryFrame(
            pos[0], pos[1], pos[2], att[2], self.sim.start, self.sim.heading, self.sim.height
        )
        self.goal = self.frame.point(*self.args.goal)
        self.d_target = pos[2]
        self.yaw_hold = self.frame.yaw0
        log.info(
            "entry point: NED (%.2f, %.2f, %.2f), heading %.0f deg",
            pos[0],
            pos[1],
            pos[2],
            math.degrees(att[2]) % 360,
        )

    def _outside(self) -> str | None:
        _mode, pos, *_ = self._snapshot()
        fwd, right = self.frame.offset(pos[0], pos[1])
        if (
            max(abs(fwd), abs(right)) > self.args.geofence
            or abs(pos[2] - self.frame.d0) > self.args.geofence_height
        ):
            return f"geofence: {fwd:+.1f} m forward, {right:+.1f} m right, {self.frame.d0 - pos[2]:+.1f} m up of the entry point"
        return None

    # --- episodes ------------------------------------------------------------------------------------------------
    def _emit(self, chunk) -> None:
        data = self.codec.encode_chunk(chunk)
        self.spool.put(chunk.seq, chunk.version, data)  # on disk before it goes out
        self.publisher.put(data)
        self.next_seq = chunk.seq + 1
        self.m["chunks"].inc()

    def _new_episode(self) -> None:
        from iarl.rollout import ChunkRecorder

        self._take_newer_weights()
        self.runner.reset()
        rec = ChunkRecorder(
            self.args.actor, self.episode_id, self.version, REAL_SCENARIO, self._emit, seq_start=self.next_seq
        )
        self.episode = Episode(rec, self.frame)
        self.episode_id += 1
        log.info("episode %d starts", self.episode_id)

    def _take_newer_weights(self) -> None:
        w = self.watcher.take_newer(self.version)
        if w is not None:
            self.runner.load_weights(w.tensors)
            self.version = w.version
            self.m["version"].set(self.version)
            if self.episode is not None:
                self.episode.recorder.version = w.version

    def _close_pending(self, obs: dict, state, terminated: bool, truncated: bool) -> None:
        from iarl.sim.env import base_reward

        ep = self.episode
        if ep.pending is None:
            return
        action, a_ref, g, logp = ep.pending
        r = base_reward(state.vx, state.vy, state.x, state.y, self.goal)
        ep.recorder.after_step(action, a_ref, g, r, terminated, truncated, logp, obs)
        ep.pending = None
        ep.steps += 1
        self.m["frames"].inc()
        if g:
            self.m["interventions"].inc()
            ep.interventions += 1

    def _end_episode(self, why: str, terminated: bool = False) -> None:
        ep = self.episode
        if ep is None:
            return
        if ep.pending is not None:
            state = self._state(ep.frame)
            self._close_pending(ep.last_obs, state, terminated, not terminated)
        self.episode = None
        self.episodes += 1
        self.m["episodes"].inc()
        log.info(
            "episode %d ended (%s): %d steps, %d under the pilot",
            self.episode_id,
            why,
            ep.steps,
            ep.interventions,
        )

    def _step(self, g: int, a_ref) -> tuple:
        """One decision with the observation of now: closes the pending step, opens the next. Returns the
        policy's (clipped) action and the state, or None when the episode ended here."""
        np = self.np
        ep = self.episode
        _mode, _pos, _pt, _att, _at, _rc, _rt, ranges, _r = self._snapshot()
        state = self._state(ep.frame)
        obs = self._observe(state, ranges)
        fwd, _right = ep.frame.offset(*self._snapshot()[1][:2])
        success = fwd >= self.args.goal[0]
        time_up = ep.steps + (ep.pending is not None) >= self.args.max_steps
        self._close_pending(obs, state, success, time_up and not success)
        if success or time_up:
            self.episode = None
            self.episodes += 1
            self.m["episodes"].inc()
            log.info(
                "episode %d ended (%s): %d steps, %d under the pilot",
                self.episode_id,
                "goal" if success else "time limit",
                ep.steps,
                ep.interventions,
            )
            return None
        if ep.recorder.t % self.sim_seq_len == 0:  # a chunk boundary: newer weights may come in
            self._take_newer_weights()
        ep.recorder.before_step(self.runner, obs)
        action, logp, _mu = self.runner.step(obs["depth"], obs["features"], self.rng)
        a_ref = np.zeros(2, np.float32) if a_ref is None else np.asarray(a_ref, np.float32)
        stored = a_ref if g else action
        ep.pending = (np.asarray(stored, np.float32), a_ref, int(g), float(logp))
        ep.last_obs = obs
        return np.clip(action, -1.0, 1.0)

    def _relabel_pending(self, a_ref) -> None:
        """The open step's setpoint was blocked by the pilot's switch: the step is the pilot's (g = 1)."""
        ep = self.episode
        if ep is None or ep.pending is None:
            return
        a = self.np.asarray(a_ref, self.np.float32)
        ep.pending = (a, a, 1, ep.pending[3])

    # --- the loop ------------------------------------------------------------------------------------------------
    def _fly(self) -> None:
        from iarl.config import SEQ_LEN

        a, v = self.args, self.vehicle
        self.sim_seq_len = SEQ_LEN
        self.frame = None
        self.goal = self.sim.goal
        self.episode: Episode | None = None
        self.episodes = 0
        self.episode_id = self.next_seq = int(time.time() * 1000) * 1000  # never reused by a restarted actor
        self.state = State.WAITING
        self.hold_since = self.entered_at = self.enter_sent_t = 0.0
        self.hold_problem = ""
        self.hold_cmd_t = -math.inf
        self.hb_confirmed = False
        self.yaw_hold = 0.0
        self.d_target = 0.0
        self.handback = HandbackWatcher(self._handback_on)
        self.wait_notice, self.arm_notice = Notice(), Notice()
        self.link_lost_since: float | None = None
        self.link_hold_t, self.link_holds, self.had_control = -math.inf, 0, False
        self.we_armed, self.left_ground, self.arm_sent_t = False, False, None
        if not v.tel.armed and not a.arm:
            log.info("waiting for the pilot to arm (pass --arm to let the actor arm)")
        handlers = {
            State.WAITING: self._waiting,
            State.ENTERING: self._entering,
            State.FLYING: self._flying,
            State.HOLDING: self._holding,
            State.PILOT: self._piloting,
        }
        dt = self.sim.dt
        tick = time.monotonic()
        while not self.stop.is_set() and not (a.max_episodes and self.episodes >= a.max_episodes):
            tick += dt
            self.stop.wait(max(0.0, tick - time.monotonic()))
            if time.monotonic() - tick > 1.0:  # far behind (a long stall): resynchronise
                tick = time.monotonic()
            now = time.monotonic()
            self._drain()
            self._send_spooled()
            if not self._watch_link(now):
                continue
            self._arming(now)
            if self.we_armed and v.tel.in_air:
                self.left_ground = True
            mode, _pos, *_r = self._snapshot()
            rc, rc_t = self._snapshot()[5:7]
            rc_fresh = now - rc_t <= a.max_obs_age
            edge = self.handback.update(rc, rc_fresh)
            handlers[self.state](now, mode, rc, rc_fresh, edge)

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

    def _watch_link(self, now: float) -> bool:
        """False while the vehicle link is lost: said once, Hold once per LINK_HOLD_PERIOD_S if the actor had
        control, and past --link-lost-exit the actor gives up."""
        a, v = self.args, self.vehicle
        silent = now - v.tel.link_t()
        if silent > a.link_timeout:
            if self.link_lost_since is None:
                self.link_lost_since = now
                self.had_control = self.state in (State.FLYING, State.HOLDING, State.ENTERING)
                log.warning(
                    "vehicle link lost: no MAVLink from the vehicle for %.1fs (--link-timeout %.1f); %s",
                    silent,
                    a.link_timeout,
                    f"commanding Hold every {LINK_HOLD_PERIOD_S:.0f}s until it answers"
                    if self.had_control
                    else "the pilot had control: commanding nothing",
                )
                if self.had_control and not self.silent_hold():
                    self.m["holds"].labels(actor=a.actor, reason="link").inc()
                self._end_episode("vehicle link lost")
                self.guard.disarm()
                self.state = State.WAITING
                self.handback.reset()
            if self.had_control and now - self.link_hold_t >= LINK_HOLD_PERIOD_S:
                self.link_hold_t = now
                if v.set_mode("HOLD"):
                    self.link_holds += 1
            if a.link_lost_exit and now - self.link_lost_since > a.link_lost_exit:
                raise ServiceError(
                    f"vehicle link lost for {now - self.link_lost_since:.0f}s (--link-lost-exit {a.link_lost_exit:g}): giving up after {self.link_holds} Hold attempts"
                )
            return False
        if self.link_lost_since is not None:
            log.info(
                "vehicle link back after %.1fs (%d Hold attempts): waiting for the pilot's hand-back",
                now - self.link_lost_since,
                self.link_holds,
            )
            self.link_lost_since, self.link_holds = None, 0
            self.hold_cmd_t = now
            if self.had_control:
                v.set_mode("HOLD")  # whatever it did meanwhile, it is not flown by this actor any more
            self.had_control = False
        return True

    def silent_hold(self) -> bool:
        """Holding level because nothing came from the vehicle (already counted as a hold for the link)."""
        return self.state is State.HOLDING and self.hold_problem.startswith(LINK_SILENT)

    def _arming(self, now: float) -> None:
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
        if v.tel.hb_t == -math.inf:
            return  # no HEARTBEAT yet: whether the pilot armed it is not known
        if v.tel.armed:
            return  # the pilot armed it: nothing to do
        missing = self._problems(now)
        if missing:
            self.arm_notice.say(reason_key("; ".join(missing)), "not arming (--arm): %s", "; ".join(missing))
            return
        self.arm_notice.say("arming", "arming: depth, ranges, position, RC and weights are present")
        self.arm_sent_t = now
        v.arm()

    def _try_entry(self, now: float, rc: dict, why: str) -> None:
        refusal = self._gate(now)
        if refusal is not None:
            log.warning("%s refused: %s", why, refusal)
            return
        self._fix_frame()
        self.guard.arm(
            rc
        )  # the switch's position at entry: any move to a pilot mode from here is a take-over
        self._level()  # PX4 needs a setpoint before it enters offboard
        self.vehicle.set_mode("OFFBOARD")
        self.enter_sent_t, self.hb_confirmed = now, False  # heartbeats from before this entry say nothing
        self.state = State.ENTERING
        self.wait_notice.clear()
        log.info("%s: entering offboard", why)

    def _waiting(self, now: float, mode: str, rc: dict, rc_fresh: bool, edge: bool) -> None:
        if edge:
            self._try_entry(now, rc, "the pilot's hand-back")
            return
        refusal = self._gate(now) if self.vehicle.tel.hb_t > -math.inf else "no heartbeat yet"
        text = f"not fit to fly: {refusal}" if refusal else "waiting for the pilot's hand-back"
        self.wait_notice.say(reason_key(text), "%s (vehicle in %s)", text, mode)

    def _entering(self, now: float, mode: str, rc: dict, rc_fresh: bool, edge: bool) -> None:
        if self._pilot_took_over(now, mode, rc, rc_fresh):
            return
        self._level()
        r = self.vehicle.ack("mode-OFFBOARD", self.enter_sent_t)
        if r == "accepted":
            self.state, self.entered_at, self.hb_confirmed = State.FLYING, now, False
            log.info("offboard started")
            if self.episode is None:
                self._new_episode()
        elif r is not None:
            log.warning("the vehicle refused offboard: %s", r)
            self.guard.disarm()
            self.state = State.WAITING
            self.handback.reset()
        elif now - self.enter_sent_t > ENTRY_CONFIRM_S:
            log.warning("no answer to the offboard command within %.0fs: commanding Hold", ENTRY_CONFIRM_S)
            self._hold(now, "offboard not confirmed")

    def _pilot_took_over(self, now: float, mode: str, rc: dict, rc_fresh: bool) -> bool:
        """The pilot's switch (RC_CHANNELS, at once) or a pilot mode / another mode in HEARTBEAT (1 Hz): True
        when the actor gave up control here."""
        from iarl.mavlink import px4

        v = self.vehicle
        if mode == "OFFBOARD":
            self.hb_confirmed = True
        # a heartbeat right after the entry may predate it: a non-OFFBOARD one counts once OFFBOARD was
        # seen, or once a full heartbeat period and more has passed since the entry
        with v.tel.lock:
            hb_t = v.tel.hb_t
        left = mode != "OFFBOARD" and (self.hb_confirmed or hb_t - self.enter_sent_t > 1.5)
        seen = self.guard.seen()
        if seen is not None or (left and mode in px4.PILOT_MODES):
            self.guard.arm_block()
            t_switch, what = seen if seen is not None else (hb_t, mode)
            self.state = State.PILOT
            log.info(
                "the pilot took over (%s, seen %s %.3fs after it arrived; monotonic %.3f): g = 1 from this step, no setpoints",
                what,
                "in RC_CHANNELS" if seen is not None else "in HEARTBEAT",
                now - t_switch,
                now,
            )
            self._piloting(now, mode, rc, rc_fresh, False)
            return True
        if left:
            self._end_episode(f"vehicle left offboard for {mode}")
            self.guard.disarm()
            self.state = State.WAITING
            self.handback.reset()
            log.warning("the vehicle left offboard for %s: waiting for the pilot's hand-back", mode)
            return True
        return False

    def _flying(self, now: float, mode: str, rc: dict, rc_fresh: bool, edge: bool) -> None:
        a = self.args
        if self._pilot_took_over(now, mode, rc, rc_fresh):
            return
        problem = self._problem(now)
        if problem is not None:
            self.m["holds"].labels(actor=a.actor, reason=_reason(problem)).inc()
            if problem.startswith(LINK_SILENT):
                # said once by the link watch ("vehicle link lost") at --link-timeout, if it lasts that long
                log.info("holding level: %s", problem)
            else:
                log.warning("holding level: %s", problem)
            self._end_episode(f"hold: {problem}")
            self.state, self.hold_since, self.hold_problem = State.HOLDING, now, problem
            self._level()
            return
        outside = self._outside()
        if outside is not None:
            self.m["holds"].labels(actor=a.actor, reason="geofence").inc()
            log.warning("%s: ending offboard, Hold", outside)
            self._hold(now, "geofence")
            return
        if self.episode is None:
            self._new_episode()
        flown = self._step(0, None)
        if flown is None:  # the episode ended at the goal or the time limit
            self._hold(now, "episode over")
            return
        tilt = self.sim.max_tilt  # action 1.0 means the simulation's full tilt
        if not self._setpoint(float(flown[0]) * tilt, float(flown[1]) * tilt):
            # the switch arrived between the decision and its setpoint: that step is the pilot's
            a_ref = self.stick.a_ref(self._snapshot()[5])
            self._relabel_pending(a_ref if a_ref is not None else (0.0, 0.0))

    def _holding(self, now: float, mode: str, rc: dict, rc_fresh: bool, edge: bool) -> None:
        if self._pilot_took_over(now, mode, rc, rc_fresh):
            return
        problem = self._problem(now)
        if problem is None:
            log.info("observations back after %.1fs: flying a new episode", now - self.hold_since)
            self.state = State.FLYING
            self._new_episode()
        elif problem.startswith(LINK_SILENT):
            self._level()  # a Hold could not reach the vehicle: the link watch commands it at --link-timeout
        elif now - self.hold_since > self.args.hold_timeout:
            log.warning("still %s after %.1fs: ending offboard, Hold", problem, now - self.hold_since)
            self._hold(now, problem)
        else:
            self._level()

    def _piloting(self, now: float, mode: str, rc: dict, rc_fresh: bool, edge: bool) -> None:
        from iarl.mavlink import px4

        with self.vehicle.tel.lock:
            hb_t = self.vehicle.tel.hb_t
        if mode not in px4.PILOT_MODES and mode != "OFFBOARD" and hb_t > self.guard_seen_t() + 1.5:
            self._end_episode(f"the pilot switched to {mode}")
            self.state = State.WAITING
            self.handback.reset()
            return
        if edge:
            refusal = self._gate(now)
            if refusal is not None:
                log.warning("the pilot's hand-back refused: %s", refusal)
            else:
                self._try_entry(now, rc, "the pilot's hand-back")
                return
        a_ref = self.stick.a_ref(rc) if rc_fresh else None
        problem = self._problem(now)
        if problem is not None or a_ref is None:
            if self.episode is not None:
                self._end_episode(f"not recording under the pilot: {problem or 'no stick positions'}")
            return  # the pilot flies; the actor records nothing and commands nothing
        if self.episode is None:
            if self.frame is None:
                return
            self._new_episode()
        self._step(1, a_ref)

    def guard_seen_t(self) -> float:
        seen = self.guard.seen()
        return seen[0] if seen is not None else -math.inf

    def _hold(self, now: float, why: str) -> None:
        """End offboard into PX4's Hold; the actor waits for a fresh hand-back after it."""
        self._end_episode(f"hold: {why}")
        self.vehicle.set_mode("HOLD")
        self.guard.disarm()
        self.hold_cmd_t = now
        self.state = State.WAITING
        self.handback.reset()

    def _shutdown(self) -> None:
        v = self.vehicle
        try:
            if v is not None and getattr(self, "episode", None) is not None:
                self._end_episode("stopped")
            state = getattr(self, "state", State.WAITING)
            if v is not None and state in (State.FLYING, State.HOLDING, State.ENTERING):
                log.info("stopping: ending offboard, Hold")
                self._level()
                t = time.monotonic()
                v.set_mode("HOLD")
                while v.ack("mode-HOLD", t) is None and time.monotonic() - t < 1.0:
                    time.sleep(0.05)
            if v is not None and getattr(self, "we_armed", False) and not self.left_ground:
                t = time.monotonic()
                v.arm(False)
                while v.ack("disarm", t) is None and time.monotonic() - t < 1.0:
                    time.sleep(0.05)
                log.info(
                    "disarm: %s (armed by this actor, it never left the ground)",
                    v.ack("disarm", t) or "no answer",
                )
        finally:
            deadline = time.monotonic() + self.args.drain_timeout
            while len(self.spool) and time.monotonic() < deadline:  # bounded wait for the last acks
                time.sleep(0.1)
                self._drain_acks_only()
                self._send_spooled()
            if len(self.spool):
                log.info("%d chunks stay in the spool %s until the next run", len(self.spool), self.spool.dir)
            if v is not None:
                v.close()

    def _drain_acks_only(self) -> None:
        for msg in self.queues["ack"].drain():
            try:
                ack = self.codec.decode_ack(msg.payload)
            except self.codec.WireError:
                continue
            if ack.actor == self.args.actor:
                self.spool.ack_ranges(ack.ranges)


def run_actor(args: argparse.Namespace, stop: threading.Event) -> int:
    """The body of the service (what `iarl actor --backend mavsdk` runs under run_service)."""
    return MavsdkActor(args, stop).run()


if __name__ == "__main__":
    import sys

    sys.exit(main(build_parser().parse_args()))
