"""`iarl actor --backend mavsdk`: fly a real PX4 drone (or `iarl sitl`) with the current policy; the safety
pilot is the expert. This module holds its flags, and this text is their --help (docs/architecture.md, "Real
drones"; the actor's parts: `mavsdk_backend` set-up, `mavsdk_machine` states, `mavsdk_vehicle` MAVSDK).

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
with COM_FLTMODE1..6, or RC_MAP_OFFB_SW), asked of the vehicle at 20 Hz (SET_MESSAGE_INTERVAL; PX4 streams 10
Hz), and decided the moment the message arrives, not at the next decision, besides HEARTBEAT (1 Hz on PX4):
from then on no setpoint goes out, the steps are g = 1 and the sticks (RC_MAP_ROLL / RC_MAP_PITCH with RCx_MIN /
TRIM / MAX / REV / DZ) are a_ref, as long as the vehicle is in the air (a landed vehicle's steps are not
recorded). A channel map that cannot be read is said in one line and the actor does not fly; the optional
RC_MAP_OFFB_SW is asked once, and its absence costs no retries.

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
--geofence box around the entry point ends offboard and commands Hold. The pilot's take-over always wins: no
Hold goes out unless a fresh RC_CHANNELS shows the pilot's switch away from the pilot's modes (else the actor
stops its setpoints and PX4's offboard-loss failsafe ends Offboard). When every stream from the vehicle
(HEARTBEAT, telemetry, RC, ranges) stopped together for half of --max-obs-age, the cause is the link, not a
sensor: it holds level, and no MAVLink for --link-timeout is "vehicle link lost" (said once): setpoints stop and
no command goes out while the pilot's switch cannot be seen (PX4's offboard-loss failsafe, COM_OF_LOSS_T then
COM_OBL_ACT, ends Offboard; set COM_OBL_ACT to Hold); after the link's return Hold is commanded only if a
HEARTBEAT from after it still shows Offboard with the switch away from the pilot's modes; the actor exits after
--link-lost-exit (or waits; 0).
One actor per vehicle connection: a second on the same port exits with one line. SIGINT / SIGTERM stop it
within a second in every wait.

Data: each chunk is written to the spool (services/actor/spool.py, one file per chunk, atomically) before it
is published on `iarl/<run>/traj/<actor>`, and resent until the learner acknowledges it on
`iarl/<run>/ack/<actor>`; then the file is deleted. A learner outage or an actor restart loses nothing.
"""

from __future__ import annotations

import argparse

from iarl.config import SEQ_MODES
from services.common import add_standard_args


def pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not two numbers A,B") from None
    return a, b


def positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text} must be positive")
    return v


def non_negative(text: str) -> float:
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
            choices=SEQ_MODES,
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
        type=positive,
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
        "--record",
        action="store_true",
        help="record the pilot's flights (paper section 5: the frames of expert manipulation collected first): every "
        "step the pilot flies, armed and in the air in a pilot mode, is recorded with g = 1 and the sticks as a_ref, "
        "spooled and sent as always; the actor never takes the vehicle (the hand-back is ignored, no --arm)",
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
        type=positive,
        default=1.5,
        help="seconds without any MAVLink from the vehicle before the link is lost (default: 1.5)",
    )
    g.add_argument(
        "--link-lost-exit",
        type=non_negative,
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
        type=positive,
        default=0.1,
        help="roll and pitch setpoints are clamped to this many radians (default: 0.1, the simulation's full action)",
    )
    c.add_argument(
        "--max-obs-age",
        type=positive,
        default=0.5,
        help="hold when the depth image, ranges or position are older than this, seconds (default: 0.5)",
    )
    c.add_argument(
        "--hold-timeout",
        type=positive,
        default=2.0,
        help="after this many seconds of holding level in offboard, end offboard and command Hold (default: 2)",
    )
    c.add_argument(
        "--max-learner-gap",
        type=non_negative,
        default=10.0,
        help="hold when no learner has been alive for this many seconds (0 = keep flying with the last weights; default: 10)",
    )
    c.add_argument(
        "--geofence",
        type=positive,
        default=10.0,
        help="half-width in metres of the box around the entry point, along and across the entry heading; leaving it ends offboard and commands Hold (default: 10)",
    )
    c.add_argument(
        "--geofence-height",
        type=positive,
        default=1.5,
        help="metres above or below the entry altitude that also end offboard (default: 1.5)",
    )
    c.add_argument(
        "--alt-band",
        type=pair,
        default=(0.5, 3.0),
        metavar="MIN,MAX",
        help="offboard is entered only between these heights in metres above home (default: 0.5,3)",
    )
    c.add_argument(
        "--goal",
        type=pair,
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
        type=pair,
        default=(0.2, 0.8),
        metavar="MIN,MAX",
        help="thrust setpoints are clamped to this range (default: 0.2,0.8)",
    )
    c.add_argument(
        "--alt-gains",
        type=pair,
        default=(0.3, 0.2),
        metavar="KP,KD",
        help="altitude loop: thrust per metre of error and per m/s of climb rate (default: 0.3,0.2)",
    )
    s = p.add_argument_group("spool")
    s.add_argument("--spool-dir", help="where unacknowledged chunks wait (default: runs/<run>/spool/<actor>)")
    s.add_argument(
        "--resend-after",
        type=positive,
        default=2.0,
        help="seconds before an unacknowledged chunk is sent again, doubling up to 60 (default: 2)",
    )
    s.add_argument(
        "--resend-rate",
        type=positive,
        default=20.0,
        help="at most this many resent chunks per second (default: 20)",
    )
    s.add_argument(
        "--spool-max-mb",
        type=positive,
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
        type=non_negative,
        default=3.0,
        help="on stop, seconds to wait for the last acknowledgements (default: 3)",
    )
    if own:
        add_standard_args(p)
    return p
