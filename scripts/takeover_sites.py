"""Where does G take over, and is it where the Normal Test collides? (results/route/notes.md, IARL seed 1)

    python scripts/takeover_sites.py CHECKPOINT|FINAL_WEIGHTS.npz|pi_ref SCENE [SCENE ...] [--eval-policy mean|sample] [--sim FIELD=VALUE]

Flies the checkpoint's policy on each test scene twice from the same start, as the two tests do: alone (the
Normal Test) and through the gated expert (the Intervention-Aided Test). Prints one JSON line per scene: how
each flight ended (steps, collision, arrival, final position), the steps G flew in the second, and the first step
where the two flights part. By the mean the two flights are the same line until G first takes over, so a
collision in the first that lies just after a take-over in the second is the place the policy still leans on G.
`pi_ref` in place of a checkpoint flies the expert itself through G (`iarl.report.expert_ir`): how long its
route is on each scene and where G takes over from it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from iarl.algos import load_checkpoint
from iarl.config import ModelConfig, sim_config
from iarl.expert.gate_fit import ensure_default_gate
from iarl.policy.model import PolicyRunner
from iarl.report import Flight, expert_ir, fly_trajectories, load_weights_npz
from iarl.sim import scenarios as scen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "checkpoint",
        help="a learner checkpoint (<run-dir>/checkpoints/latest.pt), a study pair's final_weights.npz, "
        "or pi_ref (the expert itself, flown through G)",
    )
    parser.add_argument("scenes", nargs="+", type=int, help="test scene indices (the test split, e.g. 90-99)")
    parser.add_argument("--eval-policy", choices=("mean", "sample"), default="mean")
    parser.add_argument("--seed", type=int, default=3, help="seed of G's draws (and of the policy's samples)")
    parser.add_argument(
        "--sim", action="append", default=[], metavar="FIELD=VALUE", help="as the run was trained"
    )
    args = parser.parse_args()
    if args.checkpoint != "pi_ref" and not Path(args.checkpoint).is_file():
        parser.error(
            f"checkpoint {args.checkpoint} not found: the learner writes <run-dir>/checkpoints/latest.pt"
        )
    tests = {s.index: s for s in scen.split(scen.generate())[1]}
    unknown = sorted(set(args.scenes) - set(tests))
    if unknown:
        parser.error(f"scenes {unknown} are not test scenes: choose from {min(tests)}-{max(tests)}")
    gate = str(ensure_default_gate())
    if args.checkpoint == "pi_ref":
        # all ten flown, then filtered: G's draws run on across the scenes, so a scene's row is the one the
        # study's reference (`expert_ir`) flew only when every scene before it is flown too
        for row in expert_ir(gate, seed=args.seed, sim=args.sim)["per_scene"]:
            if row["scene"] in args.scenes:
                print(json.dumps({**row, "policy": "pi_ref"}))
        return
    if args.checkpoint.endswith(".npz"):  # a study pair's committed final weights: plain arrays
        weights = load_weights_npz(Path(args.checkpoint))
    else:
        runner = PolicyRunner(ModelConfig(), "chunk")
        runner.model.load_state_dict(load_checkpoint(args.checkpoint)["state"]["model"])
        weights = runner.export_weights()
    sim = sim_config(args.sim)

    def ended(f: Flight) -> dict:
        return {
            "steps": len(f.g),
            "collision": f.collision,
            "success": f.success,
            "end": f.xy[-1].round(2).tolist(),
        }

    for alone, guarded in zip(
        fly_trajectories(
            weights,
            args.scenes,
            gate,
            seed=args.seed,
            policy_mode=args.eval_policy,
            sim=sim,
            with_expert=False,
        ),
        fly_trajectories(weights, args.scenes, gate, seed=args.seed, policy_mode=args.eval_policy, sim=sim),
        strict=True,
    ):
        shared = min(len(alone.xy), len(guarded.xy))
        apart = np.flatnonzero((alone.xy[:shared] != guarded.xy[:shared]).any(axis=1))
        row = {
            "scene": alone.scene,
            "policy": args.eval_policy,
            "normal_test": ended(alone),
            "intervention_aided_test": {**ended(guarded), "g_steps": np.flatnonzero(guarded.g).tolist()},
            "first_step_apart": int(apart[0]) if apart.size else None,
        }
        print(json.dumps(row))


if __name__ == "__main__":
    main()
