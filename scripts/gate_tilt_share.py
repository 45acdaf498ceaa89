"""How much of G's call on a policy's flight is the drone's tilt? (docs/results.md, "What pi_ref's labels depend on")

    python scripts/gate_tilt_share.py CHECKPOINT {sample,mean} [SCENES] [--sim FIELD=VALUE ...]

Flies the checkpoint's policy (its samples, or its mean) through the gated expert on the first SCENES
(default 5) test scenes, one episode each, and prints one JSON line: IR, G's mean probability along the
flights, the same with the drone's roll and pitch set to zero in G's features (what G would say of a level
drone at the same place and speed), the median |action| the policy chose, the share of saturated actions and
the median tilt as a share of the 0.1 rad limit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from iarl.algos import make_algorithm
from iarl.algos.checkpoint import load_checkpoint
from iarl.config import ExpertConfig, ModelConfig, SimConfig, preset, sim_config
from iarl.expert.expert import Expert
from iarl.expert.gate import GateModel, gate_features
from iarl.expert.gate_fit import ensure_default_gate
from iarl.policy.model import PolicyRunner
from iarl.rollout import run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv


def repo_relative(path: str) -> str:
    """The checkpoint as the line records it: relative to where the script runs (the repository), else its name
    alone, so a committed line names no folder of one machine."""
    resolved = Path(path).resolve()
    try:
        return str(resolved.relative_to(Path.cwd().resolve()))
    except ValueError:
        return resolved.name


def main() -> None:
    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("mode", choices=("sample", "mean"))
    parser.add_argument("scenes", nargs="?", type=int, default=5)
    parser.add_argument(
        "--sim", action="append", default=[], metavar="FIELD=VALUE", help="as the run was trained"
    )
    args = parser.parse_args()
    ckpt_path, mode, n_scenes, sim = args.checkpoint, args.mode, args.scenes, args.sim
    algo = make_algorithm("iarl", ModelConfig(), preset("quick").algo, seed=0)
    algo.load_state_dict(load_checkpoint(ckpt_path)["state"])
    runner = PolicyRunner(ModelConfig(), algo.algo_cfg.seq_mode)
    runner.load_weights(algo.export_weights())
    scenes = scen.split(scen.generate())[1][:n_scenes]
    env = NavigationEnv(cfg=sim_config(sim), scenes=scenes)
    ecfg = ExpertConfig()
    expert = Expert(ecfg=ecfg, gate=GateModel(ensure_default_gate()), mode="gated", seed=3)
    rng = np.random.default_rng(5)
    p, p_level, actions, g, tilt = [], [], [], [], []
    max_tilt = SimConfig().max_tilt

    def before(_obs: dict) -> None:
        s = env.privileged().state
        features = gate_features(s, env.geometry, ecfg.n_nearest)
        p.append(expert.gate.prob(features))
        features[0:2] = 0.0  # roll and pitch
        p_level.append(expert.gate.prob(features))
        tilt.append(max(abs(s.pitch), abs(s.roll)) / max_tilt)

    def after(info) -> None:
        actions.append(np.abs(np.clip(info.action, -1.0, 1.0)))
        g.append(info.g)

    for scene in scenes:
        expert.reset(scene.index)
        run_episode(
            env,
            runner,
            expert.act,
            rng,
            scene,
            deterministic=mode == "mean",
            before_step=before,
            on_transition=after,
        )
    env.close()
    a = np.asarray(actions)
    row = {
        "checkpoint": repo_relative(ckpt_path),
        "policy": mode,
        "sim": sim,
        "steps": len(g),
        "ir": float(np.mean(g)),
        "mean_p": float(np.mean(p)),
        "mean_p_level": float(np.mean(p_level)),
        "median_abs_action": np.median(a, axis=0).round(3).tolist(),
        "saturated": float((a > 0.99).mean()),
        "median_tilt": float(np.median(tilt)),
    }
    print(json.dumps(row))


if __name__ == "__main__":
    main()
