"""`iarl actor --backend mavsdk`: fly a real PX4 drone (or `iarl sitl`) with the current policy; the safety
pilot is the expert.

    python -m services.actor.mavsdk_backend --actor drone0 --system-address udpin://0.0.0.0:14540 --run myrun

Control: PX4 offboard ATTITUDE. The policy's (pitch, roll) in [-1, 1] mean +-0.1 rad as in the simulation
and are clamped to --max-tilt; yaw is held at the heading where the actor took control; thrust comes from
this actor's own altitude loop (attitude offboard does not hold altitude). A level setpoint is sent before
offboard is started, as PX4 requires.

The expert is the safety pilot: the flight mode leaving OFFBOARD for a pilot mode (ALTCTL, POSCTL,
STABILIZED, MANUAL) is g = 1, and the sticks (RC_CHANNELS through MAVSDK's MavlinkDirect, normalised with
the vehicle's RC_MAP_ROLL / RC_MAP_PITCH and RCx_MIN / TRIM / MAX / REV / DZ parameters) are a_ref. While the
pilot flies, this actor sends nothing; it records, and the policy keeps seeing every frame. The pilot hands
back by switching to OFFBOARD again or, on a real PX4 (which refuses Offboard without a live setpoint
stream), with the --handback-channel switch, on which the actor restarts offboard itself.

Observations, built exactly as the simulation's (`iarl.sim.sensors.Sensors.encode`): the depth image of the
companion computer's camera from Zenoh (`iarl/<run>/depth/<actor>`, format in `iarl.mavlink.depth`), the
ultrasonic ranges from DISTANCE_SENSOR (orientation yaw 270 / none / yaw 90 = left / front / right), the
velocity from LOCAL_POSITION_NED rotated into the body frame, and the goal angle from the local position and
--goal, both placed in the simulation's frame by the pose where the actor first took control
(`iarl.mavlink.frames.EntryFrame`).

Safety: it arms only with --arm and enters offboard only armed and in the air. Stale observations (depth
older than --max-obs-age, ultrasonic or position likewise) or a learner gone for --max-learner-gap make it
hold: a level setpoint at once, PX4's Hold mode after --hold-timeout. Leaving the --geofence box around the
entry point ends offboard and commands Hold. After any Hold, only the pilot's hand-back starts it again.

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
from dataclasses import dataclass, field
from pathlib import Path

from services.common import (
    ServiceError,
    add_standard_args,
    limit_threads,
    open_zenoh,
    run_service,
    setup_logging,
    start_metrics,
)

log = logging.getLogger("actor")

REAL_SCENARIO = 1000  # the chunk's scenario field for real flights (the simulation's scenes are 0..99)
ENTRY_CONFIRM_S = 3.0  # how long offboard.start() may take to show OFFBOARD in the heartbeat
HANDBACK_PWM = 1700  # a hand-back switch above this is "on"
# DISTANCE_SENSOR orientation -> index in the simulation's (left, front, right) ranges
US_ORIENTATION = {6: 0, 0: 1, 2: 2}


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
        help="arm the vehicle if it is disarmed (default: never arm; the pilot arms)",
    )
    g.add_argument(
        "--handback-channel",
        type=int,
        default=0,
        help="RC channel of the pilot's hand-back switch: while the pilot flies, the switch going high makes the actor restart offboard (a real PX4 refuses an RC switch to Offboard without a setpoint stream). 0 = off: the pilot hands back by switching to OFFBOARD",
    )
    g.add_argument(
        "--wait-handback",
        action="store_true",
        help="take control only when the pilot hands over (mode switch to OFFBOARD or --handback-channel), "
        "the first time too (default: the actor starts offboard itself once armed and in the air)",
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
        ("ultrasonic", "ranges"),
        ("learner", "learner"),
    ):
        if word in problem:
            return label
    return "other"


# --- what MAVSDK tells us ----------------------------------------------------------------------------------------


@dataclass
class Telemetry:
    """The latest of each stream with the monotonic time it arrived; written by MAVSDK's callback thread."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    mode: str = "UNKNOWN"
    armed: bool = False
    in_air: bool = False
    pos: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # north, east, down, v_north, v_east, v_down
    pos_t: float = -math.inf
    att: tuple = (0.0, 0.0, 0.0)  # roll, pitch, yaw (radians, FRD / NED)
    att_t: float = -math.inf
    rc: dict = field(default_factory=dict)  # channel -> PWM
    rc_t: float = -math.inf
    ranges: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    ranges_t: list = field(default_factory=lambda: [-math.inf] * 3)

    def on_mode(self, mode, _ud=None) -> None:
        with self.lock:
            self.mode = mode.name

    def on_armed(self, armed, _ud=None) -> None:
        self.armed = bool(armed)

    def on_in_air(self, in_air, _ud=None) -> None:
        self.in_air = bool(in_air)

    def on_position_velocity(self, pv, _ud=None) -> None:
        p, v = pv.position, pv.velocity
        with self.lock:
            self.pos = (p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)
            self.pos_t = time.monotonic()

    def on_attitude(self, e, _ud=None) -> None:
        with self.lock:
            self.att = (math.radians(e.roll_deg), math.radians(e.pitch_deg), math.radians(e.yaw_deg))
            self.att_t = time.monotonic()

    def on_rc(self, msg, _ud=None) -> None:
        f = json.loads(msg.fields_json)
        n = int(f.get("chancount", 18)) or 18
        rc = {ch: int(f.get(f"chan{ch}_raw", 0)) for ch in range(1, min(n, 18) + 1)}
        with self.lock:
            self.rc, self.rc_t = rc, time.monotonic()

    def on_distance(self, msg, _ud=None) -> None:
        f = json.loads(msg.fields_json)
        i = US_ORIENTATION.get(int(f.get("orientation", -1)))
        if i is None:
            return
        with self.lock:
            self.ranges[i] = float(f.get("current_distance", 0)) / 100.0
            self.ranges_t[i] = time.monotonic()


class Vehicle:
    """The MAVSDK side: connection, parameters, telemetry subscriptions and the few commands the actor sends."""

    def __init__(self, args: argparse.Namespace) -> None:
        try:
            import mavsdk
        except ImportError:
            raise ServiceError(
                "the MAVSDK backend needs the mavsdk package (4.x): pip install -c constraints.txt -e '.[drone]'"
            ) from None
        from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.offboard import Attitude, Offboard
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry as MavTelemetry

        self._install_log(mavsdk, args.mavsdk_log)
        self.Attitude = Attitude
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        result = self.mavsdk.add_any_connection(args.system_address)
        if result != ConnectionResult.SUCCESS:
            raise ServiceError(
                f"MAVSDK cannot open {args.system_address}: {result.name}; check the URL (udpin://HOST:PORT, serial:///dev/...:BAUD) and that the port is free"
            )
        system = self.mavsdk.first_autopilot(args.connect_wait)
        if system is None:
            raise ServiceError(
                f"no autopilot heartbeat on {args.system_address} within {args.connect_wait:.0f}s: is the vehicle (or `iarl sitl`) sending there?"
            )
        self.system = system
        kind = system.autopilot_type().name
        if kind != "PX4":
            log.warning("the autopilot reports itself as %s: flight modes are read as PX4's", kind)
        self.tel = Telemetry()
        self.telemetry = MavTelemetry(system)
        self.offboard = Offboard(system)
        self.action = Action(system)
        self.param = Param(system)
        self.direct = MavlinkDirect(system)
        t = self.tel
        self.telemetry.subscribe_flight_mode(t.on_mode)
        self.telemetry.subscribe_armed(t.on_armed)
        self.telemetry.subscribe_in_air(t.on_in_air)
        self.telemetry.subscribe_position_velocity_ned(t.on_position_velocity)
        self.telemetry.subscribe_attitude_euler(t.on_attitude)
        self.direct.subscribe_message("RC_CHANNELS", t.on_rc)
        self.direct.subscribe_message("DISTANCE_SENSOR", t.on_distance)

    @staticmethod
    def _install_log(mavsdk, level_name: str) -> None:
        """MAVSDK's log lines into our logging, at or above `level_name`."""
        lowest = getattr(logging, str(level_name).upper(), logging.WARNING)
        to_py = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}
        mlog = logging.getLogger("mavsdk")

        def handler(level, message, _file, _line) -> bool:
            lv = to_py.get(int(level), logging.INFO)
            if lv >= lowest:
                mlog.log(lv, "%s", message)
            return True  # never MAVSDK's own colour lines on stdout

        mavsdk.log_subscribe(handler)

    def param_float(self, name: str, default: float | None = None) -> float:
        try:
            return float(self.param.get_param_float(name))
        except Exception as e:
            if default is None:
                raise ServiceError(f"cannot read the vehicle parameter {name}: {e}") from None
            return default

    def param_int(self, name: str, default: int | None = None) -> int:
        try:
            return int(self.param.get_param_int(name))
        except Exception as e:
            if default is None:
                raise ServiceError(f"cannot read the vehicle parameter {name}: {e}") from None
            log.warning("vehicle parameter %s unreadable (%s): using %d", name, e, default)
            return default

    def stick_map(self):
        """RC_MAP_ROLL / RC_MAP_PITCH and their channels' calibration, read from the vehicle."""
        from iarl.mavlink import px4

        chans = {"roll": self.param_int("RC_MAP_ROLL", 1), "pitch": self.param_int("RC_MAP_PITCH", 2)}
        cal = {}
        for axis, ch in chans.items():
            names = px4.rc_param_names(ch)
            values = {f: self.param_float(n) for f, n in names.items() if f in ("min", "trim", "max")}
            values["rev"] = self.param_float(names["rev"], 1.0)
            values["dz"] = self.param_float(names["dz"], 0.0)
            if not values["min"] < values["trim"] < values["max"]:
                raise ServiceError(
                    f"RC{ch} calibration min {values['min']} / trim {values['trim']} / max {values['max']} is not ordered: calibrate the radio"
                )
            cal[axis] = px4.RcChannel(**values)
        return px4.StickMap(chans["roll"], chans["pitch"], cal["roll"], cal["pitch"])

    def set_attitude(self, roll: float, pitch: float, yaw: float, thrust: float) -> None:
        """FRD / NED radians and normalised thrust."""
        self.offboard.set_attitude(
            self.Attitude(math.degrees(roll), math.degrees(pitch), math.degrees(yaw), thrust)
        )

    def start_offboard(self) -> str | None:
        """Start offboard (a setpoint must have been set); None on success, else the reason."""
        try:
            self.offboard.start()
            return None
        except Exception as e:
            return str(e)

    def hold(self) -> None:
        """End offboard into PX4's Hold (MAVSDK's offboard.stop commands Hold); action.hold as a fallback."""
        try:
            self.offboard.stop()
        except Exception as e:
            log.warning("offboard.stop failed (%s): commanding Hold", e)
            try:
                self.action.hold()
            except Exception as e2:
                log.error("Hold was not accepted: %s; the pilot must take over", e2)

    def arm(self) -> None:
        try:
            self.action.arm()
        except Exception as e:
            raise ServiceError(f"the vehicle refused to arm: {e}") from None

    def close(self) -> None:
        self.mavsdk.destroy()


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
        limit_threads(1)
        import numpy as np

        from iarl import metrics
        from iarl.config import ModelConfig, SimConfig
        from iarl.mavlink import depth as depth_msg
        from iarl.policy.model import PolicyRunner
        from iarl.sim.sensors import Sensors
        from iarl.wire import codec, keys
        from iarl.wire.session import BoundedQueue, declare_alive, subscribe_to_queue, watch_alive
        from services.actor.main import WeightsWatcher, _fetch_weights, actor_metrics
        from services.actor.spool import Spool

        args = self.args
        keys.check_name(args.actor, "actor")
        if args.max_tilt > 0.35:
            raise ServiceError("--max-tilt above 0.35 rad (20 degrees) is not a safe limit for this policy")
        if not 0.0 <= args.thrust_range[0] < args.thrust_range[1] <= 1.0:
            raise ServiceError("--thrust-range must be MIN,MAX with 0 <= MIN < MAX <= 1")
        if args.handback_channel < 0 or args.handback_channel > 18:
            raise ServiceError("--handback-channel must be an RC channel 1..18 (0 = off)")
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
        self.watcher = WeightsWatcher(weights_q, shapes, self.m["rejects"], self.stop)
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
            w = _fetch_weights(
                session, args.run, self.runner, args.weights_wait, self.stop, self.m["rejects"]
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
            self.vehicle = Vehicle(args)
            self.stick = self.vehicle.stick_map()
            self.hover = (
                args.hover_thrust
                if args.hover_thrust is not None
                else self.vehicle.param_float("MPC_THR_HOVER", 0.5)
            )
            log.info(
                "vehicle found: RC roll ch%d, pitch ch%d; hover thrust %.2f",
                self.stick.roll_channel,
                self.stick.pitch_channel,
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

    def _problem(self, now: float) -> str | None:
        """Why the actor must not fly the policy now (None: it may)."""
        a = self.args
        _mode, _pos, pos_t, _att, att_t, _rc, _rc_t, _r, ranges_t = self._snapshot()
        if self.depth is None:
            return "no depth image yet"
        frame, arrived = self.depth
        age = max(now - arrived, time.time() - frame.stamp)
        self.m["obs_age"].set(age)
        if age > a.max_obs_age:
            return f"depth image {age:.2f}s old"
        if now - min(pos_t, att_t) > a.max_obs_age:
            return "position or attitude stale"
        if now - min(ranges_t) > a.max_obs_age:
            return "ultrasonic ranges stale"
        if a.max_learner_gap and not self.learners and now - self.learner_seen > a.max_learner_gap:
            return f"no learner for {now - self.learner_seen:.0f}s"
        return None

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

    def _setpoint(self, pitch_sim: float, roll_sim: float) -> None:
        """Send a tilt in the simulation's sense (+ pitch forward, + roll right), clamped to --max-tilt."""
        lim = self.args.max_tilt
        roll = min(lim, max(-lim, roll_sim))
        pitch = min(lim, max(-lim, pitch_sim))
        self.vehicle.set_attitude(roll, -pitch, self.yaw_hold, self._thrust())

    def _level(self) -> None:
        self._setpoint(0.0, 0.0)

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

    def _enter_offboard(self, now: float) -> bool:
        self._fix_frame()
        self._level()  # PX4 (and MAVSDK) need a setpoint before offboard starts
        why = self.vehicle.start_offboard()
        if why is not None:
            log.warning("offboard refused: %s", why)
            return False
        self.entered_at = now
        log.info("offboard started")
        return True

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

    # --- the loop ------------------------------------------------------------------------------------------------
    def _fly(self) -> None:
        from iarl.config import SEQ_LEN
        from iarl.mavlink import px4

        a, v = self.args, self.vehicle
        self.sim_seq_len = SEQ_LEN
        self.frame = None
        self.goal = self.sim.goal
        self.episode: Episode | None = None
        self.episodes = 0
        self.episode_id = self.next_seq = int(time.time() * 1000) * 1000  # never reused by a restarted actor
        self.state = "IDLE"
        self.hold_since = 0.0
        self.entered_at = 0.0
        self.yaw_hold = 0.0
        self.d_target = 0.0
        # the first entry is the actor's (unless --wait-handback); later ones are the pilot's hand-back
        self.auto_start = not a.wait_handback
        self.hold_cmd_t = -math.inf
        self.awaiting_exit = False  # a Hold was commanded and the heartbeat has not shown it yet
        last_note, handback_was = 0.0, False
        if not v.tel.armed:
            if a.arm:
                deadline = time.monotonic() + a.connect_wait
                while not self.stop.is_set() and not v.tel.armed and time.monotonic() < deadline:
                    v.arm()
                    self.stop.wait(0.5)
                log.info("armed")
            else:
                log.info("waiting for the pilot to arm (pass --arm to let the actor arm)")
        dt = self.sim.dt
        tick = time.monotonic()
        while not self.stop.is_set() and not (a.max_episodes and self.episodes >= a.max_episodes):
            tick += dt
            self.stop.wait(max(0.0, tick - time.monotonic()))
            if time.monotonic() - tick > 1.0:  # far behind (a long blocking call): resynchronise
                tick = time.monotonic()
            now = time.monotonic()
            self._drain()
            self._send_spooled()
            mode, pos, *_rest = self._snapshot()
            rc, rc_t = self._snapshot()[5:7]
            problem = self._problem(now)
            handback = (
                bool(a.handback_channel) and now - rc_t < 1.0 and rc.get(a.handback_channel, 0) > HANDBACK_PWM
            )
            handback_edge, handback_was = handback and not handback_was, handback

            if self.state == "IDLE":
                flying_ok = v.tel.armed and v.tel.in_air and problem is None
                outside = self._outside() if self.frame is not None else None
                if mode != "OFFBOARD":
                    self.awaiting_exit = False
                elif self.awaiting_exit and now - self.hold_cmd_t < ENTRY_CONFIRM_S:
                    continue  # our own Hold is on its way: this OFFBOARD is not the pilot's hand-back
                if mode == "OFFBOARD":
                    if flying_ok and outside is None:  # the pilot handed back by the mode switch
                        self._fix_frame()
                        self.auto_start = False
                        self.state, self.entered_at = "FLYING", now
                        self._new_episode()
                        log.info("the pilot handed back: flying")
                    elif now - self.hold_cmd_t > 2.0:
                        log.warning(
                            "in OFFBOARD but not fit to fly (%s): commanding Hold",
                            problem or outside or "not armed / in the air",
                        )
                        self._level()
                        self._hold(now)
                    continue
                start = (self.auto_start and flying_ok) or (
                    handback_edge and flying_ok and mode in (*px4.PILOT_MODES, "HOLD")
                )
                if start and outside is None:
                    if self._enter_offboard(now):
                        self.auto_start = False
                        self.state = "ENTERING"
                elif now - last_note > 5.0:
                    last_note = now
                    log.info(
                        "idle in %s (%s)",
                        mode,
                        problem
                        or outside
                        or (
                            "disarmed"
                            if not v.tel.armed
                            else "on the ground"
                            if not v.tel.in_air
                            else "waiting for the pilot's hand-back"
                        ),
                    )
                continue

            if self.state == "ENTERING":
                self._level()
                if mode == "OFFBOARD":
                    self.state = "FLYING"
                    self._new_episode()
                elif now - self.entered_at > ENTRY_CONFIRM_S:
                    log.warning("offboard accepted but the vehicle stayed in %s: not flying", mode)
                    self._hold(now)
                    self.state = "IDLE"
                continue

            if self.state in ("FLYING", "HOLDING") and mode != "OFFBOARD":
                if mode in px4.PILOT_MODES and self.state == "FLYING":
                    self.state = "PILOT"
                    log.info("the pilot took over (%s)", mode)
                else:
                    self._end_episode(f"vehicle left offboard for {mode}")
                    self.state = "IDLE"
                    continue

            if self.state == "HOLDING":
                if problem is None:
                    log.info("observations back after %.1fs: flying a new episode", now - self.hold_since)
                    self.state = "FLYING"
                    self._new_episode()
                elif now - self.hold_since > a.hold_timeout:
                    log.warning("still %s after %.1fs: ending offboard, Hold", problem, now - self.hold_since)
                    self._hold(now)
                    self.state = "IDLE"
                    continue
                else:
                    self._level()
                    continue

            if self.state == "PILOT":
                if mode == "OFFBOARD":
                    log.info("the pilot handed back")
                    self.state = "FLYING"
                elif mode not in px4.PILOT_MODES:
                    self._end_episode(f"the pilot switched to {mode}")
                    self.state = "IDLE"
                    continue
                else:
                    a_ref = self.stick.a_ref(rc) if now - rc_t <= a.max_obs_age else None
                    if problem is not None or a_ref is None:
                        self._end_episode(f"not recording under the pilot: {problem or 'RC_CHANNELS stale'}")
                        self.state = "IDLE"  # the pilot flies; the actor commands nothing
                        continue
                    if self.episode is None:
                        self._new_episode()
                    self._step(1, a_ref)
                    if handback_edge:
                        self._level()
                        if v.start_offboard() is None:
                            log.info("hand-back switch: offboard restarted")
                    continue

            # FLYING
            if problem is not None:
                self.m["holds"].labels(actor=a.actor, reason=_reason(problem)).inc()
                log.warning("holding level: %s", problem)
                self._end_episode(f"hold: {problem}")
                self.state, self.hold_since = "HOLDING", now
                self._level()
                continue
            outside = self._outside()
            if outside is not None:
                self.m["holds"].labels(actor=a.actor, reason="geofence").inc()
                log.warning("%s: ending offboard, Hold", outside)
                self._end_episode("geofence")
                self._hold(now)
                self.state = "IDLE"
                continue
            if self.episode is None:
                self._new_episode()
            flown = self._step(0, None)
            if flown is None:  # the episode ended at the goal or the time limit
                self._hold(now)
                self.state = "IDLE"
                continue
            tilt = self.sim.max_tilt  # action 1.0 means the simulation's full tilt
            self._setpoint(float(flown[0]) * tilt, float(flown[1]) * tilt)

    def _hold(self, now: float) -> None:
        """End offboard into Hold, and remember it so the heartbeat's lag is not read as a hand-back."""
        self.vehicle.hold()
        self.hold_cmd_t, self.awaiting_exit = now, True

    def _shutdown(self) -> None:
        v = self.vehicle
        try:
            if v is not None and getattr(self, "episode", None) is not None:
                self._end_episode("stopped")
            if v is not None and getattr(self, "state", "IDLE") in ("FLYING", "HOLDING", "ENTERING"):
                log.info("stopping: ending offboard, Hold")
                self._level()
                v.hold()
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
