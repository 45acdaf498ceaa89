"""`iarl sitl`: a PX4-like MAVLink vehicle on UDP, flown by the project's own physics, for the MAVSDK actor.

    python -m services.sitl.main --actor drone0 --target 127.0.0.1:14540 --run myrun

It sends MAVLink 2 from `--bind` (PX4 SITL's 127.0.0.1:14580) to `--target`, where the actor's MAVSDK
listens (`--system-address udpin://0.0.0.0:14540`), and answers to wherever MAVSDK writes from. The vehicle
is `iarl.mavlink.vehicle.EmulatedVehicle` (the simulation's drone and inner loops in a chosen scene); as a
companion computer's camera would, this process also renders the depth image and publishes it on Zenoh at
`iarl/<run>/depth/<actor>` (format: `iarl.mavlink.depth`). A safety pilot (`iarl.mavlink.pilot`) takes over
at `--takeover` windows or by the simulated pilot rule and flies the reference policy's a_ref on the sticks.
`--record` writes every setpoint, mode change, command and stick input as JSON lines, for tests and for
looking at a flight afterwards.

The vehicle starts disarmed, on the ground, in `--start-mode` (or, with --armed, hovering as after the
pilot's take-off); arming it puts it in a hover at the flight height at once (the take-off is not emulated).

As PX4: HEARTBEAT at 1 Hz (`--heartbeat-hz`), strictly periodic, so a mode change shows up to a second late
while the pilot's mode switch (RC_MAP_FLTMODE = 5 with COM_FLTMODE1..6) shows in the next RC_CHANNELS (a
periodic stream too: 10 Hz, or the rate SET_MESSAGE_INTERVAL asks). Scripted
transitions for the actor's safety tests: `--handover-after` (the pilot hands the vehicle over once armed),
`--land-at` (the pilot lands and stays armed), `--blackout` (the link goes silent both ways),
`--blackout-from-vehicle` (only the vehicle's messages are lost: the actor's still arrive), `--ranges` (which
range sensors are fitted), `--hide-param` (a parameter PX4 lacks: its read is never answered), `--arm-on-ground`
(an armed command leaves the vehicle idle on the ground), `--rc-hz` and `--fixed-rates` (the RC_CHANNELS rate,
and a vehicle that ignores SET_MESSAGE_INTERVAL). As PX4, the pilot's switch to Offboard is refused without a
setpoint stream (the actor must command it). SIGUSR1 makes the pilot work the hand-back input once, at a moment
a test chooses.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import select
import signal
import socket
import threading
import time

from services.common import ServiceError, add_standard_args, open_zenoh, run_service, setup_logging

log = logging.getLogger("sitl")


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not host or not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT, e.g. 127.0.0.1:14540")
    return host, p


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not two numbers A,B") from None
    return a, b


def _window(text: str):
    from iarl.mavlink.pilot import parse_window

    try:
        return parse_window(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(
        prog="iarl sitl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--actor",
        required=True,
        help="the actor flying this vehicle: the depth image goes to iarl/<run>/depth/<actor>",
    )
    p.add_argument(
        "--target",
        type=_hostport,
        default=("127.0.0.1", 14540),
        metavar="HOST:PORT",
        help="where MAVSDK listens (default: 127.0.0.1:14540)",
    )
    p.add_argument(
        "--bind",
        type=_hostport,
        default=("127.0.0.1", 14580),
        metavar="HOST:PORT",
        help="local UDP address to send from (default: 127.0.0.1:14580; port 0 = any free port)",
    )
    p.add_argument(
        "--scene", default="0", help="scene index 0..99 of `iarl scenarios`, or 'empty' (default: 0)"
    )
    p.add_argument(
        "--start-mode",
        default="POSCTL",
        choices=("POSCTL", "ALTCTL", "HOLD"),
        help="flight mode at start (default: POSCTL)",
    )
    p.add_argument(
        "--armed",
        action="store_true",
        help="start armed and hovering at the flight height, as after the pilot's take-off (default: disarmed on the ground)",
    )
    p.add_argument(
        "--pilot",
        choices=("script", "rule", "fly", "none"),
        default="script",
        help="when the safety pilot takes over: at --takeover windows, by the simulated pilot rule, never; or fly: "
        "the pilot flies the whole time with --pilot-stick, never handing over (a session for `iarl actor "
        "--record`; pass --armed) (default: script)",
    )
    p.add_argument(
        "--takeover",
        type=_window,
        action="append",
        default=[],
        metavar="AT:DURATION",
        help="take over AT seconds after the first OFFBOARD for DURATION seconds; repeatable",
    )
    p.add_argument(
        "--pilot-mode",
        default="ALTCTL",
        choices=("ALTCTL", "POSCTL", "STABILIZED", "MANUAL"),
        help="the mode the pilot switches to (default: ALTCTL, whose sticks command tilt)",
    )
    p.add_argument(
        "--pilot-stick",
        default="ref",
        help="the pilot's sticks: 'ref' (the reference policy's a_ref; needs a scene) or a fixed PITCH,ROLL in [-1, 1]",
    )
    p.add_argument(
        "--handback",
        choices=("mode", "channel"),
        default="mode",
        help="hand back by switching to OFFBOARD, or by pulsing --handback-channel (default: mode)",
    )
    p.add_argument(
        "--handback-channel",
        type=int,
        default=0,
        help="RC channel of the hand-back switch (with --handback channel)",
    )
    p.add_argument("--depth-hz", type=float, default=10.0, help="depth images per second (default: 10)")
    p.add_argument(
        "--depth-pause",
        type=_window,
        action="append",
        default=[],
        metavar="AT:DURATION",
        help="stop publishing depth AT seconds after the first OFFBOARD for DURATION seconds (a camera fault); repeatable",
    )
    p.add_argument(
        "--wind",
        type=_pair,
        default=(0.0, 0.0),
        metavar="EAST,NORTH",
        help="steady acceleration on the vehicle, m/s^2 (default: 0,0)",
    )
    p.add_argument(
        "--offboard-loss",
        type=float,
        default=1.0,
        help="COM_OF_LOSS_T: seconds without setpoints before OFFBOARD falls back to HOLD (default: 1)",
    )
    p.add_argument("--heartbeat-hz", type=float, default=1.0, help="HEARTBEAT rate (default: 1, as PX4)")
    p.add_argument(
        "--handover-after",
        type=float,
        metavar="S",
        help="the pilot hands the vehicle over (--handback's way) S seconds after it is armed and in the air, "
        "again every 3 s until the actor flies it (default: never; the actor flies only after a hand-back)",
    )
    p.add_argument(
        "--land-at",
        type=float,
        action="append",
        default=[],
        metavar="T",
        help="T seconds after the start the pilot takes over, lands and stays armed; repeatable",
    )
    p.add_argument(
        "--handback-at",
        type=float,
        action="append",
        default=[],
        metavar="T",
        help="T seconds after the start the pilot works the hand-back input once more (--handback's way); repeatable",
    )
    p.add_argument(
        "--blackout",
        type=_window,
        action="append",
        default=[],
        metavar="AT:DURATION",
        help="the MAVLink link goes silent both ways AT seconds after the first OFFBOARD for DURATION seconds; repeatable",
    )
    p.add_argument(
        "--blackout-from-vehicle",
        type=_window,
        action="append",
        default=[],
        metavar="AT:DURATION",
        help="only the vehicle's messages are lost (what the actor sends still arrives) AT seconds after the first "
        "OFFBOARD for DURATION seconds; repeatable",
    )
    p.add_argument(
        "--rc-hz",
        type=float,
        default=10.0,
        help="RC_CHANNELS per second until SET_MESSAGE_INTERVAL asks otherwise (default: 10, as PX4)",
    )
    p.add_argument(
        "--fixed-rates",
        action="store_true",
        help="acknowledge SET_MESSAGE_INTERVAL but keep the rates (a PX4 whose link has no room for more)",
    )
    p.add_argument(
        "--ranges",
        default="left,front,right",
        help="the range sensors fitted, of left,front,right (DISTANCE_SENSOR orientations 270, 0, 90); 'none' for none (default: all three)",
    )
    p.add_argument(
        "--hide-param",
        action="append",
        default=[],
        metavar="NAME",
        help="never answer a read of this parameter (it times out, as over a bad link); repeatable",
    )
    p.add_argument(
        "--arm-on-ground",
        action="store_true",
        help="an arm command leaves the vehicle armed and idle on the ground, as PX4 before a take-off (default: "
        "arming puts it in a hover at the flight height at once)",
    )
    p.add_argument(
        "--max-tilt",
        type=float,
        default=0.35,
        help="the vehicle's own tilt limit in radians (default: 0.35), above the actor's clamp so a violation would show",
    )
    p.add_argument(
        "--record", help="write every setpoint, mode change, command and stick input here as JSON lines"
    )
    p.add_argument(
        "--duration", type=float, default=0.0, help="stop after this many seconds (0 = until stopped)"
    )
    p.add_argument("--no-zenoh", action="store_true", help="do not publish depth (MAVLink only)")
    add_standard_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, f"sitl[{args.actor}]")
    return run_service("sitl", lambda stop: _run(args, stop))


def _scene(args: argparse.Namespace, sim):
    import numpy as np

    from iarl.config import ScenarioConfig
    from iarl.sim import scenarios as scen

    if args.scene == "empty":
        z = np.zeros(0)
        return None, scen.Obstacles(np.zeros(0, np.int64), z, z, z, z, z, z, z)
    try:
        index = int(args.scene)
    except ValueError:
        index = -1
    scenes = scen.generate()
    if not 0 <= index < len(scenes):
        raise ServiceError(f"--scene {args.scene!r}: use an index 0..{len(scenes) - 1} or 'empty'")
    return scenes[index], scenes[index].geometry(ScenarioConfig(), sim)


def _stick_source(args: argparse.Namespace, scene, sim):
    """The pilot's stick deflection as a function of the true state."""
    import numpy as np

    if args.pilot_stick != "ref":
        try:
            fixed = tuple(float(x) for x in args.pilot_stick.split(","))
        except ValueError:
            fixed = ()
        if len(fixed) != 2 or max(abs(v) for v in fixed) > 1.0:
            raise ServiceError(f"--pilot-stick {args.pilot_stick!r}: use 'ref' or PITCH,ROLL in [-1, 1]")
        return lambda _s: fixed
    if scene is None:
        raise ServiceError(
            "--pilot-stick ref needs a scene: pass --scene N or fixed sticks --pilot-stick P,R"
        )
    from iarl.expert.expert import Expert
    from iarl.sim.env import Privileged

    expert = Expert(sim=sim, mode="never")
    expert.reset(scene.index)
    step = [0]

    def sticks(state):
        step[0] += 1
        return tuple(np.clip(expert.reference_action(Privileged(scene.index, step[0], state)), -1.0, 1.0))

    return sticks


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    try:
        import pymavlink  # noqa: F401
    except ImportError:
        raise ServiceError(
            "iarl sitl needs pymavlink: pip install -c constraints.txt -e '.[drone]'"
        ) from None
    from iarl.config import SimConfig
    from iarl.expert.pilot import SafetyPilot
    from iarl.mavlink import depth as depth_msg
    from iarl.mavlink.pilot import EmulatedPilot
    from iarl.mavlink.vehicle import EmulatedVehicle
    from iarl.sim.world import World
    from iarl.wire import keys

    keys.check_name(args.actor, "actor")
    for name in ("depth_hz", "offboard_loss", "heartbeat_hz", "rc_hz"):
        if getattr(args, name) <= 0:
            raise ServiceError(f"--{name.replace('_', '-')} must be positive")
    orient = {"left": 270, "front": 0, "right": 90}
    fitted = [] if args.ranges == "none" else [x.strip() for x in args.ranges.split(",") if x.strip()]
    if any(x not in orient for x in fitted):
        raise ServiceError(f"--ranges {args.ranges!r}: a comma list of left, front, right, or 'none'")
    sim = SimConfig()
    scene, geometry = _scene(args, sim)
    sticks = _stick_source(args, scene, sim) if args.pilot != "none" else None
    world = World(sim)
    world.load(geometry)
    record = open(args.record, "a", buffering=1, encoding="utf-8") if args.record else None  # noqa: SIM115

    def on_event(event: dict) -> None:
        if event["type"] in (
            "mode",
            "collision",
            "arm",
            "disarm",
            "rejected",
            "landed",
            "blackout",
            "link_back",
            "handover",
            "interval",
        ):
            log.info("%s", {k: v for k, v in event.items() if k != "type"} | {"event": event["type"]})
        if record is not None:
            record.write(json.dumps(event) + "\n")

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(args.bind)
    except OSError as e:
        raise ServiceError(
            f"cannot bind UDP {args.bind[0]}:{args.bind[1]}: {e.strerror}; pass --bind with another port"
        ) from None
    sock.setblocking(False)
    peer = {"addr": args.target}

    t0 = time.monotonic()
    blackout = {"both": False, "from_vehicle": False}

    def in_blackout(now: float) -> bool:
        """Update both outages; True while the link is down both ways (what arrives is lost too)."""
        first = vehicle.first_offboard
        for kind, windows in (("both", args.blackout), ("from_vehicle", args.blackout_from_vehicle)):
            on = first is not None and any(w.at <= now - first < w.at + w.duration for w in windows)
            if on != blackout[kind]:
                blackout[kind] = on
                on_event({"type": "blackout" if on else "link_back", "t": now, "direction": kind})
        return blackout["both"]

    def send(data: bytes) -> None:
        if blackout["both"] or blackout["from_vehicle"]:
            return  # the radio link is down (this way at least): nothing goes out
        # nobody listening yet (ICMP port unreachable) or a full buffer: MAVLink is lossy, as a radio link is
        with contextlib.suppress(OSError):
            sock.sendto(data, peer["addr"])

    vehicle = EmulatedVehicle(
        send,
        sim=sim,
        world=world,
        start_mode=args.start_mode,
        max_tilt=args.max_tilt,
        offboard_loss_s=args.offboard_loss,
        wind=args.wind,
        heartbeat_hz=args.heartbeat_hz,
        on_event=on_event,
        now=t0,
        armed=args.armed,
        ranges=tuple(orient[x] for x in fitted),
        hidden_params=tuple(args.hide_param),
        takeoff_on_arm=not args.arm_on_ground,
        rc_hz=args.rc_hz,
        fixed_rates=args.fixed_rates,
    )
    pilot = None
    if args.pilot != "none":
        pilot = EmulatedPilot(
            vehicle,
            sticks,
            windows=tuple(args.takeover),
            rule=SafetyPilot(sim) if args.pilot == "rule" else None,
            geometry=geometry,
            pilot_mode=args.pilot_mode,
            handback=args.handback,
            handback_channel=args.handback_channel,
            on_event=on_event,
            handover_after=args.handover_after,
            land_at=tuple(args.land_at),
            handback_at=tuple(args.handback_at),
            t0=t0,
            flies=args.pilot == "fly",
        )
    handback_asked = threading.Event()
    if pilot is not None:
        # a test's trigger: the pilot works the hand-back input once (the handler only sets the event)
        signal.signal(signal.SIGUSR1, lambda _sig, _frame: handback_asked.set())
    session = publisher = None
    if not args.no_zenoh:
        session = open_zenoh(args)
        publisher = session.declare_publisher(depth_msg.depth_key(args.run, args.actor))
    log.info(
        "emulating a PX4 vehicle on udp %s:%d -> %s:%d, scene %s, pilot %s",
        *sock.getsockname(),
        *args.target,
        args.scene,
        args.pilot,
    )
    next_pilot = next_depth = next_state = t0
    frame = 0
    paused = False
    try:
        while not stop.is_set():
            now = time.monotonic()
            if args.duration and now - t0 > args.duration:
                break
            for _ in range(256):  # bounded: a flood cannot starve the physics
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ICMP errors of earlier sends surface here
                    break
                if in_blackout(now):
                    continue  # the link is down: what was sent is lost
                peer["addr"] = addr  # answer wherever MAVSDK writes from, as PX4 does
                vehicle.receive(data, now)
            in_blackout(now)
            vehicle.tick(now)
            if pilot is not None and handback_asked.is_set():
                handback_asked.clear()
                pilot.work_handback()
            if pilot is not None and now >= next_pilot:
                next_pilot = max(next_pilot + sim.dt, now)
                pilot.update(now)
            if publisher is not None and now >= next_depth:
                next_depth = max(next_depth + 1.0 / args.depth_hz, now)
                first = vehicle.first_offboard
                pause = first is not None and any(
                    w.at <= now - first < w.at + w.duration for w in args.depth_pause
                )
                if pause != paused:
                    paused = pause
                    on_event({"type": "depth_pause" if pause else "depth_resume", "t": now})
                if not pause:
                    frame += 1
                    publisher.put(depth_msg.encode_depth(time.time(), frame, world.depth(vehicle.state)))
            if now >= next_state:
                next_state = max(next_state + 0.5, now)
                n, e, d, *_ = vehicle.ned()
                on_event(
                    {
                        "type": "state",
                        "t": now,
                        "mode": vehicle.mode,
                        "armed": vehicle.armed,
                        "ned": [n, e, d],
                    }
                )
            wait = min(vehicle.next_due(), next_pilot, next_depth) - time.monotonic()
            select.select([sock], [], [], min(max(wait, 0.0), 0.05))
    finally:
        sock.close()
        if publisher is not None:
            publisher.undeclare()
        if session is not None:
            session.close()
        world.close()
        if record is not None:
            record.close()
    log.info("stopped (received %s)", dict(sorted(vehicle.counts.items())))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(build_parser().parse_args()))
