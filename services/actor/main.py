"""`iarl actor`: fly simulated drones over the training scenes with the current policy; the expert may take
over at any step (paper Algorithm 1). Publishes self-contained trajectory chunks on `iarl/<run>/traj/<drone>`.

`--envs K` flies K drones in lockstep (services/actor/fleet.py): one batched policy forward and one expert query a
step for all of them, each drone with its own episode, grant and chunk stream (`<actor>-0` .. `<actor>-<K-1>`;
a single drone is named `<actor>`).

Weights: fetched from the learner's `weights/latest` queryable at start (a late joiner does not wait for the
next broadcast) and picked up from the broadcast between episodes. The expert: asked every step on
`iarl/<run>/expert/<actor>` with a deadline; if it does not answer the drone holds (the simulation does not
advance) and, past `--expert-wait`, the actor stops with an error: it never flies unsupervised in the modes
that need an expert.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
import zlib

from iarl import algorithms
from iarl.config import SEQ_MODES
from iarl.wire.keys import MAX_DRONES, drone_count
from services.actor.credit import CreditClient
from services.actor.shared import actor_metrics
from services.common import (
    ServiceError,
    add_pair_key_flag,
    add_sim_flag,
    add_standard_args,
    check_name,
    fetch_weights,
    limit_threads,
    open_zenoh,
    pair_key_from_flag,
    run_service,
    setup_logging,
    sim_from_flags,
    start_metrics,
    weights_client,
)

log = logging.getLogger("actor")


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl actor", description=__doc__)
    p.add_argument("--actor", required=True, help="this actor's name (also its expert's key)")
    p.add_argument(
        "--algo",
        choices=algorithms.NAMES,
        default="iarl",
        help="algorithm being trained (decides whether an expert is asked)",
    )
    p.add_argument(
        "--seq-mode",
        choices=SEQ_MODES,
        default="chunk",
        help="must match the learner's (default: chunk)",
    )
    p.add_argument(
        "--backend",
        choices=("sim", "mavsdk"),
        default="sim",
        help="drone backend: the PyBullet simulation, or a PX4 drone (or `iarl sitl`) through MAVSDK, whose "
        "safety pilot is the expert (default: sim)",
    )
    p.add_argument(
        "--envs",
        type=drone_count,
        default=1,
        metavar="K",
        help="simulated drones this actor flies, with one batched policy forward and one expert query a step for "
        f"all of them; each is its own episode, grant and chunk stream, named <actor>-0..<actor>-<K-1> when K > 1 "
        f"(1..{MAX_DRONES}; default: 1, named <actor>)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for scene choice and exploration noise")
    p.add_argument(
        "--expert-timeout",
        type=float,
        default=1.0,
        help="deadline of one expert query in seconds (default: 1)",
    )
    p.add_argument(
        "--expert-wait",
        type=float,
        default=30.0,
        help="seconds to hold for an absent expert before failing (default: 30)",
    )
    add_pair_key_flag(p, "actor")
    p.add_argument(
        "--weights-wait",
        type=float,
        default=120.0,
        help="seconds to wait for the learner's weights at start (default: 120)",
    )
    p.add_argument(
        "--learner-key",
        metavar="PATH",
        default=os.environ.get("IARL_LEARNER_KEY") or None,
        help="the learner's Ed25519 public key (PEM): load only weights it signed (iarl up writes "
        "<run-dir>/secrets/learner.pub; env IARL_LEARNER_KEY; without it weights are loaded unsigned)",
    )
    p.add_argument(
        "--keep-collided",
        action="store_true",
        help="publish IARL episodes that ended in a collision (the paper dropped them; default: drop)",
    )
    p.add_argument(
        "--max-episodes", type=int, default=0, help="stop after this many episodes (0 = run until stopped)"
    )
    from services.actor import mavsdk_flags  # its flags only; mavsdk itself is imported when it flies

    mavsdk_flags.build_parser(p)
    add_standard_args(p)
    add_sim_flag(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, f"actor[{args.actor}]")
    if args.envs > 1 and (args.backend != "sim" or args.seq_mode != "chunk"):
        print(
            f"iarl actor: error: --envs {args.envs} needs --backend sim and --seq-mode chunk (a real drone is "
            "one vehicle; window mode flies one drone per actor)",
            file=sys.stderr,
        )
        return 2
    if args.backend == "mavsdk":
        from services.actor import mavsdk_backend

        # a drone's actor must end within a second of SIGINT: no interpreter teardown after its own clean-up
        mavsdk_backend.exit_now(run_service("actor", lambda stop: mavsdk_backend.run_actor(args, stop)))
    return run_service("actor", lambda stop: _run(args, stop))


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    limit_threads(1)
    import numpy as np

    from iarl import metrics
    from iarl.config import AlgoConfig, ModelConfig
    from iarl.policy.model import BatchPolicyRunner
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv
    from iarl.trajectory import ChunkLimits
    from iarl.wire import codec, keys
    from iarl.wire.expert_client import ExpertAbsent, RemoteExpert
    from iarl.wire.keys import drone_names
    from iarl.wire.session import declare_alive, declare_publisher
    from services.actor.fleet import Drone, Fleet

    check_name(args.actor, "actor")
    pair_key = pair_key_from_flag(args)
    check_name(args.run, "run")
    start_metrics(args.metrics_port, args.metrics_host)
    m = actor_metrics(args.actor) | {
        "collisions": metrics.counter(
            "iarl_actor_collisions_total", "episodes ended by a collision", ["actor"]
        ).labels(actor=args.actor),
        "dropped_collided": metrics.counter(
            "iarl_actor_chunks_dropped_collided_total",
            "chunks of collided IARL episodes not published",
            ["actor"],
        ).labels(actor=args.actor),
        "expert_timeouts": metrics.counter(
            "iarl_actor_expert_timeouts_total", "expert queries unanswered by their deadline", ["actor"]
        ).labels(actor=args.actor),
        "expert_latency": metrics.histogram(
            "iarl_actor_expert_latency_seconds", "expert query round trip", ["actor"]
        ).labels(actor=args.actor),
        "expert_rejects": metrics.Rejections("expert_reply", log),
    }
    m |= {
        "granted": metrics.counter(
            "iarl_actor_frames_granted_total", "frames the learner granted (flow control)", ["actor"]
        ).labels(actor=args.actor),
        "credit_wait": metrics.counter(
            "iarl_actor_credit_wait_seconds_total", "seconds spent waiting for a grant", ["actor"]
        ).labels(actor=args.actor),
        "grant_timeouts": metrics.counter(
            "iarl_actor_grant_timeouts_total", "grant requests the learner did not answer in time", ["actor"]
        ).labels(actor=args.actor),
        "dropped_collided_frames": metrics.counter(
            "iarl_actor_frames_dropped_collided_total",
            "frames of collided IARL episodes not published",
            ["actor"],
        ).labels(actor=args.actor),
        "grant_rejects": metrics.Rejections("grant", log),
    }
    algo_cfg = AlgoConfig(seq_mode=args.seq_mode)
    sim_cfg = sim_from_flags(args.sim)
    limits = ChunkLimits.from_config(sim_cfg)  # the run's world bounds every value a chunk may hold
    runner = BatchPolicyRunner(args.envs, ModelConfig())
    shapes = {k: v.shape for k, v in runner.export_weights().items()}
    scenes = scen.split(scen.generate())[0]

    session = open_zenoh(args)
    token = declare_alive(session, args.run, "actor", args.actor)
    watcher = weights_client(session, args.run, shapes, m["rejects"], stop, learner_key=args.learner_key)
    names = drone_names(args.actor, args.envs)
    # blocks rather than drops; one chunk stream and one episode record per drone
    traj_pubs = {n: declare_publisher(session, keys.traj(args.run, n)) for n in names}
    # how each episode ended, kept or dropped: the learner's training-safety record (episodes.jsonl)
    episode_pubs = {n: declare_publisher(session, keys.episode(args.run, n)) for n in names}
    from iarl.wire.telemetry import TelemetryTap

    # Sequence numbers and episode ids start from the wall clock (ms) so a restarted actor never reuses one;
    # each drone's stream starts 10^9 further on, so the drones' ids never meet either.
    first_id = int(time.time() * 1000) * 1000
    drones: list[Drone] = []
    for slot, name in enumerate(names):
        env = NavigationEnv(cfg=sim_cfg, scenes=scenes)
        drones.append(
            Drone(
                slot=slot,
                name=name,
                env=env,
                rng=np.random.default_rng([args.seed, zlib.crc32(name.encode())]),
                credit=CreditClient(session, args.run, name, stop, m),
                # the pilot console's view: at most 10 Hz, dropped under congestion, so it never slows the flight
                telemetry=TelemetryTap(session, args.run, name, env),
                seq=first_id + slot * 10**9,
                episode_id=first_id + slot * 10**9,
            )
        )
    expert = (
        RemoteExpert(
            session, args.run, args.actor, args.expert_timeout, args.expert_wait, stop, m, pair_key=pair_key
        )
        if algorithms.spec(args.algo).needs_expert
        else None
    )
    # SL's and DAgger's pi_theta is the regressor's mean (iarl.algorithms, learns_sigma)
    flies_mean = algorithms.spec(args.algo).policy_mode == "mean"
    # IARL drops collided episodes (the paper's ~5%), so its chunks wait for the episode's end; the others
    # publish each chunk as soon as it is cut, so what the learner granted reaches it before the actor asks
    # for more.
    hold_episodes = (
        algorithms.spec(args.algo).drops_collided
        and not args.keep_collided
        and algo_cfg.drop_collided_iarl_episodes
    )

    def publish(name: str, chunk) -> None:
        traj_pubs[name].put(codec.encode_chunk(chunk, limits))
        m["chunks"].inc()

    def episode_ended(d: Drone, stats, interrupted: bool) -> None:
        m["episodes"].inc()
        m["interventions"].inc(stats.interventions)
        if stats.collision:
            m["collisions"].inc()
        # an episode cut short by the stop did not end: it stays out of the learner's record
        if interrupted and not stats.collision:
            return
        episode_pubs[d.name].put(
            codec.encode_episode(
                codec.EpisodeEnd(
                    actor=d.name,
                    episode=d.recorder.episode,
                    version=d.recorder.version,
                    scenario=d.scenario,
                    steps=stats.steps,
                    interventions=stats.interventions,
                    collision=stats.collision,
                    success=stats.success,
                    kept=not (stats.collision and hold_episodes),
                    reward=stats.reward,
                )
            )
        )
        log.debug(
            "%s episode %d: %d steps, IR %.2f, collision %s",
            d.name,
            d.recorder.episode,
            stats.steps,
            stats.intervention_rate,
            stats.collision,
        )

    try:
        fetch_start = time.monotonic()
        w = fetch_weights(watcher, args.weights_wait)
        if w is None:
            return 0
        runner.load_weights(w.tensors)
        state = {"version": w.version}
        m["version"].set(w.version)
        log.info(
            "flying %d drone(s) with weights version %d (fetched in %.2fs)",
            args.envs,
            w.version,
            time.monotonic() - fetch_start,
        )

        def use_weights(version: int) -> int:
            """Load weights of at least `version` (the broadcast, or weights/latest if it is late); the version
            loaded (the one held when stopped)."""
            deadline = time.monotonic() + 2.0
            while state["version"] < version and not stop.is_set():
                nw = watcher.take_newer(state["version"])
                if nw is None and time.monotonic() > deadline:
                    nw = fetch_weights(watcher, args.weights_wait)
                    deadline = time.monotonic() + 2.0
                if nw is None:
                    stop.wait(0.01)
                    continue
                if nw.version > state["version"]:
                    runner.load_weights(nw.tensors)
                    state["version"] = nw.version
                    m["version"].set(nw.version)
            return state["version"]

        fleet = Fleet(
            drones,
            runner,
            expert,
            scenes,
            version=w.version,
            use_weights=use_weights,
            publish=publish,
            episode_ended=episode_ended,
            hold_episodes=hold_episodes,
            flies_mean=flies_mean,
            stop=stop,
            m=m,
            max_episodes=args.max_episodes,
        )
        try:
            fleet.run()
        except ExpertAbsent as e:
            raise ServiceError(str(e)) from None
    finally:
        for pub in (*traj_pubs.values(), *episode_pubs.values()):
            pub.undeclare()
        for d in drones:
            d.telemetry.close()
            d.env.close()
        watcher.close()
        token.undeclare()
        session.close()
    log.info("stopped")
    return 0
