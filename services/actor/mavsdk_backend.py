"""`iarl actor --backend mavsdk`: the real-drone actor's set-up (docs/architecture.md, "Real drones").

    python -m services.actor.mavsdk_backend --actor drone0 --system-address udpin://0.0.0.0:14540 --run myrun

What it does and its flags: services/actor/mavsdk_flags.py (its --help). The parts, by job: the flags
(`mavsdk_flags`), the vehicle's MAVSDK connection (`mavsdk_vehicle`) and telemetry (`mavsdk_telemetry`),
Zenoh and the spool (`mavsdk_uplink`), the policy's episodes (`mavsdk_episodes`), the gate and watchers
(`mavsdk_safety`) and the state machine that flies (`mavsdk_machine`). This module checks the flags, takes the
vehicle connection for this actor alone, loads the weights, connects, reads the vehicle's RC map, and hands
all of it to the state machine; on the way out it ends the flight safely and waits a moment for the last acks.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import NoReturn

from services.actor.mavsdk_flags import build_parser
from services.actor.mavsdk_vehicle import Interrupted, PortLock
from services.common import (
    ServiceError,
    check_name,
    limit_threads,
    open_zenoh,
    run_service,
    setup_logging,
    start_metrics,
)

log = logging.getLogger("actor")

__all__ = ["build_parser", "exit_now", "main", "run_actor"]


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, f"actor[{args.actor}]")
    return run_service("actor", lambda stop: run_actor(args, stop))


def exit_now(code: int) -> NoReturn:
    """End the process without the interpreter's teardown. By then the actor has ended its flight, closed
    MAVSDK and Zenoh and written its spool; what is left is the final garbage collection of torch's and numpy's
    objects, which took 20-30 s after SIGINT on a loaded 2-core machine (faulthandler: "Garbage-collecting", no
    Python frame) and broke "stopped within a second of SIGINT"."""
    logging.shutdown()  # the log lines are out before the process is
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def run_actor(args: argparse.Namespace, stop: threading.Event) -> int:
    """The body of the service (what `iarl actor --backend mavsdk` runs under run_service). Every wait in it is
    bounded by `stop` and a deadline."""
    check_name(args.actor, "actor")  # a bad name is one line, not a traceback
    # the vehicle connection is this actor's alone: checked before anything is loaded or connected
    port_lock = PortLock(args.system_address)
    try:
        return _run(args, stop)
    except Interrupted:
        log.info("stopped while waiting")
        return 0
    finally:
        port_lock.release()


def check_limits(args: argparse.Namespace) -> None:
    """The flags' values that argparse cannot check alone."""
    if args.max_tilt > 0.35:
        raise ServiceError("--max-tilt above 0.35 rad (20 degrees) is not a safe limit for this policy")
    if not 0.0 <= args.thrust_range[0] < args.thrust_range[1] <= 1.0:
        raise ServiceError("--thrust-range must be MIN,MAX with 0 <= MIN < MAX <= 1")
    if args.handback_channel < 0 or args.handback_channel > 18:
        raise ServiceError("--handback-channel must be an RC channel 1..18 (0 = the mode switch)")
    if not args.alt_band[0] < args.alt_band[1]:
        raise ServiceError("--alt-band must be MIN,MAX metres with MIN < MAX")
    if getattr(args, "record", False) and args.arm:
        raise ServiceError("--record never takes the vehicle: the pilot arms and flies (drop --arm)")


def mavsdk_metrics(actor: str) -> dict:
    """Every actor's metrics, and the MAVSDK actor's own: the spool, holds by reason, the depth image's age."""
    from iarl import metrics
    from services.actor.shared import actor_metrics

    lab = {"actor": actor}

    def counter(name: str, doc: str, labels: tuple = ()):
        return metrics.counter(name, doc, ["actor", *labels])

    return actor_metrics(actor) | {
        "resent": counter("iarl_actor_chunks_resent_total", "spooled chunks sent again").labels(**lab),
        "acked": counter("iarl_actor_chunks_acked_total", "spooled chunks acknowledged and deleted").labels(
            **lab
        ),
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


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    limit_threads(1)
    from iarl.config import ModelConfig, SimConfig
    from iarl.policy.model import PolicyRunner
    from services.actor.mavsdk_episodes import Episodes
    from services.actor.mavsdk_machine import MavsdkActor
    from services.actor.mavsdk_safety import TakeoverGuard
    from services.actor.mavsdk_uplink import Uplink
    from services.actor.mavsdk_vehicle import Vehicle
    from services.actor.shared import WeightsWatcher, fetch_learner_weights
    from services.actor.spool import Spool

    check_limits(args)
    sim = SimConfig()
    start_metrics(args.metrics_port)
    m = mavsdk_metrics(args.actor)
    spool_dir = Path(args.spool_dir) if args.spool_dir else Path("runs") / args.run / "spool" / args.actor
    spool = Spool(spool_dir, resend_after_s=args.resend_after, max_bytes=int(args.spool_max_mb * 1024 * 1024))
    runner = PolicyRunner(ModelConfig(), args.seq_mode)
    shapes = {k: v.shape for k, v in runner.export_weights().items()}

    session = open_zenoh(args)
    uplink = Uplink(args, session, spool, m, sim.dt)
    watcher = WeightsWatcher(
        uplink.weights_q,
        shapes,
        m["rejects"],
        stop,
        learner_key=getattr(args, "learner_key", None),
        run=args.run,
    )
    vehicle = machine = None
    try:
        uplink.send_spooled()  # what a previous run left goes out first
        w = fetch_learner_weights(
            session, args.run, runner, args.weights_wait, stop, m["rejects"], watcher=watcher
        )
        if w is None:
            return 0
        runner.load_weights(w.tensors)
        m["version"].set(w.version)
        log.info("weights version %d loaded; connecting to the vehicle on %s", w.version, args.system_address)
        vehicle = Vehicle(args, stop)
        t_params = time.monotonic()
        vehicle.ask_optional("RC_MAP_OFFB_SW")  # answered (or not) while the required ones are read
        stick, switch = vehicle.stick_map(), vehicle.mode_switch()
        if not args.handback_channel and "OFFBOARD" not in switch.slots and not switch.offboard_channel:
            raise ServiceError(
                "no hand-back input: no COM_FLTMODE1..6 slot selects Offboard and no offboard switch is mapped; "
                "assign Offboard to a mode-switch slot or pass --handback-channel"
            )
        hover = (
            args.hover_thrust
            if args.hover_thrust is not None
            else vehicle.param_float("MPC_THR_HOVER", "hover thrust", 0.5)
        )
        guard = TakeoverGuard(switch)  # the state machine makes it wake its loop on a take-over
        vehicle.tel.on_rc_hook = guard.on_rc
        log.info(
            "vehicle found (parameters read in %.1fs): RC roll ch%d, pitch ch%d; mode switch ch%d (slots %s)%s; "
            "hand-back by %s; hover thrust %.2f",
            time.monotonic() - t_params,
            stick.roll_channel,
            stick.pitch_channel,
            switch.channel,
            ",".join(mode or "-" for mode in switch.slots),
            f", offboard switch ch{switch.offboard_channel}" if switch.offboard_channel else "",
            f"channel {args.handback_channel}" if args.handback_channel else "the mode switch to OFFBOARD",
            hover,
        )
        # imported before the first flight, though only episodes use them: the first import of iarl.rollout
        # (it pulls in the expert) takes over a second, which stalled the first episode's setpoints past PX4's
        # COM_OF_LOSS_T and dropped the vehicle into its offboard-loss failsafe (after the connect wait, which
        # a signal must end quickly: fewer modules to tear down)
        import iarl.rollout  # noqa: F401
        import iarl.sim.env  # noqa: F401
        from iarl.wire.telemetry import TelemetryTap

        telemetry = TelemetryTap(session, args.run, args.actor, backend="mavsdk")  # the pilot console's view
        episodes = Episodes(
            args,
            runner,
            watcher,
            w.version,
            m,
            uplink.emit,
            telemetry=telemetry,
            on_end=uplink.report_episode,
        )
        machine = MavsdkActor(
            args,
            stop,
            vehicle=vehicle,
            uplink=uplink,
            episodes=episodes,
            m=m,
            guard=guard,
            stick=stick,
            switch=switch,
            hover=hover,
            sim=sim,
        )
        machine.fly()
    finally:
        try:
            if machine is not None:
                machine.shutdown()
        finally:
            uplink.drain_on_stop()
            if vehicle is not None:
                vehicle.close()
            uplink.close()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    exit_now(main(build_parser().parse_args()))
