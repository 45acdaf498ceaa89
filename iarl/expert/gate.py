"""The intervention model G(s) at run time (supplement, "Details of The Expert Simulation"): its features
(roll, pitch, body velocity and the top-10 nearest obstacles) and the fitted XGBoost model, loaded from
XGBoost's own JSON format (never pickle). The simulated pilot whose take-overs label G's data lives in
`iarl.expert.pilot`; collecting and fitting in `iarl.expert.gate_fit`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from iarl.config import ExpertConfig
from iarl.sim import scenarios as scen
from iarl.sim.drone import DroneState

N_STATE_FEATURES = 4  # roll, pitch, body velocity forward and right


def n_features(ecfg: ExpertConfig | None = None) -> int:
    return N_STATE_FEATURES + 3 * (ecfg or ExpertConfig()).n_nearest


def gate_features(state: DroneState, geom: scen.Obstacles, n_nearest: int = 10) -> np.ndarray:
    """The paper's features: roll, pitch, body velocity, and the top-`n_nearest` obstacles as (type,
    closest point forward, closest point right) in the body frame, nearest first; missing ones are NaN,
    which XGBoost treats as missing."""
    cy, sy = math.cos(state.yaw), math.sin(state.yaw)
    qx, qy, dist = geom.closest_points(state.x, state.y)
    order = np.argsort(dist, kind="stable")[:n_nearest]
    dx, dy = qx[order] - state.x, qy[order] - state.y
    out = np.full(N_STATE_FEATURES + 3 * n_nearest, np.nan, dtype=np.float32)
    out[0:4] = state.roll, state.pitch, state.vx * cy + state.vy * sy, state.vx * sy - state.vy * cy
    k = len(order)
    obstacles = out[4 : 4 + 3 * k].reshape(k, 3)
    obstacles[:, 0] = geom.kind[order]
    obstacles[:, 1] = dx * cy + dy * sy
    obstacles[:, 2] = dx * sy - dy * cy
    return out


class GateModel:
    """G(s) loaded from XGBoost JSON: probability that the pilot intervenes."""

    def __init__(self, path: Path | str) -> None:
        import xgboost as xgb

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"gate model {path} not found: run `iarl gate fit --out {path}`")
        self.path = path
        self.booster = xgb.Booster(model_file=str(path))
        self.booster.set_param({"nthread": 1})

    def prob(self, features: np.ndarray) -> float:
        return float(self.booster.inplace_predict(features.reshape(1, -1))[0])

    def probs(self, features: np.ndarray) -> np.ndarray:
        return np.asarray(self.booster.inplace_predict(features))
