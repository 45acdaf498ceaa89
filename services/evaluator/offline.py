"""`iarl eval`: the Normal Test and Intervention Aided Test of a checkpoint, offline (no cluster needed)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from pathlib import Path

from iarl import algorithms
from iarl.config import SEQ_MODES
from services.common import (
    ServiceError,
    add_eval_policy_flag,
    add_sim_flag,
    add_split_flag,
    limit_threads,
    run_service,
    sim_from_flags,
)


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl eval", description=__doc__)
    p.add_argument(
        "checkpoint",
        help="a learner checkpoint (<run-dir>/checkpoints/latest.pt), a study pair's final_weights.npz or an "
        "`iarl export` .onnx (flown by ONNX Runtime; extra `export`)",
    )
    p.add_argument("--gate", help="G's XGBoost JSON model (default: the cached default)")
    p.add_argument(
        "--seq-mode",
        choices=SEQ_MODES,
        default="chunk",
        help="the checkpoint's sequence mode (default: chunk)",
    )
    p.add_argument("--scenes", type=int, default=10, help="how many of the split's 10 scenes (default: 10)")
    add_split_flag(p, "both tests")
    add_eval_policy_flag(p, "both tests")
    p.add_argument("--seed", type=int, default=0, help="seed of G's draws and the policy's samples")
    p.add_argument(
        "--episodes-per-scene",
        type=int,
        default=1,
        metavar="K",
        help="fly both tests K times per scene, with seeds SEED..SEED+K-1, and report the pooled figures with "
        "95%% intervals (default: 1, one evaluation as the live evaluator flies it)",
    )
    add_sim_flag(p)
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    return p


def main(args: argparse.Namespace) -> int:
    return run_service("eval", lambda stop: _eval(args, stop))


def _eval(args: argparse.Namespace, stop: threading.Event) -> int:
    # batch-1 inference: a second thread only waits at every op's barrier (and thrashes next to other work)
    limit_threads(1)
    if args.episodes_per_scene < 1:
        raise ServiceError(f"--episodes-per-scene must be at least 1, not {args.episodes_per_scene}")
    # the checkpoint first: an unusable one is its one line, before PyBullet's banner (the imports below)
    runner, version, algo = _load_runner(args)
    from iarl.evaluation import evaluate
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    gate = (
        GateModel(args.gate)
        if args.gate
        else GateModel(ensure_default_gate(log=lambda m: print(m, file=sys.stderr)))
    )
    deterministic = algorithms.policy_mode(args.eval_policy, algo) == "mean"
    if args.episodes_per_scene > 1:  # evaluate_seeds builds its own env and experts
        return _pooled(args, runner, version, str(gate.path), deterministic, stop)
    expert = Expert(gate=gate, mode="gated", seed=args.seed)
    scenes = scen.subset(scen.generate(), args.split)[: args.scenes]
    env = NavigationEnv(cfg=sim_from_flags(args.sim), scenes=scenes)
    report = evaluate(
        runner,
        version,
        env,
        expert,
        scenes,
        seed=args.seed,
        deterministic=deterministic,
        should_stop=stop.is_set,  # Ctrl-C / SIGTERM end it within a step
    )
    env.close()
    if report is None:
        print("iarl eval: interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(
            f"version {report.version}: R_NT {report.r_nt:.1f}, R_IAT {report.r_iat:.1f}, IR {report.ir:.3f}, "
            f"Normal-Test collisions {report.collision_rate_nt:.0%}, success {report.success_rate_nt:.0%} over {report.n_scenes} scenes"
        )
    return 0


def _load_runner(args: argparse.Namespace):
    """(runner, version, algorithm) of CHECKPOINT: a learner checkpoint (.pt), a study pair's final_weights.npz
    (float16) or an `iarl export` .onnx (flown by ONNX Runtime). Every unusable file is one ServiceError line."""
    from iarl.algos import CheckpointError, load_checkpoint
    from iarl.config import ModelConfig
    from iarl.policy.model import PolicyRunner

    path = Path(args.checkpoint)
    if not os.path.lexists(path):  # a folder or a dangling symlink is there: load_checkpoint says which
        raise ServiceError(
            f"checkpoint {path} not found: the learner writes <run-dir>/checkpoints/latest.pt, a study pair "
            "final_weights.npz, `iarl export` an .onnx"
        )
    suffix = path.suffix.lower()
    if suffix in (".onnx", ".npz"):
        from iarl.export import ExportError, OnnxPolicyRunner, load_policy

        try:
            if suffix == ".onnx":
                onnx_runner = OnnxPolicyRunner(path)
                _same_seq_mode(args.seq_mode, onnx_runner.mode, f"{path} was exported")
                return onnx_runner, onnx_runner.version, onnx_runner.algo
            source = load_policy(path)
        except ExportError as e:
            raise ServiceError(str(e)) from None
        if source.seq_mode is not None:  # the pair's config.json says how it was trained
            _same_seq_mode(args.seq_mode, source.seq_mode, f"{path}'s run trained")
        runner = PolicyRunner(ModelConfig(), args.seq_mode, weights=source.weights)
        return runner, source.version or 0, source.algo
    runner = PolicyRunner(ModelConfig(), args.seq_mode)
    try:
        # checked against the model, so weights of another shape are the same one line as the learner's
        ckpt = load_checkpoint(path, model=runner.model)
    except CheckpointError as e:
        raise ServiceError(str(e)) from None
    runner.model.load_state_dict(ckpt["state"]["model"])
    # the version is checked by load_checkpoint where present
    return runner, ckpt["extra"].get("version", 0), ckpt.get("algo")


def _same_seq_mode(flag: str, recorded: str, what: str) -> None:
    # a policy flown in another sequence mode than it was trained in is another policy: say so, do not guess
    if flag != recorded:
        raise ServiceError(f"{what} in {recorded} mode: pass --seq-mode {recorded}")


def _pooled(
    args: argparse.Namespace, runner, version: int, gate_path: str, deterministic: bool, stop: threading.Event
) -> int:
    """--episodes-per-scene K > 1: K evaluations pooled per scene (iarl.evaluation.pooled_summary)."""
    from iarl.evaluation import evaluate_seeds, pooled_summary

    seeds = range(args.seed, args.seed + args.episodes_per_scene)

    def progress(seed: int, rep) -> None:
        print(
            f"seed {seed}: IR {rep.ir:.3f}, Normal-Test collisions {rep.collision_rate_nt:.0%}",
            file=sys.stderr,
        )

    reports = evaluate_seeds(
        runner,
        version,
        seeds,
        gate_path,
        n_scenes=args.scenes,
        deterministic=deterministic,
        should_stop=stop.is_set,
        progress=progress,
        sim=sim_from_flags(args.sim),
        split=args.split,
    )
    if reports is None:
        print("iarl eval: interrupted", file=sys.stderr)
        return 130
    summary = pooled_summary(reports, nt_deterministic=deterministic)
    if args.json:
        print(json.dumps({"summary": summary, "reports": [r.to_dict() for r in reports]}, indent=2))
    else:
        c, ir = summary["nt_collision"], summary["ir"]
        print(
            f"version {version}, {summary['episodes_per_test']} distinct Normal-Test and {summary['episodes_iat']} "
            f"Intervention-Aided-Test episodes: IR {ir['mean']:.3f} [{ir['lo']:.3f}, {ir['hi']:.3f}], Normal-Test collisions "
            f"{c['rate']:.0%} [{c['lo']:.0%}, {c['hi']:.0%}], success {summary['nt_success']:.0%} (95% intervals)"
        )
    return 0
