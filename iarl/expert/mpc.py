"""The reference policy's small model-predictive controller.

Given the next three planned positions, choose the pitch/roll sequence that minimises the squared distance
between the drone model's predicted positions and those targets (supplement: "We applied the Model
Predictive Control to give mu_ref"); the first action is `a_ref`. The prediction uses the drone's own
dynamics (`drone.py`), so the expert plans with the true inner loops and drag. Positions are affine in the
commands to first order, so one baseline roll-out and one roll-out per horizon step (pitch and roll
perturbed together: they act on orthogonal axes) give the Jacobian, and a regularised least-squares solve
gives the commands.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from iarl.config import ExpertConfig, SimConfig
from iarl.sim.drone import Drone, DroneState

_PERTURB = 0.5  # in action units; the response is close to linear over the whole range


class MPC:
    def __init__(self, sim: SimConfig | None = None, ecfg: ExpertConfig | None = None) -> None:
        self.sim = sim or SimConfig()
        self.ecfg = ecfg or ExpertConfig()
        self.horizon = self.ecfg.mpc_horizon
        self._model = Drone(self.sim)

    def _rollout(self, start: DroneState, actions: np.ndarray) -> np.ndarray:
        """Positions (horizon, 2) in the heading frame (forward, right) after each 0.1 s step."""
        m = self._model
        m.s = replace(start)
        m._alt_integral = 0.0
        tilt = self.sim.max_tilt
        out = np.empty((len(actions), 2))
        for k, (pitch, roll) in enumerate(actions):
            m.step(float(pitch) * tilt, float(roll) * tilt)
            out[k] = m.s.x, m.s.y
        return out

    def solve(self, start: DroneState, targets: np.ndarray) -> np.ndarray:
        """Action sequence (horizon, 2) in [-1, 1] tracking `targets` (horizon, 2) world positions."""
        h = self.horizon
        cy, sy = np.cos(start.yaw), np.sin(start.yaw)
        to_heading = np.array([[cy, sy], [sy, -cy]])  # world (x, y) -> (forward, right)
        base = self._rollout(start, np.zeros((h, 2))) @ to_heading.T
        jac = np.zeros((h, h, 2))  # d position_k / d action_j, per axis (forward <- pitch, right <- roll)
        for j in range(h):
            actions = np.zeros((h, 2))
            actions[j] = _PERTURB
            jac[:, j, :] = (self._rollout(start, actions) @ to_heading.T - base) / _PERTURB
        err = np.asarray(targets, dtype=np.float64) @ to_heading.T - base
        lam = self.ecfg.mpc_input_weight
        u = np.empty((h, 2))
        for axis in range(2):
            a = jac[:, :, axis]
            u[:, axis] = np.linalg.solve(a.T @ a + lam * np.eye(h), a.T @ err[:, axis])
        return np.clip(u, -1.0, 1.0)

    def first_action(self, start: DroneState, targets: np.ndarray) -> np.ndarray:
        return self.solve(start, targets)[0].astype(np.float32)
