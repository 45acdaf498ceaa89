"""What the real-drone actor knows of its vehicle: the latest of each MAVLink stream, written by MAVSDK's
callback threads (`Telemetry`), and the typed copy of all of it at one instant that the actor's states read
(`Snapshot`). docs/architecture.md, "Real drones".
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

# DISTANCE_SENSOR orientation (MAV_SENSOR_ORIENTATION) -> index in the simulation's (left, front, right) ranges
US_ORIENTATION = {6: 0, 0: 1, 2: 2}  # YAW_270, NONE, YAW_90
US_NAMES = ("left (orientation 270, MAV_SENSOR_ROTATION_YAW_270)", "front (orientation 0, NONE)",
            "right (orientation 90, MAV_SENSOR_ROTATION_YAW_90)")  # fmt: skip


@dataclass(frozen=True)
class Snapshot:
    """Every stream of the vehicle at one instant, each with the monotonic time it last arrived (-inf: never)."""

    mode: str  # PX4's mode from HEARTBEAT (1 Hz on PX4)
    hb_t: float
    armed: bool
    in_air: bool
    pos: tuple[float, float, float, float, float, float]  # north, east, down, v_north, v_east, v_down
    pos_t: float
    att: tuple[float, float, float]  # roll, pitch, yaw (radians, FRD / NED)
    att_t: float
    rc: dict[int, int]  # channel -> PWM (a copy)
    rc_t: float
    ranges: tuple[float, float, float]  # metres: left, front, right
    ranges_t: tuple[float, float, float]

    @property
    def north(self) -> float:
        return self.pos[0]

    @property
    def east(self) -> float:
        return self.pos[1]

    @property
    def down(self) -> float:
        return self.pos[2]

    @property
    def v_down(self) -> float:
        return self.pos[5]

    @property
    def altitude(self) -> float:
        """Metres above the local origin (home)."""
        return -self.pos[2]

    @property
    def link_t(self) -> float:
        """When anything last came from the vehicle (any of its streams)."""
        return max(self.hb_t, self.pos_t, self.att_t, self.rc_t, *self.ranges_t)


@dataclass
class Telemetry:
    """The latest of each stream with the monotonic time it arrived; written by MAVSDK's callback threads."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    mode: str = "UNKNOWN"  # from HEARTBEAT (PX4: 1 Hz)
    hb_t: float = -math.inf
    armed: bool = False
    in_air: bool = False
    pos: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # north, east, down, v_north, v_east, v_down
    pos_t: float = -math.inf
    att: tuple = (0.0, 0.0, 0.0)  # roll, pitch, yaw (radians, FRD / NED)
    att_t: float = -math.inf
    rc: dict = field(default_factory=dict)  # channel -> PWM
    rc_t: float = -math.inf
    ranges: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    ranges_t: list = field(default_factory=lambda: [-math.inf] * 3)
    other_orientations: set = field(default_factory=set)  # DISTANCE_SENSORs of orientations not used
    on_rc_hook: Callable[[dict, float], None] | None = None
    on_mode_hook: Callable[[str], None] | None = None  # a new mode in HEARTBEAT, on MAVSDK's thread
    rc_arrivals: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))

    def snapshot(self) -> Snapshot:
        with self.lock:
            return Snapshot(
                mode=self.mode,
                hb_t=self.hb_t,
                armed=self.armed,
                in_air=self.in_air,
                pos=tuple(self.pos),
                pos_t=self.pos_t,
                att=tuple(self.att),
                att_t=self.att_t,
                rc=dict(self.rc),
                rc_t=self.rc_t,
                ranges=tuple(self.ranges),
                ranges_t=tuple(self.ranges_t),
            )

    def link_t(self) -> float:
        """When anything last came from the vehicle (any of the streams below)."""
        with self.lock:
            return max(self.hb_t, self.pos_t, self.att_t, self.rc_t, *self.ranges_t)

    def on_heartbeat(self, msg: Any, _ud: Any = None) -> None:
        from iarl.mavlink import px4

        f = json.loads(msg.fields_json)
        if (
            msg.component_id != 1 or int(f.get("autopilot", 8)) == 8
        ):  # the autopilot's, not a camera's or a GCS's
            return
        mode = px4.mode_name(int(f.get("custom_mode", 0)))
        with self.lock:
            changed, self.mode = mode != self.mode, mode
            self.armed = bool(int(f.get("base_mode", 0)) & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
            self.hb_t = time.monotonic()
        if changed and self.on_mode_hook is not None:
            self.on_mode_hook(mode)

    def on_in_air(self, in_air: Any, _ud: Any = None) -> None:
        self.in_air = bool(in_air)

    def on_position_velocity(self, pv: Any, _ud: Any = None) -> None:
        p, v = pv.position, pv.velocity
        with self.lock:
            self.pos = (p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)
            self.pos_t = time.monotonic()

    def on_attitude(self, e: Any, _ud: Any = None) -> None:
        with self.lock:
            self.att = (math.radians(e.roll_deg), math.radians(e.pitch_deg), math.radians(e.yaw_deg))
            self.att_t = time.monotonic()

    def on_rc(self, msg: Any, _ud: Any = None) -> None:
        f = json.loads(msg.fields_json)
        n = int(f.get("chancount", 18)) or 18
        rc = {ch: int(f.get(f"chan{ch}_raw", 0)) for ch in range(1, min(n, 18) + 1)}
        now = time.monotonic()
        with self.lock:
            self.rc, self.rc_t = rc, now
            self.rc_arrivals.append(now)
        if self.on_rc_hook is not None:
            self.on_rc_hook(rc, now)  # the take-over guard sees the switch here, not at the next tick

    def rc_hz(self, n: int, since: float = -math.inf) -> float | None:
        """The rate of the last `n` RC_CHANNELS that arrived after `since` (None until there are as many)."""
        with self.lock:
            t = [x for x in self.rc_arrivals if x > since][-n:]
        if len(t) < n or t[-1] <= t[0]:
            return None
        return (len(t) - 1) / (t[-1] - t[0])

    def on_distance(self, msg: Any, _ud: Any = None) -> None:
        f = json.loads(msg.fields_json)
        orientation = int(f.get("orientation", -1))
        i = US_ORIENTATION.get(orientation)
        with self.lock:
            if i is None:
                self.other_orientations.add(orientation)
                return
            self.ranges[i] = float(f.get("current_distance", 0)) / 100.0
            self.ranges_t[i] = time.monotonic()
