"""The PyBullet world: arena, obstacles, contact queries, the depth camera and the ultrasonic rays.

One PyBullet client in DIRECT mode per world. The drone is a sphere of its radius for contact queries; its
pose is set from `drone.py`'s integration before each query. PyBullet draws a visual sphere from the collision
shape, but the camera sits inside it, so the depth image never shows the drone's own frame.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from iarl.config import DEPTH_H, DEPTH_W, SimConfig
from iarl.sim.bullet import pb, quiet_stdout
from iarl.sim.drone import DroneState
from iarl.sim.scenarios import Obstacles

_FLOOR_HALF = 30.0


def camera_vertical_fov(hfov_deg: float, width: int = DEPTH_W, height: int = DEPTH_H) -> float:
    """PyBullet's projection takes the vertical FOV; derive it from the horizontal one and the aspect."""
    return math.degrees(2.0 * math.atan(math.tan(math.radians(hfov_deg) / 2.0) * height / width))


def body_axes(
    state: DroneState,
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    """World-frame forward, right and up axes of the tilted body (same convention as the dynamics)."""
    cy, sy = math.cos(state.yaw), math.sin(state.yaw)
    cr, sr, cp, sp = math.cos(state.roll), math.sin(state.roll), math.cos(state.pitch), math.sin(state.pitch)
    f, r = (cy, sy), (sy, -cy)
    up = (sp * cr * f[0] + sr * r[0], sp * cr * f[1] + sr * r[1], cp * cr)
    fwd = (cp * f[0], cp * f[1], -sp)
    right = (  # fwd x up
        fwd[1] * up[2] - fwd[2] * up[1],
        fwd[2] * up[0] - fwd[0] * up[2],
        fwd[0] * up[1] - fwd[1] * up[0],
    )
    return fwd, right, up


class World:
    CAMERA_FORWARD_OFFSET = 0.10  # the camera sits at the front of the frame

    def __init__(self, cfg: SimConfig | None = None) -> None:
        self.cfg = cfg or SimConfig()
        with quiet_stdout():
            self.client = pb.connect(pb.DIRECT)
        pb.setGravity(0, 0, 0, physicsClientId=self.client)
        self._obstacle_ids: list[int] = []
        c = self.client
        floor_col = pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=[_FLOOR_HALF, _FLOOR_HALF, 0.05], physicsClientId=c
        )
        floor_vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=[_FLOOR_HALF, _FLOOR_HALF, 0.05], physicsClientId=c
        )
        self.floor_id = pb.createMultiBody(0, floor_col, floor_vis, [5.0, 5.0, -0.05], physicsClientId=c)
        sphere = pb.createCollisionShape(pb.GEOM_SPHERE, radius=self.cfg.drone_radius, physicsClientId=c)
        # mass > 0 so PyBullet computes its contacts with the static obstacles; gravity is off and the pose is
        # always set from our own integration, so the solver never moves it
        self.drone_id = pb.createMultiBody(
            self.cfg.mass, sphere, -1, [5.0, -1.0, self.cfg.height], physicsClientId=c
        )
        self._projection = pb.computeProjectionMatrixFOV(
            fov=camera_vertical_fov(self.cfg.hfov_deg),
            aspect=DEPTH_W / DEPTH_H,
            nearVal=self.cfg.depth_near,
            farVal=self.cfg.depth_max,
            physicsClientId=c,
        )

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __del__(self) -> None:  # best effort; PyBullet clients are a process-wide resource
        with contextlib.suppress(Exception):
            self.close()

    def load(self, geom: Obstacles) -> None:
        """Replace the obstacles (including the side walls) with `geom`'s."""
        c = self.client
        for body in self._obstacle_ids:
            pb.removeBody(body, physicsClientId=c)
        self._obstacle_ids = []
        for i in range(len(geom)):
            h = float(geom.height[i])
            if geom.radius[i] > 0:
                col = pb.createCollisionShape(
                    pb.GEOM_CYLINDER, radius=float(geom.radius[i]), height=h, physicsClientId=c
                )
                vis = pb.createVisualShape(
                    pb.GEOM_CYLINDER, radius=float(geom.radius[i]), length=h, physicsClientId=c
                )
            else:
                half = [float(geom.hx[i]), float(geom.hy[i]), h / 2]
                col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
                vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
            orn = pb.getQuaternionFromEuler([0, 0, float(geom.yaw[i])])
            pos = [float(geom.x[i]), float(geom.y[i]), h / 2]
            self._obstacle_ids.append(pb.createMultiBody(0, col, vis, pos, orn, physicsClientId=c))

    def place_drone(self, x: float, y: float, z: float) -> None:
        pb.resetBasePositionAndOrientation(
            self.drone_id, [x, y, z], [0, 0, 0, 1], physicsClientId=self.client
        )

    def in_contact(self, x: float, y: float, z: float) -> bool:
        """Any contact between the drone and an obstacle, a wall or the floor at this position."""
        c = self.client
        pb.resetBasePositionAndOrientation(self.drone_id, [x, y, z], [0, 0, 0, 1], physicsClientId=c)
        pb.performCollisionDetection(physicsClientId=c)
        return len(pb.getContactPoints(bodyA=self.drone_id, physicsClientId=c)) > 0

    def depth(self, state: DroneState) -> np.ndarray:
        """Planar depth in metres, (H, W) float32, clipped at `depth_max`."""
        self.place_drone(state.x, state.y, state.z)  # its sphere is rendered: unseen only from inside
        fwd, _, up = body_axes(state)
        off = self.CAMERA_FORWARD_OFFSET
        eye = [state.x + fwd[0] * off, state.y + fwd[1] * off, state.z + fwd[2] * off]
        target = [eye[0] + fwd[0], eye[1] + fwd[1], eye[2] + fwd[2]]
        view = pb.computeViewMatrix(eye, target, up, physicsClientId=self.client)
        _, _, _, zbuf, _ = pb.getCameraImage(
            DEPTH_W,
            DEPTH_H,
            view,
            self._projection,
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        near, far = self.cfg.depth_near, self.cfg.depth_max
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(DEPTH_H, DEPTH_W)
        return (far * near / (far - (far - near) * zbuf)).clip(near, far).astype(np.float32)

    ULTRASONIC_ANGLES = (-math.pi / 2, 0.0, math.pi / 2)  # left, front, right of the heading (+ to the right)

    def ultrasonic(self, state: DroneState) -> np.ndarray:
        """Ranges (m) left, front, right from the frame's edge, horizontal in the heading frame."""
        return self.ranges(state, self.ULTRASONIC_ANGLES)

    def ranges(self, state: DroneState, angles: tuple[float, ...] | np.ndarray) -> np.ndarray:
        """Horizontal ray ranges (m) from the frame's edge, capped at `ultrasonic_max`, at `angles` (rad from the
        heading, + to the right)."""
        self.place_drone(state.x, state.y, state.z)  # else its own sphere, left at an old pose, blocks rays
        rad, rng = self.cfg.drone_radius, self.cfg.ultrasonic_max
        dirs = [(math.cos(state.yaw - a), math.sin(state.yaw - a)) for a in angles]
        starts = [[state.x + dx * rad, state.y + dy * rad, state.z] for dx, dy in dirs]
        ends = [[s[0] + dx * rng, s[1] + dy * rng, s[2]] for s, (dx, dy) in zip(starts, dirs, strict=True)]
        hits = pb.rayTestBatch(starts, ends, physicsClientId=self.client)
        return np.array([h[2] * rng if h[0] >= 0 else rng for h in hits], dtype=np.float32)
