"""Gymnasium environment of the paper's UAV navigation task (section 5.1).

Observation: {"depth": (30, 45) in [0, 1], "features": (120,) two-hot bins}. Action: (pitch, roll) in
[-1, 1], meaning +-0.1 rad. Reward r = max(5 + 20 v_d - 50 v^2, 0); a collision ends the episode with an
extra -25; success at y >= 11; at most 600 steps. With an expert in the loop the training reward is
r_mix = r - b g (see `mixed_reward`). Privileged state (`privileged()`) is for the expert only.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from iarl.config import ACTION_DIM, DEPTH_H, DEPTH_W, N_FEATURES, ScenarioConfig, SimConfig
from iarl.sim import scenarios as scen
from iarl.sim.drone import Drone, DroneState
from iarl.sim.sensors import Sensors
from iarl.sim.world import World


@dataclass(frozen=True)
class Privileged:
    """Ground truth the expert sees and the agent never does."""

    scenario: int
    step: int
    state: DroneState


def base_reward(vx: float, vy: float, x: float, y: float, goal: tuple[float, float]) -> float:
    """r = max(5 + 20 v_d - 50 v^2, 0) with v_d the velocity's projection toward the goal point."""
    dx, dy = goal[0] - x, goal[1] - y
    dist = math.hypot(dx, dy)
    v_d = (vx * dx + vy * dy) / dist if dist > 1e-9 else 0.0
    return max(5.0 + 20.0 * v_d - 50.0 * (vx * vx + vy * vy), 0.0)


def mixed_reward(r: float, g: int, cfg: SimConfig | None = None) -> float:
    """r_mix = r - b g (paper section 5.1, b = 5)."""
    return r - (cfg or SimConfig()).intervention_penalty * g


def route_waypoints(
    scene: scen.Scenario, cfg: SimConfig, scenario_cfg: ScenarioConfig
) -> Callable[[float, float], tuple[float, float]]:
    """(x, y) -> a point ahead along the route planned on the scene's cost-to-go (SimConfig.goal_feature); the
    planner aims about 0.4 m down the route, so the angle to this point is the route's local direction."""
    from iarl.config import ExpertConfig
    from iarl.expert.planner import plan_for  # the planner we have; a drone's stack would run its own

    plan = plan_for(scene, cfg, ExpertConfig(), scenario_cfg)

    def waypoint(x: float, y: float) -> tuple[float, float]:
        dx, dy = plan.direction(x, y)
        return x + dx, y + dy

    return waypoint


class NavigationEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(
        self,
        cfg: SimConfig | None = None,
        scenes: Sequence[scen.Scenario] | None = None,
        scenario_cfg: ScenarioConfig | None = None,
        render: bool = True,
    ) -> None:
        """`render=False` skips the depth camera (zeros instead) for users that need no images, such as
        the gate's data collection and the expert's check."""
        super().__init__()
        self.render_depth = render
        self.cfg = cfg or SimConfig()
        self.scenario_cfg = scenario_cfg or ScenarioConfig()
        self.scenes = (
            tuple(scenes)
            if scenes is not None
            else scen.split(scen.generate(self.scenario_cfg), self.scenario_cfg)[0]
        )
        self.observation_space = gym.spaces.Dict(
            {
                "depth": gym.spaces.Box(0.0, 1.0, (DEPTH_H, DEPTH_W), np.float32),
                "features": gym.spaces.Box(0.0, 1.0, (N_FEATURES,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.world = World(self.cfg)
        self.drone = Drone(self.cfg)
        self.sensors = Sensors(self.world, self.cfg)
        self._blank = np.full((DEPTH_H, DEPTH_W), self.cfg.depth_max, np.float32)
        self.scene: scen.Scenario | None = None
        self.geometry: scen.Obstacles | None = None
        self._loaded: int | None = None
        self.steps = 0
        self._delayed: collections.deque = collections.deque(maxlen=self.cfg.obs_delay_steps + 1)
        checks = max(1, self.cfg.collision_checks_per_step)
        self._substeps_per_check = [
            len(part) for part in np.array_split(np.arange(self.drone.substeps), checks)
        ]

    # --- gymnasium API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        options = options or {}
        if "scene" in options:
            scene = options["scene"]
        elif "scenario" in options:
            scene = next(s for s in self.scenes if s.index == int(options["scenario"]))
        else:
            scene = self.scenes[int(self.np_random.integers(len(self.scenes)))]
        self.scene = scene
        if self._loaded != scene.index or self.geometry is None:
            self.geometry = scene.geometry(self.scenario_cfg, self.cfg)
            self.world.load(self.geometry)
            self._loaded = scene.index
            if self.cfg.goal_feature == "route":
                self.sensors.aim = route_waypoints(scene, self.cfg, self.scenario_cfg)
        self.drone.reset(*self.cfg.start)
        self.steps = 0
        obs = self._observe()
        self._delayed.clear()
        for _ in range(self._delayed.maxlen):  # copies: the caller keeps `obs`, and may change it
            self._delayed.append({k: v.copy() for k, v in obs.items()})
        return obs, {"scenario": scene.index}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        cfg = self.cfg
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        pitch_cmd, roll_cmd = float(a[0]) * cfg.max_tilt, float(a[1]) * cfg.max_tilt
        collided = False
        s = self.drone.s
        for n in self._substeps_per_check:
            self.drone.step(pitch_cmd, roll_cmd, n)
            if self.world.in_contact(s.x, s.y, s.z):
                collided = True
                break
        self.steps += 1
        r = base_reward(s.vx, s.vy, s.x, s.y, cfg.goal)
        success = not collided and s.y >= cfg.goal_y
        if collided:
            r -= cfg.collision_penalty
        terminated = collided or success
        truncated = not terminated and self.steps >= cfg.max_steps
        self._delayed.append(self._observe())
        info = {"collision": collided, "success": success, "scenario": self.scene.index, "step": self.steps}
        return self._delayed[0], float(r), terminated, truncated, info

    def close(self) -> None:
        self.world.close()

    # --- for the expert ----------------------------------------------------------------------------------
    def privileged(self) -> Privileged:
        return Privileged(scenario=self.scene.index, step=self.steps, state=replace(self.drone.s))

    def _observe(self) -> dict[str, np.ndarray]:
        rng = self.np_random if (self.cfg.depth_noise > 0 or self.cfg.scalar_noise > 0) else None
        s = self.drone.s
        depth = self.world.depth(s) if self.render_depth else self._blank
        return self.sensors.encode(depth, self.sensors.scalars(s), rng)
