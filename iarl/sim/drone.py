"""Quadrotor dynamics and its inner control loops (paper section 4.1).

The policy commands pitch and roll; an attitude loop, an altitude-hold loop and a yaw-hold loop run at
`physics_hz` (>= 240 Hz) between the 10 Hz decisions, as on the real drone. The rigid-body integration is
done here rather than by PyBullet's solver (as gym-pybullet-drones' explicit-dynamics mode does): the
drone's only contacts end the episode, so the world is used for contact queries and rendering only, and
one 0.1 s step costs a few microseconds instead of 24 solver steps: the ticks themselves are compiled
(`iarl/sim/dynamics.py`); this class keeps the state in a `DroneState` for everyone who reads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from iarl.config import SimConfig
from iarl.sim import dynamics

GRAVITY = dynamics.GRAVITY


@dataclass
class DroneState:
    """Privileged state: never part of the agent's observation."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    roll: float = 0.0  # + tilts right: accelerates to the right of the heading
    pitch: float = 0.0  # + tilts nose down: accelerates forward
    yaw: float = 0.0  # heading, radians from world +x
    roll_rate: float = 0.0
    pitch_rate: float = 0.0
    yaw_rate: float = 0.0


def pack_state(s: DroneState, integral: float = 0.0, out: np.ndarray | None = None) -> np.ndarray:
    """The state as `dynamics`' array (its twelve fields in order, then the altitude loop's integral)."""
    out = np.empty(dynamics.STATE_SIZE) if out is None else out
    out[:] = (
        s.x, s.y, s.z, s.vx, s.vy, s.vz, s.roll, s.pitch, s.yaw, s.roll_rate, s.pitch_rate, s.yaw_rate, integral,
    )  # fmt: skip
    return out


class Drone:
    """A 1.6 kg quadrotor at fixed height and heading, driven by pitch/roll commands in radians."""

    # Attitude loop: second order, 25 rad/s natural frequency, damping 0.8 (settles in ~0.2 s).
    ATT_KP = 25.0**2
    ATT_KD = 2 * 0.8 * 25.0
    YAW_KP = 10.0**2
    YAW_KD = 2 * 0.9 * 10.0
    # Altitude hold: PID on z with a feed-forward of gravity over the tilt.
    ALT_KP = 16.0
    ALT_KD = 8.0
    ALT_KI = 4.0

    def __init__(self, cfg: SimConfig | None = None) -> None:
        self.cfg = cfg or SimConfig()
        self.substeps = max(1, round(self.cfg.dt * self.cfg.physics_hz))
        self.h = self.cfg.dt / self.substeps
        self.s = DroneState()
        self._alt_integral = 0.0
        self._buf = np.empty(dynamics.STATE_SIZE)

    @property
    def cfg(self) -> SimConfig:
        return self._cfg

    @cfg.setter
    def cfg(self, cfg: SimConfig) -> None:
        # a new height or heading set point (the SITL vehicle's, at each arming) changes the compiled loops' params
        self._cfg = cfg
        self.params = self.gains(cfg)

    def reset(self, x: float, y: float, z: float | None = None, yaw: float | None = None) -> None:
        cfg = self.cfg
        self.s = DroneState(
            x=x, y=y, z=cfg.height if z is None else z, yaw=cfg.heading if yaw is None else yaw
        )
        self._alt_integral = 0.0

    def step(self, pitch_cmd: float, roll_cmd: float, substeps: int | None = None) -> None:
        """Advance `substeps` inner-loop ticks (default: one decision period) holding the commands."""
        s, buf = self.s, self._buf
        pack_state(s, self._alt_integral, buf)
        dynamics.integrate(
            buf, pitch_cmd, roll_cmd, self.substeps if substeps is None else substeps, self.h, self.params
        )
        (
            s.x, s.y, s.z, s.vx, s.vy, s.vz, s.roll, s.pitch, s.yaw, s.roll_rate, s.pitch_rate, s.yaw_rate,
            self._alt_integral,
        ) = buf.tolist()  # fmt: skip

    @classmethod
    def gains(cls, cfg: SimConfig) -> np.ndarray:
        """The inner loops' gains, limits and set points in `dynamics`' order (its `params`)."""
        return np.array(
            [
                cls.ATT_KP, cls.ATT_KD, cls.YAW_KP, cls.YAW_KD, cls.ALT_KP, cls.ALT_KD, cls.ALT_KI,
                cfg.max_tilt, cfg.drag_linear, cfg.drag_quadratic, cfg.height, cfg.heading,
            ],
            dtype=np.float64,
        )  # fmt: skip

    def body_velocity(self) -> tuple[float, float]:
        """(forward, right) velocity in the body's heading frame."""
        s = self.s
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        return s.vx * cy + s.vy * sy, s.vx * sy - s.vy * cy
