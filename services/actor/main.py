"""`iarl actor`: fly a simulated drone over the training scenes with the current policy; its expert may take
over at any step (paper Algorithm 1). Publishes self-contained trajectory chunks on `iarl/<run>/traj/<actor>`.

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
import threading
import time
import zlib

from iarl import algorithms
from services.actor.credit import CreditClient
from services.actor.shared import actor_metrics
from services.common import (
    ServiceError,
    add_sim_flag,
    add_standard_args,
    check_name,
    fetch_weights,
    limit_threads,
    open_zenoh,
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
        choices=("chunk", "window"),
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
    if args.backend == "mavsdk":
        from services.actor import mavsdk_backend

        # a drone's actor must end within a second of SIGINT: no interpreter teardown after its own clean-up
        mavsdk_backend.exit_now(run_service("actor", lambda stop: mavsdk_backend.run_actor(args, stop)))
    return run_service("actor", lambda stop: _run(args, stop))


class ExpertAbsent(ServiceError):
    pass


class RemoteExpert:
    """The ExpertFn of `iarl.rollout` backed by the expert service over Zenoh."""

    def __init__(
        self, session, run: str, actor: str, timeout_s: float, wait_s: float, stop: threading.Event, m
    ) -> None:
        from iarl.wire import keys

        self.session, self.actor, self.key = session, actor, keys.expert(run, actor)
        self.timeout_s, self.wait_s, self.stop, self.m = timeout_s, wait_s, stop, m
        self.query_id = 0

    def __call__(self, priv):
        import numpy as np

        from iarl.expert.expert import Decision
        from iarl.wire import codec
        from iarl.wire.session import query

        s = priv.state
        started = time.monotonic()
        while not self.stop.is_set():
            self.query_id += 1
            req = codec.ExpertQuery(
                self.actor,
                self.query_id,
                priv.scenario,
                priv.step,
                np.array([s.x, s.y, s.z]),
                np.array([s.vx, s.vy, s.vz]),
                np.array([s.roll, s.pitch, s.yaw]),
            )
            t0 = time.perf_counter()
            data = query(
                self.session, self.key, timeout_s=self.timeout_s, payload=codec.encode_expert_query(req)
            )
            if data is not None:
                try:
                    rep = codec.decode_expert_reply(data, query_id=self.query_id)
                    self.m["expert_latency"].observe(time.perf_counter() - t0)
                    return Decision(rep.g, rep.a_ref, rep.p)
                except codec.WireError as e:
                    self.m["expert_rejects"].reject(e.reason, e.detail)
            self.m["expert_timeouts"].inc()
            waited = time.monotonic() - started
            if waited > self.wait_s:
                raise ExpertAbsent(
                    f"the expert on {self.key} has not answered for {waited:.0f}s: start `iarl expert serve --actor {self.actor}`; not flying unsupervised"
                )
            log.warning("expert not answering on %s: holding (%.0fs of %.0fs)", self.key, waited, self.wait_s)
        raise InterruptedError


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    limit_threads(1)
    import numpy as np

    from iarl import metrics
    from iarl.config import AlgoConfig, ModelConfig
    from iarl.policy.model import PolicyRunner
    from iarl.rollout import ChunkRecorder, run_episode
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv
    from iarl.wire import codec, keys
    from iarl.wire.session import declare_alive, declare_publisher

    check_name(args.actor, "actor")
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
        "fps": metrics.gauge(
            "iarl_actor_frames_per_second", "frames per second over the last episode", ["actor"]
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
    runner = PolicyRunner(ModelConfig(), args.seq_mode)
    shapes = {k: v.shape for k, v in runner.export_weights().items()}
    scenes = scen.split(scen.generate())[0]
    env = NavigationEnv(cfg=sim_from_flags(args.sim), scenes=scenes)
    rng = np.random.default_rng([args.seed, zlib.crc32(args.actor.encode())])

    session = open_zenoh(args)
    token = declare_alive(session, args.run, "actor", args.actor)
    watcher = weights_client(session, args.run, shapes, m["rejects"], stop, learner_key=args.learner_key)
    publisher = declare_publisher(session, keys.traj(args.run, args.actor))  # blocks rather than drops
    # how each episode ended, kept or dropped: the learner's training-safety record (episodes.jsonl)
    episode_pub = declare_publisher(session, keys.episode(args.run, args.actor))
    from iarl.wire.telemetry import TelemetryTap

    # the pilot console's view: at most 10 Hz, dropped under congestion, so it never slows the flight
    telemetry = TelemetryTap(session, args.run, args.actor, env)
    expert = (
        RemoteExpert(session, args.run, args.actor, args.expert_timeout, args.expert_wait, stop, m)
        if algorithms.spec(args.algo).needs_expert
        else None
    )
    credit = CreditClient(session, args.run, args.actor, stop, m)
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

    def publish(chunk) -> None:
        publisher.put(codec.encode_chunk(chunk))
        m["chunks"].inc()

    # Sequence numbers and episode ids start from the wall clock (ms) so a restarted actor never reuses one.
    seq = episode_id = int(time.time() * 1000) * 1000
    try:
        fetch_start = time.monotonic()
        w = fetch_weights(watcher, args.weights_wait)
        if w is None:
            return 0
        runner.load_weights(w.tensors)
        state = {"version": w.version}
        m["version"].set(w.version)
        log.info(
            "flying with weights version %d (fetched in %.2fs)", w.version, time.monotonic() - fetch_start
        )

        def use_weights(version: int) -> None:
            """Load weights of at least `version` (the broadcast, or weights/latest if it is late)."""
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

        episodes = 0
        while not stop.is_set() and (args.max_episodes == 0 or episodes < args.max_episodes):
            held: list = []
            recorder = ChunkRecorder(
                args.actor,
                episode_id,
                state["version"],
                -1,
                held.append if hold_episodes else publish,
                seq_start=seq,
            )

            def before_step(obs, recorder=recorder) -> None:
                if credit.remaining <= 0:
                    recorder.cut(obs)  # what was flown under the spent grant goes out before we ask
                    version = credit.acquire()
                    if version is None:
                        raise InterruptedError
                    if version > state["version"]:
                        use_weights(version)
                        recorder.version = state["version"]
                credit.spend()
                m["frames"].inc()

            scene = scenes[int(rng.integers(len(scenes)))]
            recorder.scenario = scene.index
            t0 = time.perf_counter()
            try:
                stats = run_episode(
                    env,
                    runner,
                    expert,
                    rng,
                    scene=scene,
                    deterministic=flies_mean,
                    recorder=recorder,
                    should_stop=stop.is_set,
                    before_step=before_step,
                    on_transition=telemetry.hook(recorder),
                )
            except InterruptedError:
                break
            seq += recorder.chunks
            episode_id += 1
            episodes += 1
            m["episodes"].inc()
            m["interventions"].inc(stats.interventions)
            m["fps"].set(stats.steps / max(time.perf_counter() - t0, 1e-9))
            if stats.collision:
                m["collisions"].inc()
            kept = not (stats.collision and hold_episodes)
            # an episode cut short by the stop did not end: it stays out of the learner's record
            if stats.collision or not stop.is_set():
                episode_pub.put(
                    codec.encode_episode(
                        codec.EpisodeEnd(
                            actor=args.actor,
                            episode=recorder.episode,
                            version=recorder.version,
                            scenario=scene.index,
                            steps=stats.steps,
                            interventions=stats.interventions,
                            collision=stats.collision,
                            success=stats.success,
                            kept=kept,
                            reward=stats.reward,
                        )
                    )
                )
            if not kept:
                m["dropped_collided"].inc(len(held))
                m["dropped_collided_frames"].inc(sum(len(c) for c in held))
                continue
            for chunk in held:
                publish(chunk)
            log.debug(
                "episode %d: %d steps, IR %.2f, collision %s",
                episode_id,
                stats.steps,
                stats.intervention_rate,
                stats.collision,
            )
    finally:
        publisher.undeclare()
        episode_pub.undeclare()
        telemetry.close()
        watcher.close()
        token.undeclare()
        session.close()
        env.close()
    log.info("stopped")
    return 0
