"""Where a policy's interventions happen: its line against pi_ref's, and what the camera saw at each take-over.

`python -m iarl.interventions WEIGHTS.npz [--scenes train|test] [--json]` flies the trained policy (sampled, as
the evaluator does) and pi_ref through the default expert's G on the same scenes. For every step it notes the
clearance (distance from the drone to the nearest obstacle surface, side walls included); for every take-over
onset (g = 0 -> 1) it notes the nearest obstacle's bearing in the body frame and whether that lies inside the
depth camera's horizontal field of view (`SimConfig.hfov_deg`). It answers two questions of docs/results.md
("What holds IARL's intervention rate"): does the policy fly closer than pi_ref, and are its take-overs
caused by obstacles it could see?

Nothing here is tuned on: it reads the scenes the caller picks (every 6th training scene by default).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class LineStats:
    """One pilot's steps and take-over onsets over the scenes flown."""

    steps: int = 0
    interventions: int = 0
    collisions: int = 0
    episodes: int = 0
    clearance: list[float] = field(default_factory=list)  # every step's
    onset_clearance: list[float] = field(default_factory=list)
    onset_bearing_deg: list[float] = field(default_factory=list)  # nearest obstacle, body frame, 0 = ahead
    onset_side_wall: list[bool] = field(default_factory=list)

    def record(self, state, geom, side_wall_kind: int, g: int, g_before: int) -> None:
        """One step flown from `state`: its clearance, and the nearest obstacle if G took over here."""
        dist, bearing, wall = _nearest(state, geom, side_wall_kind)
        self.clearance.append(dist)
        if g and not g_before:
            self.onset_clearance.append(dist)
            self.onset_bearing_deg.append(bearing)
            self.onset_side_wall.append(wall)

    def summary(self, hfov_deg: float) -> dict:
        c = np.asarray(self.clearance)
        b = np.abs(np.asarray(self.onset_bearing_deg))
        return {
            "episodes": self.episodes,
            "steps": self.steps,
            "ir": self.interventions / max(1, self.steps),
            "collisions": self.collisions,
            "clearance_median_m": float(np.median(c)) if c.size else math.nan,
            "steps_under_0.6m": float((c < 0.6).mean()) if c.size else math.nan,
            "steps_under_0.9m": float((c < 0.9).mean()) if c.size else math.nan,
            "onsets": len(b),
            "onset_clearance_median_m": float(np.median(self.onset_clearance)) if b.size else math.nan,
            "onsets_nearest_in_camera_fov": float((b <= hfov_deg / 2).mean()) if b.size else math.nan,
            "onsets_nearest_is_side_wall": float(np.mean(self.onset_side_wall)) if b.size else math.nan,
        }


def _nearest(state, geom, side_wall_kind: int) -> tuple[float, float, bool]:
    qx, qy, dist = geom.closest_points(state.x, state.y)
    i = int(np.argmin(dist))
    dx, dy = float(qx[i]) - state.x, float(qy[i]) - state.y
    cy, sy = math.cos(state.yaw), math.sin(state.yaw)
    fwd, right = dx * cy + dy * sy, dx * sy - dy * cy
    return float(dist[i]), math.degrees(math.atan2(right, fwd)), int(geom.kind[i]) == side_wall_kind


def fly(
    weights: dict[str, np.ndarray] | None, scene_indices: list[int], seed: int = 0
) -> dict[str, LineStats]:
    """{"policy": ..., "pi_ref": ...}: `weights` flown through G (Algorithm 1's blend) and pi_ref judged by the
    same G (g = 1 flies G's expert, as in `iarl.expert.check`). `weights=None` flies pi_ref only."""
    from iarl.config import ModelConfig, SimConfig
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.policy.model import PolicyRunner
    from iarl.rollout import run_episode
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    sim = SimConfig()
    scenes = scen.generate()
    side_wall = scen.SIDE_WALL
    gate = GateModel(ensure_default_gate())
    out = {"policy": LineStats(), "pi_ref": LineStats()}
    env = NavigationEnv(sim, [scenes[i] for i in scene_indices])
    runner = None
    if weights is not None:
        runner = PolicyRunner(ModelConfig(), "chunk")
        runner.load_weights(weights)
    for index in scene_indices:
        scene = scenes[index]
        geom = scene.geometry()
        if runner is not None:
            stats = out["policy"]
            judge = Expert(gate=gate, mode="gated", seed=seed + index)
            judge.reset(index)
            prev = {"g": 0, "state": None}

            def before(_obs, stats=stats, geom=geom, prev=prev) -> None:
                prev["state"] = env.privileged().state

            def after(s, stats=stats, geom=geom, prev=prev) -> None:
                stats.record(prev["state"], geom, side_wall, s.g, prev["g"])
                prev["g"] = s.g

            ep = run_episode(
                env,
                runner,
                judge.act,
                np.random.default_rng([seed, index]),
                scene=scene,
                before_step=before,
                on_transition=after,
            )
            stats.steps += ep.steps
            stats.interventions += ep.interventions
            stats.collisions += ep.collision
            stats.episodes += 1
        _fly_reference(env, scene, geom, gate, seed + index, side_wall, out["pi_ref"])
    env.close()
    return out


def _fly_reference(env, scene, geom, gate, seed: int, side_wall: int, stats: LineStats) -> None:
    from iarl.expert.expert import Expert

    judge = Expert(gate=gate, mode="gated", seed=seed)
    flyer = Expert(mode="never", seed=seed)
    env.reset(seed=seed, options={"scene": scene})
    judge.reset(scene.index)
    flyer.reset(scene.index)
    g_prev = 0
    while True:
        priv = env.privileged()
        d = judge.act(priv)
        stats.record(priv.state, geom, side_wall, d.g, g_prev)
        g_prev = d.g
        _, _r, terminated, truncated, info = env.step(d.a_ref if d.g else flyer.act(priv).a_ref)
        stats.steps += 1
        stats.interventions += d.g
        if terminated or truncated:
            stats.collisions += bool(info["collision"])
            stats.episodes += 1
            return


def main(argv: list[str] | None = None) -> int:
    from iarl.config import SimConfig
    from iarl.report import load_weights_npz

    p = argparse.ArgumentParser(prog="python -m iarl.interventions", description=__doc__.split("\n\n")[0])
    p.add_argument("weights", help="a study pair's final_weights.npz (plain arrays; nothing is unpickled)")
    p.add_argument(
        "--scenes",
        choices=("train", "test"),
        default="train",
        help="every 6th training scene (default) or the 10 test scenes",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    path = Path(args.weights)
    if not path.is_file():
        raise SystemExit(f"iarl.interventions: no weights file {path}: pass a pair's final_weights.npz")
    weights = load_weights_npz(path)
    picked = list(range(0, 90, 6)) if args.scenes == "train" else list(range(90, 100))
    hfov = SimConfig().hfov_deg
    result = {name: s.summary(hfov) for name, s in fly(weights, picked, args.seed).items()}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        keys = list(result["policy"])
        print("| | " + " | ".join(result) + " |\n|---|" + "---|" * len(result))
        for k in keys:
            print(
                f"| {k} | "
                + " | ".join(
                    f"{result[n][k]:.3f}" if isinstance(result[n][k], float) else str(result[n][k])
                    for n in result
                )
                + " |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
