"""Figure 4's flights (docs/architecture.md, "Studies"): final weights flown on test scenes with their top-down
path and who flew each step, and a scene's obstacles drawn for the figure. `iarl.report` re-exports these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from iarl.config import SimConfig


@dataclass
class Flight:
    scene: int
    xy: np.ndarray  # (T + 1, 2) positions
    g: np.ndarray  # (T,) 1 where the expert flew the step
    collision: bool
    success: bool


def fly_trajectories(
    weights: dict,
    scene_indices: Sequence[int],
    gate_path: str,
    seed: int = 0,
    policy_mode: str = "sample",
    sim: SimConfig | None = None,
    with_expert: bool = True,
) -> list[Flight]:
    """Fly `weights` in the Intervention Aided Test (pi_theta flown as `policy_mode` says, "sample" or "mean",
    as the method's own tests fly it; the gated expert may take over) on the given test scenes and record the
    top-down path and who flew each step. `with_expert=False`: the Normal Test, pi_theta alone."""
    from iarl.config import ModelConfig
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.policy.model import PolicyRunner, one_thread
    from iarl.rollout import run_episode
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    scenes = {s.index: s for s in scen.generate()}
    runner = PolicyRunner(ModelConfig(), "chunk", weights=weights)
    expert = Expert(gate=GateModel(gate_path), mode="gated", seed=seed)
    flights = []
    for index in scene_indices:
        scene = scenes[index]
        env = NavigationEnv(cfg=sim, scenes=[scene])
        xy: list[tuple[float, float]] = []
        gs: list[int] = []

        def before_step(_obs, env=env, xy=xy) -> None:
            s = env.privileged().state
            xy.append((s.x, s.y))

        expert.reset(index)
        with one_thread():  # batch-1 inference
            stats = run_episode(
                env,
                runner,
                expert.act if with_expert else None,
                np.random.default_rng([seed, index]),
                scene=scene,
                deterministic=policy_mode == "mean",
                before_step=before_step,
                on_step=lambda g, _d, gs=gs: gs.append(int(g)),
            )
        s = env.privileged().state
        xy.append((s.x, s.y))
        env.close()
        flights.append(Flight(index, np.array(xy), np.array(gs), stats.collision, stats.success))
    return flights


def draw_scene(ax, scene_index: int) -> None:
    """The obstacles of one scene, top-down, on a matplotlib axis."""
    from matplotlib.patches import Circle, Polygon

    from iarl.sim import scenarios as scen

    scene = {s.index: s for s in scen.generate()}[scene_index]
    geo = scene.geometry()
    for i in range(len(geo)):
        if geo.radius[i] > 0:
            ax.add_patch(Circle((geo.x[i], geo.y[i]), geo.radius[i], color="0.35"))
        else:
            c, s = math.cos(geo.yaw[i]), math.sin(geo.yaw[i])
            corners = [(sx * geo.hx[i], sy * geo.hy[i]) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            pts = [(geo.x[i] + c * u - s * v, geo.y[i] + s * u + c * v) for u, v in corners]
            ax.add_patch(Polygon(pts, closed=True, color="0.35"))
