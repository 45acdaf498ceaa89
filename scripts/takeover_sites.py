"""Where does G take over, and is it where the Normal Test collides? (results/route/notes.md, IARL seed 1)

    python scripts/takeover_sites.py CHECKPOINT|FINAL_WEIGHTS.npz SCENE [SCENE ...] [--eval-policy mean|sample] [--sim FIELD=VALUE]

Flies the checkpoint's policy on each test scene twice from the same start, as the two tests do: alone (the
Normal Test) and through the gated expert (the Intervention-Aided Test). Prints one JSON line per scene: how
each flight ended (steps, collision, arrival, final position), the steps G flew in the second, and the first step
where the two flights part. By the mean the two flights are the same line until G first takes over, so a
collision in the first that lies just after a take-over in the second is the place the policy still leans on G.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from iarl.algos import load_checkpoint
from iarl.config import ExpertConfig, ModelConfig, sim_config
from iarl.expert.expert import Expert
from iarl.expert.gate import GateModel
from iarl.expert.gate_fit import ensure_default_gate
from iarl.policy.model import PolicyRunner, one_thread
from iarl.report import load_weights_npz
from iarl.rollout import run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv


def fly(env: NavigationEnv, runner: PolicyRunner, expert: Expert | None, scene, deterministic: bool) -> dict:
    """One episode; its positions (x, y) at every step, the steps the expert flew and how it ended."""
    path: list[tuple[float, float]] = []
    flown_by_g: list[int] = []

    def before(_obs: dict) -> None:
        s = env.privileged().state
        path.append((round(s.x, 2), round(s.y, 2)))

    def after(info) -> None:
        if info.g:
            flown_by_g.append(len(path) - 1)

    if expert is not None:
        expert.reset(scene.index)
    stats = run_episode(
        env,
        runner,
        expert.act if expert is not None else None,
        np.random.default_rng(0),
        scene,
        deterministic=deterministic,
        before_step=before,
        on_transition=after,
    )
    return {
        "steps": stats.steps,
        "collision": stats.collision,
        "success": stats.success,
        "end": list(path[-1]),
        "g_steps": flown_by_g,
        "path": path,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "checkpoint",
        help="a learner checkpoint (<run-dir>/checkpoints/latest.pt) or a study pair's final_weights.npz",
    )
    parser.add_argument("scenes", nargs="+", type=int, help="test scene indices (the test split, e.g. 90-99)")
    parser.add_argument("--eval-policy", choices=("mean", "sample"), default="mean")
    parser.add_argument(
        "--sim", action="append", default=[], metavar="FIELD=VALUE", help="as the run was trained"
    )
    args = parser.parse_args()
    if not Path(args.checkpoint).is_file():
        parser.error(
            f"checkpoint {args.checkpoint} not found: the learner writes <run-dir>/checkpoints/latest.pt"
        )
    tests = {s.index: s for s in scen.split(scen.generate())[1]}
    unknown = sorted(set(args.scenes) - set(tests))
    if unknown:
        parser.error(f"scenes {unknown} are not test scenes: choose from {min(tests)}-{max(tests)}")
    if args.checkpoint.endswith(".npz"):  # a study pair's committed final weights: plain arrays
        runner = PolicyRunner(ModelConfig(), "chunk", weights=load_weights_npz(Path(args.checkpoint)))
    else:
        runner = PolicyRunner(ModelConfig(), "chunk")
        runner.model.load_state_dict(load_checkpoint(args.checkpoint)["state"]["model"])
    gate = GateModel(ensure_default_gate())
    env = NavigationEnv(cfg=sim_config(args.sim), scenes=[tests[i] for i in args.scenes])
    deterministic = args.eval_policy == "mean"
    with one_thread():
        for index in args.scenes:
            alone = fly(env, runner, None, tests[index], deterministic)
            # seed 3: G's draws as `iarl eval` and gate_tilt_share make them
            guarded = fly(
                env,
                runner,
                Expert(ecfg=ExpertConfig(), gate=gate, mode="gated", seed=3),
                tests[index],
                deterministic,
            )
            shared = min(len(alone["path"]), len(guarded["path"]))
            parted = next((t for t in range(shared) if alone["path"][t] != guarded["path"][t]), None)
            row = {
                "scene": index,
                "policy": args.eval_policy,
                "normal_test": {k: v for k, v in alone.items() if k not in ("path", "g_steps")},
                "intervention_aided_test": {k: v for k, v in guarded.items() if k != "path"},
                "first_step_apart": parted,
            }
            print(json.dumps(row))
    env.close()


if __name__ == "__main__":
    main()
