"""The simulation's frame against MAVLink's.

The simulation (iarl/sim) has x east, y north, z up, yaw counter-clockwise from +x (east), + pitch nose down
(flies forward) and + roll right side down (flies right). MAVLink's local frame is NED (north, east, down),
attitude is FRD with yaw clockwise from north and + pitch nose *up*. So north = y, east = x, down = -z,
yaw_ned = pi/2 - yaw_sim, pitch_frd = -pitch_sim, roll_frd = roll_sim. Angles in radians.
"""

from __future__ import annotations

import math

from iarl.sim.drone import DroneState


def wrap_pi(a: float) -> float:
    """An angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_sim_to_ned(yaw: float) -> float:
    return wrap_pi(math.pi / 2.0 - yaw)


def yaw_ned_to_sim(yaw: float) -> float:
    return wrap_pi(math.pi / 2.0 - yaw)


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the 3-2-1 (yaw, pitch, roll) rotation, MAVLink's order in SET_ATTITUDE_TARGET.q."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quaternion_to_euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a (w, x, y, z) quaternion (normalised first; a zero one is level)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-9:
        return 0.0, 0.0, 0.0
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def sim_state_from_ned(
    north: float,
    east: float,
    down: float,
    v_north: float,
    v_east: float,
    v_down: float,
    roll: float,
    pitch: float,
    yaw: float,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> DroneState:
    """A DroneState in the simulation's frame from NED telemetry; `origin` is where local (0, 0, 0) lies in it."""
    return DroneState(
        x=origin[0] + east,
        y=origin[1] + north,
        z=origin[2] - down,
        vx=v_east,
        vy=v_north,
        vz=-v_down,
        roll=roll,
        pitch=-pitch,
        yaw=yaw_ned_to_sim(yaw),
    )


def body_velocity_ned(v_north: float, v_east: float, yaw: float) -> tuple[float, float]:
    """(forward, right) velocity from NED velocity and the NED yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    return v_north * c + v_east * s, -v_north * s + v_east * c


def heading_offset_to_ned(forward: float, right: float, yaw: float) -> tuple[float, float]:
    """(north, east) of a point `forward` ahead and `right` of a heading `yaw` (NED)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return forward * c - right * s, forward * s + right * c


class EntryFrame:
    """Places a real flight in the simulation's frame, so the policy sees what it saw in training.

    The pose where the actor first took control (local NED position and yaw) becomes the simulation's start
    (`SimConfig.start`, heading `SimConfig.heading`): forward of the entry heading is the simulation's
    heading, right is its right, and the flight height is `SimConfig.height` at the entry altitude.
    """

    def __init__(
        self,
        north: float,
        east: float,
        down: float,
        yaw: float,
        start: tuple[float, float] = (5.0, -1.0),
        heading: float = math.pi / 2,
        height: float = 1.0,
    ) -> None:
        self.n0, self.e0, self.d0, self.yaw0 = north, east, down, yaw
        self.start, self.heading, self.height = start, heading, height

    def offset(self, north: float, east: float) -> tuple[float, float]:
        """(forward, right) of a local NED point from the entry point, in the entry heading's frame."""
        dn, de = north - self.n0, east - self.e0
        return body_velocity_ned(dn, de, self.yaw0)

    def point(self, forward: float, right: float) -> tuple[float, float]:
        """The simulation-frame (x, y) of a point `forward` / `right` of the entry point."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        return self.start[0] + forward * c + right * s, self.start[1] + forward * s - right * c

    def state(
        self,
        north: float,
        east: float,
        down: float,
        v_north: float,
        v_east: float,
        v_down: float,
        roll: float,
        pitch: float,
        yaw: float,
    ) -> DroneState:
        fwd, right = self.offset(north, east)
        x, y = self.point(fwd, right)
        v_f, v_r = body_velocity_ned(v_north, v_east, self.yaw0)
        c, s = math.cos(self.heading), math.sin(self.heading)
        return DroneState(
            x=x,
            y=y,
            z=self.height + (self.d0 - down),
            vx=v_f * c + v_r * s,
            vy=v_f * s - v_r * c,
            vz=-v_down,
            roll=roll,
            pitch=-pitch,
            yaw=wrap_pi(self.heading - (yaw - self.yaw0)),
        )
