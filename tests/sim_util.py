"""Hand-made scenes for the tests of the simulator and the expert."""

from __future__ import annotations

import math

import numpy as np

from iarl.sim import scenarios as scen

HEADING_Y = math.pi / 2  # the task's heading: +y; forward = +y, right = +x, left = -x


def obstacles(*rows: tuple) -> scen.Obstacles:
    """Obstacles from rows (kind, x, y, yaw, hx, hy, radius, height); no rows, an empty scene."""
    cols = list(zip(*rows, strict=True)) if rows else [()] * 8
    return scen.Obstacles(
        kind=np.array(cols[0], dtype=np.int64),
        **{
            name: np.array(col, dtype=np.float64)
            for name, col in zip(("x", "y", "yaw", "hx", "hy", "radius", "height"), cols[1:], strict=True)
        },
    )
