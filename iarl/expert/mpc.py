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

import math

import numpy as np
from numba import njit

from iarl.config import ExpertConfig, SimConfig
from iarl.sim import dynamics
from iarl.sim.drone import Drone, DroneState, pack_state

_PERTURB = 0.5  # in action units; the response is close to linear over the whole range


class MPC:
    def __init__(self, sim: SimConfig | None = None, ecfg: ExpertConfig | None = None) -> None:
        self.sim = sim or SimConfig()
        self.ecfg = ecfg or ExpertConfig()
        self.horizon = self.ecfg.mpc_horizon
        self._model = Drone(self.sim)

    def solve(self, start: DroneState, targets: np.ndarray) -> np.ndarray:
        """Action sequence (horizon, 2) in [-1, 1] tracking `targets` (horizon, 2) world positions."""
        m = self._model
        # the expert does not know the drone's altitude integral: its model starts from zero
        return _commands(
            pack_state(start),
            np.ascontiguousarray(targets, dtype=np.float64),
            self.horizon,
            _PERTURB,
            self.sim.max_tilt,
            self.ecfg.mpc_input_weight,
            m.substeps,
            m.h,
            m.params,
        )

    def first_action(self, start: DroneState, targets: np.ndarray) -> np.ndarray:
        return self.solve(start, targets)[0].astype(np.float32)


@njit(cache=True, nogil=True)
def _commands(
    start: np.ndarray,
    targets: np.ndarray,
    horizon: int,
    perturb: float,
    tilt: float,
    lam: float,
    n: int,
    h: float,
    params: np.ndarray,
) -> np.ndarray:
    """`MPC.solve`, compiled: the baseline and perturbed roll-outs, their Jacobian in the heading frame (forward
    <- pitch, right <- roll), and one regularised least-squares solve per axis."""
    cy, sy = math.cos(start[8]), math.sin(start[8])
    rollouts = dynamics.horizon_responses(start, horizon, perturb * tilt, n, h, params)
    # world (x, y) -> heading frame (forward, right)
    fwd = rollouts[:, :, 0] * cy + rollouts[:, :, 1] * sy
    right = rollouts[:, :, 0] * sy - rollouts[:, :, 1] * cy
    err_fwd = targets[:, 0] * cy + targets[:, 1] * sy - fwd[0]
    err_right = targets[:, 0] * sy - targets[:, 1] * cy - right[0]
    u = np.empty((horizon, 2))
    for axis in range(2):
        pos = fwd if axis == 0 else right
        err = err_fwd if axis == 0 else err_right
        jac = np.empty((horizon, horizon))  # d position_k / d action_j
        for k in range(horizon):
            for j in range(horizon):
                jac[k, j] = (pos[j + 1, k] - pos[0, k]) / perturb
        normal = jac.T @ jac + lam * np.eye(horizon)
        u[:, axis] = np.linalg.solve(normal, jac.T @ err)
    return np.minimum(np.maximum(u, -1.0), 1.0)


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the simulator's and the MPC's kernels now: a process that starts
    many others (`iarl up`, the image build) does it once, so its children load machine code instead of each
    compiling it for 10 s of CPU."""
    drone = Drone()
    drone.step(0.0, 0.0)
    MPC().solve(DroneState(), np.zeros((ExpertConfig().mpc_horizon, 2)))
