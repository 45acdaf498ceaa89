"""The agent's observation (supplement Table S1): depth image plus 120 two-hot binned features.

Soft (two-hot) bins keep nearby values near each other: a value between two bin centres splits its unit
weight between them in proportion to closeness, so the encoding is continuous in the value.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from iarl.config import N_BINS, SimConfig
from iarl.sim.drone import DroneState
from iarl.sim.world import World


def two_hot(values: np.ndarray, lo: float, hi: float, n: int = N_BINS) -> np.ndarray:
    """Encode each value (clipped to [lo, hi]) over `n` bins whose centres span [lo, hi]; shape (len, n)."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    u = (np.clip(values, lo, hi) - lo) / (hi - lo) * (n - 1)
    low = np.minimum(np.floor(u).astype(np.int64), n - 2)
    frac = u - low
    out = np.zeros((values.shape[0], n), dtype=np.float32)
    rows = np.arange(values.shape[0])
    out[rows, low] = 1.0 - frac
    out[rows, low + 1] = frac
    return out


def goal_angle(state: DroneState, goal: tuple[float, float]) -> float:
    """Angle of the goal point from the heading, + to the right, in [-pi, pi]."""
    dx, dy = goal[0] - state.x, goal[1] - state.y
    cy, sy = math.cos(state.yaw), math.sin(state.yaw)
    return math.atan2(dx * sy - dy * cy, dx * cy + dy * sy)


class Sensors:
    def __init__(self, world: World, cfg: SimConfig | None = None) -> None:
        self.world = world
        self.cfg = cfg or SimConfig()
        # where the goal-angle feature points from (x, y); None: the goal itself (SimConfig.goal_feature)
        self.aim: Callable[[float, float], tuple[float, float]] | None = None

    def scalars(self, state: DroneState) -> np.ndarray:
        """The six raw scalars in FEATURE_NAMES order: body velocity, ultrasonic ranges, goal angle."""
        cy, sy = math.cos(state.yaw), math.sin(state.yaw)
        v_fwd = state.vx * cy + state.vy * sy
        v_right = state.vx * sy - state.vy * cy
        us = self.world.ultrasonic(state)
        return np.array(
            [v_fwd, v_right, us[0], us[1], us[2], goal_angle(state, self.aim_point(state))], dtype=np.float64
        )

    def aim_point(self, state: DroneState) -> tuple[float, float]:
        return self.cfg.goal if self.aim is None else self.aim(state.x, state.y)

    def encode(
        self, depth_m: np.ndarray, scalars: np.ndarray, rng: np.random.Generator | None = None
    ) -> dict[str, np.ndarray]:
        cfg = self.cfg
        depth = depth_m / cfg.depth_max
        if rng is not None and cfg.depth_noise > 0:
            depth = depth + rng.normal(0.0, cfg.depth_noise, size=depth.shape)
        if rng is not None and cfg.scalar_noise > 0:
            scalars = scalars + rng.normal(0.0, cfg.scalar_noise, size=scalars.shape)
        vr, us = cfg.vel_range, cfg.ultrasonic_max
        features = np.concatenate(
            [
                two_hot(scalars[0:2], -vr, vr).reshape(-1),
                two_hot(scalars[2:5], 0.0, us).reshape(-1),
                two_hot(scalars[5:6], -math.pi, math.pi).reshape(-1),
            ]
        )
        return {"depth": np.clip(depth, 0.0, 1.0).astype(np.float32), "features": features}

    def observe(self, state: DroneState, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        return self.encode(self.world.depth(state), self.scalars(state), rng)
