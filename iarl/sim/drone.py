"""Quadrotor dynamics and its inner control loops (paper section 4.1).

The policy commands pitch and roll; an attitude loop, an altitude-hold loop and a yaw-hold loop run at
`physics_hz` (>= 240 Hz) between the 10 Hz decisions, as on the real drone. The rigid-body integration is
done here rather than by PyBullet's solver (as gym-pybullet-drones' explicit-dynamics mode does): the
drone's only contacts end the episode, so the world is used for contact queries and rendering only, and
one 0.1 s step costs a few hundred microseconds instead of 24 solver steps. Pure Python floats on purpose:
numpy's per-call overhead is larger than the arithmetic at these sizes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from iarl.config import SimConfig

GRAVITY = 9.81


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

    def reset(self, x: float, y: float, z: float | None = None, yaw: float | None = None) -> None:
        cfg = self.cfg
        self.s = DroneState(
            x=x, y=y, z=cfg.height if z is None else z, yaw=cfg.heading if yaw is None else yaw
        )
        self._alt_integral = 0.0

    def step(self, pitch_cmd: float, roll_cmd: float, substeps: int | None = None) -> None:
        """Advance `substeps` inner-loop ticks (default: one decision period) holding the commands."""
        cfg = self.cfg
        s = self.s
        h = self.h
        n = self.substeps if substeps is None else substeps
        limit = cfg.max_tilt
        pitch_cmd = min(max(pitch_cmd, -limit), limit)
        roll_cmd = min(max(roll_cmd, -limit), limit)
        c1, c2 = cfg.drag_linear, cfg.drag_quadratic
        z_ref, yaw_ref = cfg.height, cfg.heading
        x, y, z, vx, vy, vz = s.x, s.y, s.z, s.vx, s.vy, s.vz
        roll, pitch, yaw = s.roll, s.pitch, s.yaw
        p, q, r = s.roll_rate, s.pitch_rate, s.yaw_rate
        integral = self._alt_integral
        akp, akd, ykp, ykd = self.ATT_KP, self.ATT_KD, self.YAW_KP, self.YAW_KD
        for _ in range(n):
            # inner attitude and yaw loops: angular acceleration commanded by PD on the angle error
            p += (akp * (roll_cmd - roll) - akd * p) * h
            q += (akp * (pitch_cmd - pitch) - akd * q) * h
            r += (ykp * (yaw_ref - yaw) - ykd * r) * h
            roll += p * h
            pitch += q * h
            yaw += r * h
            # altitude hold: collective thrust (as acceleration) from a PID on height, tilt-compensated
            cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
            z_err = z_ref - z
            integral += z_err * h
            thrust = (GRAVITY + self.ALT_KP * z_err - self.ALT_KD * vz + self.ALT_KI * integral) / max(
                cr * cp, 0.5
            )
            thrust = min(max(thrust, 0.0), 2.0 * GRAVITY)
            # thrust along the body's up axis, written in the heading frame (forward f, right r, up z)
            a_fwd, a_right, a_up = thrust * sp * cr, thrust * sr, thrust * cp * cr
            cy, sy = math.cos(yaw), math.sin(yaw)
            speed = math.sqrt(vx * vx + vy * vy + vz * vz)
            drag = c1 + c2 * speed
            ax = a_fwd * cy + a_right * sy - drag * vx
            ay = a_fwd * sy - a_right * cy - drag * vy
            az = a_up - GRAVITY - drag * vz
            vx += ax * h
            vy += ay * h
            vz += az * h
            x += vx * h
            y += vy * h
            z += vz * h
        s.x, s.y, s.z, s.vx, s.vy, s.vz = x, y, z, vx, vy, vz
        s.roll, s.pitch, s.yaw = roll, pitch, yaw
        s.roll_rate, s.pitch_rate, s.yaw_rate = p, q, r
        self._alt_integral = integral

    def body_velocity(self) -> tuple[float, float]:
        """(forward, right) velocity in the body's heading frame."""
        s = self.s
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        return s.vx * cy + s.vy * sy, s.vx * sy - s.vy * cy
