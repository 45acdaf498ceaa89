"""`iarl evaluator`: the paper's Normal Test and Intervention Aided Test of each new weights version on the 10
test scenes. Results go to `iarl/<run>/eval`, to a JSON-lines file, and to Prometheus gauges.

`--every k` evaluates versions divisible by k (in order; up to 32 wait, older ones are dropped and counted) and
always the learner's final version, which it announces on its status key. The evaluator's share of the cores
is a stated choice (docs/architecture.md, "Cores"): it pauses between steps while the learner says it is
updating (`--yield-to-updates`, iarl.flow.UpdateYield), and it runs at `--nice 10`, below the actors and the
learner, so it uses the time collection leaves and never slows training; `iarl up` picks k so it tests every 10,000 frames, the
paper's cadence (one test after each 10,000-frame training iteration).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import threading
import time
from pathlib import Path

from iarl import algorithms
from iarl.board import frames_at, open_board
from iarl.config import SEQ_MODES
from iarl.flow import UpdateYield
from iarl.process import lower_priority
from iarl.report import read_jsonl
from services.common import (
    add_eval_policy_flag,
    add_sim_flag,
    add_split_flag,
    add_standard_args,
    limit_threads,
    open_zenoh,
    run_service,
    setup_logging,
    sim_from_flags,
    start_metrics,
    weights_client,
)

log = logging.getLogger("evaluator")


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl evaluator", description=__doc__)
    p.add_argument("--every", type=int, default=1, help="evaluate every k-th weights version (default: 1)")
    p.add_argument(
        "--nice",
        type=int,
        default=10,
        help="scheduling niceness added to this process: it runs below training (default: 10)",
    )
    p.add_argument(
        "--yield-to-updates",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="pause between steps while the learner updates, so the update has the cores (default: on)",
    )
    p.add_argument(
        "--max-yield",
        type=float,
        default=120.0,
        metavar="SECONDS",
        help="wait at most this long after the learner's last status said it is updating (default: 120)",
    )
    p.add_argument(
        "--out",
        default="runs/default/eval.jsonl",
        help="JSON-lines file results are appended to (default: runs/default/eval.jsonl)",
    )
    p.add_argument(
        "--gate", help="G's XGBoost JSON model for the Intervention Aided Test (default: the cached default)"
    )
    p.add_argument(
        "--seq-mode",
        choices=SEQ_MODES,
        default="chunk",
        help="must match the learner's (default: chunk)",
    )
    p.add_argument(
        "--scenes", type=int, default=10, help="how many of the split's 10 scenes to fly (default: 10)"
    )
    add_split_flag(p)
    p.add_argument(
        "--max-evals", type=int, default=0, help="stop after this many evaluations (0 = run until stopped)"
    )
    p.add_argument(
        "--weights-wait",
        type=float,
        default=120.0,
        help="seconds to wait for the learner's first weights (default: 120)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the Bernoulli draws of G and of the policy's samples"
    )
    p.add_argument(
        "--learner-key",
        metavar="PATH",
        default=os.environ.get("IARL_LEARNER_KEY") or None,
        help="the learner's Ed25519 public key (PEM): evaluate only weights it signed (env IARL_LEARNER_KEY; "
        "without it weights are loaded unsigned)",
    )
    add_eval_policy_flag(p, "the tests")
    p.add_argument(
        "--algo",
        choices=algorithms.NAMES,
        default="iarl",
        help="the algorithm being trained, for --eval-policy auto (default: iarl)",
    )
    add_standard_args(p)
    add_sim_flag(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, "evaluator")
    return run_service("evaluator", lambda stop: _run(args, stop))


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    limit_threads(1)
    if args.nice and not lower_priority(args.nice):
        log.warning(
            "nice %+d holds within this process's session only: under scheduler autogroups the evaluator "
            "still shares the cores equally with training (start it in its own session, as `iarl up` does)",
            args.nice,
        )
    from iarl import metrics
    from iarl.config import ModelConfig
    from iarl.evaluation import evaluate
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.policy.model import PolicyRunner
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv
    from iarl.wire import codec, keys
    from iarl.wire.session import declare_alive, declare_publisher

    start_metrics(args.metrics_port, args.metrics_host)
    gauges = {
        name: metrics.gauge(f"iarl_eval_{name}", doc)
        for name, doc in (
            ("version", "weights version of the latest evaluation"),
            ("r_nt", "mean Normal Test return R_NT over the test scenes"),
            ("r_iat", "mean Intervention Aided Test return R_IAT over the test scenes"),
            ("intervention_ratio", "mean intervention rate IR in the Intervention Aided Test"),
            ("collision_ratio", "fraction of test scenes ending in a collision in the Normal Test"),
            ("success_ratio", "fraction of test scenes reaching the goal in the Normal Test"),
            ("duration_seconds", "seconds the latest evaluation took"),
        )
    }
    evals_total = metrics.counter("iarl_eval_evaluations_total", "evaluations completed")
    skipped = metrics.counter(
        "iarl_eval_versions_skipped_total", "versions superseded before they could be evaluated"
    )
    rejects = metrics.Rejections("weights", log)

    gate = GateModel(args.gate) if args.gate else GateModel(ensure_default_gate(log=log.info))
    expert = Expert(gate=gate, mode="gated", seed=args.seed)
    runner = PolicyRunner(ModelConfig(), args.seq_mode)
    shapes = {k: v.shape for k, v in runner.export_weights().items()}
    test_scenes = scen.subset(scen.generate(), args.split)[: args.scenes]
    env = NavigationEnv(cfg=sim_from_flags(args.sim), scenes=test_scenes)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    board = open_board(out.parent, "evaluator")

    session = open_zenoh(args)
    token = declare_alive(session, args.run, "evaluator", "evaluator")
    final = {"version": -1}
    turns = UpdateYield(args.max_yield)
    yielded = metrics.counter(
        "iarl_eval_yield_seconds_total", "seconds the evaluator paused while the learner updated"
    )

    def on_status(sample) -> None:
        # the learner says "done" with its last version: that one is evaluated even if k does not divide it
        try:
            data = json.loads(sample.payload.to_bytes()[:4096])
            if not isinstance(data, dict) or not isinstance(data.get("state"), str):
                return
            turns.on_status(data["state"])
            if data["state"] == "done" and isinstance(data.get("version"), int):
                final["version"] = data["version"]
        except (ValueError, TypeError, AttributeError):
            pass

    def pause() -> None:
        yielded.inc(turns.wait(stop))

    status_sub = session.declare_subscriber(keys.status(args.run, "learner"), on_status)
    # up to 32 validated versions it will test wait, in order (64 MiB of the default model's weights); older ones
    # are dropped and counted as skipped. A test that pauses through every update can take longer than the
    # 10,000 frames between two tests: the backlog is tested once training ends, at the machine's full speed
    client = weights_client(
        session,
        args.run,
        shapes,
        rejects,
        stop,
        learner_key=args.learner_key,
        keep=32,
        on_skip=skipped.inc,
        wanted=lambda v: v % args.every == 0 or v == final["version"],
    )
    pub = declare_publisher(session, keys.eval_results(args.run))
    last_version, n_evals = -1, 0
    # a resumed run's checkpoint version may have been tested before the pause (`iarl up` lets the evaluator
    # finish what it owes after a Ctrl-C): its weights come again on start-up and are not flown twice
    already_tested = {r["version"] for r in read_jsonl(out) if isinstance(r.get("version"), int)}
    seen = None  # the newest version taken, evaluated or not: the final one may be it
    deadline = time.monotonic() + args.weights_wait
    initial = None
    while initial is None and not stop.is_set() and time.monotonic() < deadline:
        initial = client.query_latest(timeout_s=1.0) or client.next()
        if initial is None:
            stop.wait(0.5)
    try:
        while not stop.is_set() and (args.max_evals == 0 or n_evals < args.max_evals):
            if initial is not None:
                w, initial = initial, None
            else:
                w = client.next()
                if w is None:
                    if final["version"] > last_version:
                        if seen is not None and seen.version == final["version"]:
                            w = seen  # taken before the learner said it was the last: evaluate it now
                        else:
                            # turned away before "done" said it was the last, or still with the learner
                            w = client.passed_over(final["version"]) or client.query_latest(timeout_s=1.0)
                    if w is None:
                        stop.wait(0.2)
                        continue
            seen = w
            if w.version <= last_version or (w.version % args.every and w.version != final["version"]):
                continue
            if w.version in already_tested:
                last_version = w.version
                log.info("version %d was tested before this run resumed: not flown again", w.version)
                continue
            runner.load_weights(w.tensors)
            t0 = time.perf_counter()
            report = evaluate(
                runner,
                w.version,
                env,
                expert,
                test_scenes,
                seed=args.seed,
                should_stop=stop.is_set,
                deterministic=algorithms.policy_mode(args.eval_policy, args.algo) == "mean",
                pause=pause if args.yield_to_updates else None,
            )
            if report is None:
                break
            elapsed = time.perf_counter() - t0
            last_version, n_evals = w.version, n_evals + 1
            pub.put(codec.encode_eval(codec.EvalResult(**_eval_fields(report))))
            row = {**report.to_dict(), "time": time.time(), "seconds": elapsed}
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
                f.flush()
                os.fsync(f.fileno())
            if board is not None:
                _to_board(board, report, out.parent / "versions.jsonl")
            for name in ("r_nt", "r_iat", "version"):
                gauges[name].set(getattr(report, name))
            gauges["intervention_ratio"].set(report.ir)
            gauges["collision_ratio"].set(report.collision_rate_nt)
            gauges["success_ratio"].set(report.success_rate_nt)
            gauges["duration_seconds"].set(elapsed)
            evals_total.inc()
            log.info(
                "version %d: R_NT %.1f, R_IAT %.1f, IR %.3f, collisions %.0f%%, success %.0f%% (%.0fs)",
                report.version,
                report.r_nt,
                report.r_iat,
                report.ir,
                100 * report.collision_rate_nt,
                100 * report.success_rate_nt,
                elapsed,
            )
    finally:
        client.close()
        status_sub.undeclare()
        pub.undeclare()
        token.undeclare()
        session.close()
        env.close()
        if board is not None:
            board.close()
    log.info("stopped after %d evaluations", n_evals)
    return 0


def _to_board(board, report, versions_path: Path) -> None:
    """A test's figures as TensorBoard curves keyed by frames trained (by version where the learner's
    versions.jsonl is not beside eval.jsonl: an evaluator run alone)."""
    figures = {
        "r_nt": report.r_nt,
        "r_iat": report.r_iat,
        "ir": report.ir,
        "collision_rate_nt": report.collision_rate_nt,
        "success_rate_nt": report.success_rate_nt,
    }
    frames = frames_at(versions_path, report.version)
    if frames is None:
        board.scalars("eval_by_version", figures, report.version)
    else:
        board.scalars("eval", figures, frames)
    board.flush()


def _eval_fields(report) -> dict:
    """The eval message's fields from a report (the wire schema carries the summary figures)."""
    import dataclasses

    from iarl.wire import codec

    names = {f.name for f in dataclasses.fields(codec.EvalResult)}
    return {k: v for k, v in report.to_dict().items() if k in names}
