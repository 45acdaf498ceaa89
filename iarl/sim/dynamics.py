"""The quadrotor's inner loops and rigid-body integration, compiled (numba): the one hot loop of collection.

Every simulated frame integrates `physics_hz / 10` inner-loop ticks for the drone itself, and pi_ref's MPC
integrates four more roll-outs of its horizon on top (`iarl/expert/mpc.py`): in pure Python that was 0.4-0.5 ms
of a K-drone actor's 1.3 ms a frame (`iarl bench collection`). numba compiles the same arithmetic, in the same
order and in double precision, once per machine (`cache=True` keeps the machine code beside this file, or in
the user's cache when the package is read-only), so a 0.1 s step costs microseconds.

A drone's state travels as one float64 array of `STATE_SIZE`: the twelve `DroneState` fields in their order,
then the altitude loop's integral. `params` is `Drone.params(cfg)`'s array.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

STATE_SIZE = 13  # x y z vx vy vz roll pitch yaw roll_rate pitch_rate yaw_rate, altitude integral
GRAVITY = 9.81
# the order of `params`
(
    ATT_KP,
    ATT_KD,
    YAW_KP,
    YAW_KD,
    ALT_KP,
    ALT_KD,
    ALT_KI,
    MAX_TILT,
    DRAG_LINEAR,
    DRAG_QUADRATIC,
    Z_REF,
    YAW_REF,
) = range(12)


@njit(cache=True, nogil=True)
def integrate(s: np.ndarray, pitch_cmd: float, roll_cmd: float, n: int, h: float, params: np.ndarray) -> None:
    """Advance the state `s` in place by `n` ticks of `h` seconds holding the (clipped) tilt commands."""
    limit = params[MAX_TILT]
    pitch_cmd = min(max(pitch_cmd, -limit), limit)
    roll_cmd = min(max(roll_cmd, -limit), limit)
    akp, akd, ykp, ykd = params[ATT_KP], params[ATT_KD], params[YAW_KP], params[YAW_KD]
    alt_kp, alt_kd, alt_ki = params[ALT_KP], params[ALT_KD], params[ALT_KI]
    c1, c2 = params[DRAG_LINEAR], params[DRAG_QUADRATIC]
    z_ref, yaw_ref = params[Z_REF], params[YAW_REF]
    x, y, z, vx, vy, vz = s[0], s[1], s[2], s[3], s[4], s[5]
    roll, pitch, yaw, p, q, r = s[6], s[7], s[8], s[9], s[10], s[11]
    integral = s[12]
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
        thrust = (GRAVITY + alt_kp * z_err - alt_kd * vz + alt_ki * integral) / max(cr * cp, 0.5)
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
    s[0], s[1], s[2], s[3], s[4], s[5] = x, y, z, vx, vy, vz
    s[6], s[7], s[8], s[9], s[10], s[11] = roll, pitch, yaw, p, q, r
    s[12] = integral


@njit(cache=True, nogil=True)
def horizon_responses(
    start: np.ndarray, horizon: int, command: float, n: int, h: float, params: np.ndarray
) -> np.ndarray:
    """World (x, y) after each of `horizon` decision periods, for the zero-command roll-out (row 0) and for
    the roll-outs with `command` (radians, on pitch and roll together) at period j only (row j + 1): the
    MPC's baseline and finite-difference Jacobian in one call. `start` is not modified."""
    out = np.empty((horizon + 1, horizon, 2))
    s = np.empty(STATE_SIZE)
    for row in range(horizon + 1):
        s[:] = start
        for k in range(horizon):
            u = command if k == row - 1 else 0.0
            integrate(s, u, u, n, h, params)
            out[row, k, 0] = s[0]
            out[row, k, 1] = s[1]
    return out
