"""`iarl eval`: the Normal Test and Intervention Aided Test of a checkpoint, offline (no cluster needed)."""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

from iarl import algorithms
from services.common import ServiceError, limit_threads, run_service


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl eval", description=__doc__)
    p.add_argument("checkpoint", help="a learner checkpoint (<run-dir>/checkpoints/latest.pt)")
    p.add_argument("--gate", help="G's XGBoost JSON model (default: the cached default)")
    p.add_argument(
        "--seq-mode",
        choices=("chunk", "window"),
        default="chunk",
        help="the checkpoint's sequence mode (default: chunk)",
    )
    p.add_argument("--scenes", type=int, default=10, help="how many of the 10 test scenes (default: 10)")
    p.add_argument(
        "--eval-policy",
        choices=("auto", "sample", "mean"),
        default="auto",
        help="fly pi_theta's samples or its mean; auto (default): as the checkpoint's algorithm is flown "
        "(the mean for SL and DAgger, samples otherwise)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of G's draws and the policy's samples")
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    return p


def main(args: argparse.Namespace) -> int:
    return run_service("eval", lambda stop: _eval(args, stop))


def _eval(args: argparse.Namespace, stop: threading.Event) -> int:
    # batch-1 inference: a second thread only waits at every op's barrier (and thrashes next to other work)
    limit_threads(1)
    from iarl.algos import load_checkpoint
    from iarl.config import ModelConfig
    from iarl.evaluation import evaluate
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.policy.model import PolicyRunner
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    path = Path(args.checkpoint)
    if not path.is_file():
        raise ServiceError(f"checkpoint {path} not found: the learner writes <run-dir>/checkpoints/latest.pt")
    try:
        ckpt = load_checkpoint(path)
    except (ValueError, RuntimeError) as e:
        raise ServiceError(f"{path} is not a readable iarl checkpoint: {e}") from None
    runner = PolicyRunner(ModelConfig(), args.seq_mode)
    runner.model.load_state_dict(ckpt["state"]["model"])
    gate = (
        GateModel(args.gate)
        if args.gate
        else GateModel(ensure_default_gate(log=lambda m: print(m, file=sys.stderr)))
    )
    expert = Expert(gate=gate, mode="gated", seed=args.seed)
    scenes = scen.split(scen.generate())[1][: args.scenes]
    env = NavigationEnv(scenes=scenes)
    version = int(ckpt["extra"].get("version", 0))
    report = evaluate(
        runner,
        version,
        env,
        expert,
        scenes,
        seed=args.seed,
        deterministic=algorithms.policy_mode(args.eval_policy, ckpt.get("algo")) == "mean",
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
