"""A PX4-like multicopter that speaks MAVLink 2 (through pymavlink), flown by the project's own physics.

Enough of the protocol for MAVSDK to find an autopilot, read its telemetry and parameters, arm it, start and
stop offboard attitude control and switch modes:

- out: HEARTBEAT (MAV_AUTOPILOT_PX4, PX4 custom modes, armed flag), SYS_STATUS, EXTENDED_SYS_STATE,
  ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, HOME_POSITION, DISTANCE_SENSOR
  (ultrasonic left / front / right), RC_CHANNELS (the safety pilot's sticks), PARAM_VALUE, COMMAND_ACK,
  AUTOPILOT_VERSION, PING replies;
- in: COMMAND_LONG (arm/disarm, DO_SET_MODE, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL, autopilot capabilities),
  PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET (INT32 parameters byte-wise in the float, as PX4),
  SET_ATTITUDE_TARGET (roll, pitch and yaw from the quaternion; thrust read like ALTCTL's throttle stick:
  above hover climbs, below sinks).

PX4 behaviours kept because the actor's safety depends on them: OFFBOARD is refused unless a setpoint arrived
in the last 0.5 s, whether DO_SET_MODE or the pilot's mode switch asks for it (PX4 stays in its mode; the switch
sits in the Offboard slot and, as PX4 acts on a change of slot only, the companion must then command Offboard);
in OFFBOARD a setpoint stream silent for COM_OF_LOSS_T seconds falls back to HOLD; the pilot's modes fly the
sticks; RC_CHANNELS is a periodic stream like every other (a moved switch shows in the next message, not at
once), at 10 Hz until SET_MESSAGE_INTERVAL asks for another rate. The physics is `iarl.sim.drone.Drone` (attitude, altitude and yaw loops at
240 Hz) and `iarl.sim.world.World` (contacts, ultrasonic rays, depth camera) in the simulation's frame;
`iarl.mavlink.frames` converts to NED/FRD on the wire. Transport-free: the caller passes `send(bytes)`,
feeds received datagrams to `receive` and calls `tick` often.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mav

from iarl.config import SimConfig
from iarl.mavlink import frames, px4
from iarl.sim.drone import Drone, DroneState

PHYSICS_HZ = 40  # Drone's 240 Hz inner loops in blocks of 6
HOME = (47.397742, 8.545594, 488.0)  # lat, lon (deg), AMSL altitude (m): PX4 SITL's default home
EARTH_R = 6_378_137.0
# telemetry rates (Hz); HEARTBEAT at PX4's 1 Hz, strictly periodic as PX4's stream (a mode change waits for
# the next one), so an actor must read the pilot's switch from RC_CHANNELS to see a take-over in time
RATES = {
    "heartbeat": 1.0,
    "sys_status": 1.0,
    "extended_sys_state": 2.0,
    "attitude": 20.0,
    "local_position": 20.0,
    "global_position": 5.0,
    "home": 0.5,
    "distance": 10.0,
    "rc": 10.0,
}
OFFBOARD_SIGNAL_S = 0.5  # a setpoint this recent is needed to enter OFFBOARD
# SET_MESSAGE_INTERVAL's message ids -> the streams of RATES (HEARTBEAT stays at its rate: PX4's is fixed)
STREAM_OF_MSG_ID = {
    mav.MAVLINK_MSG_ID_SYS_STATUS: "sys_status",
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "extended_sys_state",
    mav.MAVLINK_MSG_ID_ATTITUDE: "attitude",
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "local_position",
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "global_position",
    mav.MAVLINK_MSG_ID_HOME_POSITION: "home",
    mav.MAVLINK_MSG_ID_DISTANCE_SENSOR: "distance",
    mav.MAVLINK_MSG_ID_RC_CHANNELS: "rc",
}
US_MIN_CM = 2
ULTRASONIC = (
    (mav.MAV_SENSOR_ROTATION_YAW_270, 0),
    (mav.MAV_SENSOR_ROTATION_NONE, 1),
    (mav.MAV_SENSOR_ROTATION_YAW_90, 2),
)
ORIENTATION_DEG = {
    mav.MAV_SENSOR_ROTATION_YAW_270: 270,
    mav.MAV_SENSOR_ROTATION_NONE: 0,
    mav.MAV_SENSOR_ROTATION_YAW_90: 90,
}


# the emulated radio's mode switch: RC_MAP_FLTMODE = 5, a slot for each mode the pilot or the actor uses
MODE_SWITCH = px4.ModeSwitch(
    channel=5, slots=("POSCTL", "STABILIZED", "MANUAL", "ALTCTL", "HOLD", "OFFBOARD")
)


def default_params(
    stick: px4.StickMap,
    hover_thrust: float = 0.5,
    offboard_loss_s: float = 1.0,
    mode_switch: px4.ModeSwitch = MODE_SWITCH,
) -> dict:
    """name -> (value, MAV_PARAM_TYPE) of the parameters the emulator serves."""
    p: dict[str, tuple[float, int]] = {}
    for ch in range(1, 9):
        cal = {
            stick.roll_channel: stick.roll,
            stick.pitch_channel: stick.pitch,
            mode_switch.channel: mode_switch.cal,
        }.get(ch, px4.RcChannel())
        for field, name in px4.rc_param_names(ch).items():
            p[name] = (float(getattr(cal, field)), mav.MAV_PARAM_TYPE_REAL32)
    for name, ch in (
        ("RC_MAP_ROLL", stick.roll_channel),
        ("RC_MAP_PITCH", stick.pitch_channel),
        ("RC_MAP_THROTTLE", 3),
        ("RC_MAP_YAW", 4),
        ("RC_MAP_FLTMODE", mode_switch.channel),
        ("RC_MAP_OFFB_SW", mode_switch.offboard_channel),
    ):
        p[name] = (ch, mav.MAV_PARAM_TYPE_INT32)
    for i, mode in enumerate(mode_switch.slots, 1):
        value = -1 if mode is None else px4.FLTMODE_OF_NAME[mode]
        p[f"COM_FLTMODE{i}"] = (value, mav.MAV_PARAM_TYPE_INT32)
    p["RC_OFFB_TH"] = (mode_switch.offboard_th, mav.MAV_PARAM_TYPE_REAL32)
    p["MPC_THR_HOVER"] = (hover_thrust, mav.MAV_PARAM_TYPE_REAL32)
    p["COM_OF_LOSS_T"] = (offboard_loss_s, mav.MAV_PARAM_TYPE_REAL32)
    return p


def _param_wire_value(value: float, ptype: int) -> float:
    """PX4 sends integer parameters byte-wise: the int32's bytes reinterpreted as the float field."""
    if ptype == mav.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _param_from_wire(value: float, ptype: int) -> float:
    if ptype == mav.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


class _Writer:
    def __init__(self, send: Callable[[bytes], None]) -> None:
        self.send = send

    def write(self, data: bytes) -> None:
        self.send(bytes(data))


@dataclasses.dataclass
class Setpoint:
    t: float
    roll: float  # FRD radians
    pitch: float
    yaw: float  # NED radians
    thrust: float  # 0..1


class EmulatedVehicle:
    def __init__(
        self,
        send: Callable[[bytes], None],
        *,
        sim: SimConfig | None = None,
        world: Any = None,
        start: tuple[float, float, float] | None = None,
        stick: px4.StickMap | None = None,
        start_mode: str = "POSCTL",
        max_tilt: float = 0.35,
        stick_tilt: float | None = None,
        hover_thrust: float = 0.5,
        max_climb: float = 1.0,
        offboard_loss_s: float = 1.0,
        wind: tuple[float, float] = (0.0, 0.0),
        heartbeat_hz: float = RATES["heartbeat"],
        on_event: Callable[[dict], None] | None = None,
        now: float = 0.0,
        system_id: int = 1,
        armed: bool = False,
        mode_switch: px4.ModeSwitch = MODE_SWITCH,
        ranges: tuple[int, ...] = (270, 0, 90),
        hidden_params: tuple[str, ...] = (),
        takeoff_on_arm: bool = True,
        rc_hz: float = RATES["rc"],
        fixed_rates: bool = False,
    ) -> None:
        """`start`: (x, y, yaw) in the simulation's frame, also the local NED origin (default the scene's
        start); `stick_tilt`: the tilt a full stick commands in the pilot's modes (default the simulation's
        0.1 rad, so a_ref means what the policy's action means); `wind`: a steady acceleration (east, north)
        in m/s^2; `on_event(dict)`: every mode change, setpoint, command and collision, for a flight record; `armed`:
        start armed and hovering, as after the pilot's take-off; `ranges`: the DISTANCE_SENSOR orientations
        fitted, as yaw degrees (270 left, 0 front, 90 right); `hidden_params`: parameters never answered (a
        read of them times out, as over a lossy link); `takeoff_on_arm`: an armed command puts the vehicle in a
        hover at the flight height at once (the default: the take-off is not emulated), or with False leaves it
        armed and idle on the ground, as PX4 before a take-off; `rc_hz`: the RC_CHANNELS rate at start (PX4's 10
        Hz); `fixed_rates`: SET_MESSAGE_INTERVAL is acknowledged but the rates stay (as a PX4 whose link has no
        room for more), else a requested interval is honoured, as PX4 does."""
        base = sim or SimConfig()
        self.stick = stick or px4.StickMap()
        self.stick_tilt = base.max_tilt if stick_tilt is None else stick_tilt
        self.cfg = dataclasses.replace(base, max_tilt=max_tilt)
        x0, y0, yaw0 = start if start is not None else (*base.start, base.heading)
        self.origin = (x0, y0, 0.0)
        self.drone = Drone(dataclasses.replace(self.cfg, heading=yaw0))
        self.drone.reset(x0, y0, z=0.0, yaw=yaw0)
        self._substeps = max(1, self.drone.substeps // max(1, round(PHYSICS_HZ * self.cfg.dt)))
        self.world = world
        self.hover_thrust, self.max_climb = hover_thrust, max_climb
        self.offboard_loss_s, self.wind = offboard_loss_s, wind
        self.mode_switch = mode_switch
        self.params = default_params(self.stick, hover_thrust, offboard_loss_s, mode_switch)
        for name in hidden_params:
            self.params.pop(name, None)
        self._param_names = list(self.params)
        self.range_orientations = tuple(ranges)
        self.takeoff_on_arm = takeoff_on_arm
        self.on_event = on_event or (lambda _e: None)
        self.mav = mav.MAVLink(_Writer(send), srcSystem=system_id, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.rates = dict(RATES, heartbeat=heartbeat_hz, rc=rc_hz)
        self.default_rates = dict(self.rates)
        self.fixed_rates = fixed_rates
        self._next = {name: now for name in self.rates}
        self.t_boot = now
        self.t_physics = now
        self.mode = start_mode
        self.armed = False
        self.crashed = False
        self.setpoint: Setpoint | None = None
        self.first_offboard: float | None = None
        self._offboard_since = now
        self.rc = {ch: 1500 for ch in range(1, 9)}
        if mode_switch.channel and start_mode in mode_switch.slots:
            self.rc[mode_switch.channel] = mode_switch.pwm_for(
                start_mode
            )  # the switch where the pilot left it
        self.landed = False  # armed on the ground after the pilot's landing
        self.z_ref = self.cfg.height
        self.yaw_ref = yaw0
        self.ranges = [4.0, 4.0, 4.0]
        self.counts: dict[str, int] = {}
        if armed:  # as if the pilot had armed and taken off: hovering at the flight height
            self.armed = True
            self.drone.s.z = self.cfg.height

    # --- state ----------------------------------------------------------------------------------------------
    @property
    def state(self) -> DroneState:
        return self.drone.s

    def ned(self) -> tuple[float, float, float, float, float, float]:
        """(north, east, down, v_north, v_east, v_down) relative to the local origin."""
        s = self.drone.s
        return s.y - self.origin[1], s.x - self.origin[0], -(s.z - self.origin[2]), s.vy, s.vx, -s.vz

    def attitude(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) FRD/NED radians."""
        s = self.drone.s
        return s.roll, -s.pitch, frames.yaw_sim_to_ned(s.yaw)

    def _ms(self, now: float) -> int:
        return int((now - self.t_boot) * 1000) & 0xFFFFFFFF

    def set_mode(self, name: str, now: float, by: str) -> None:
        if name == self.mode:
            return
        self.on_event({"type": "mode", "t": now, "from": self.mode, "to": name, "by": by})
        self.mode = name
        if name == "OFFBOARD":
            self._offboard_since = now  # the loss timer starts at the switch (a pilot's hand-back included)
            if self.first_offboard is None and self.offboard_signal(now):
                self.first_offboard = now
        # a mode change takes the current altitude and heading as the ones to hold
        self.z_ref = max(self.drone.s.z, 0.2) if self.armed else self.cfg.height
        self.yaw_ref = self.drone.s.yaw
        # no HEARTBEAT at once: PX4's heartbeat stream keeps its rate, the new mode shows in the next one

    def offboard_signal(self, now: float) -> bool:
        """A setpoint arrived in the last OFFBOARD_SIGNAL_S: PX4's condition for entering OFFBOARD."""
        return self.setpoint is not None and now - self.setpoint.t <= OFFBOARD_SIGNAL_S

    def pilot_switch(self, name: str, now: float) -> bool:
        """The pilot moves the mode switch to `name`'s slot: the next RC_CHANNELS shows it (the stream keeps its
        period, as PX4's), and the mode follows at once, as PX4 switches on a change of slot, except into
        OFFBOARD without a setpoint stream, which PX4 refuses ("offboard signal not available"): the switch
        stays in the Offboard slot and the mode where it was. False when refused."""
        sw = self.mode_switch
        if sw.channel and name in sw.slots:
            if sw.selected(self.rc) == name and self.mode != name:
                if name == "OFFBOARD":
                    return False  # no change of slot: PX4 does nothing
                # PX4 changes mode only on a change of slot: a pilot whose switch already sits there flicks
                # it to another of the pilot's modes
                name = next(m for m in sw.slots if m in px4.PILOT_MODES and m != name)
            self.rc[sw.channel] = sw.pwm_for(name)
        if name == "OFFBOARD" and self.mode != name and not self.offboard_signal(now):
            self.on_event(
                {"type": "rejected", "t": now, "mode": name, "by": "pilot", "why": "no setpoint stream"}
            )
            return False
        self.set_mode(name, now, "pilot")
        return True

    @property
    def in_air(self) -> bool:
        return self.armed and not self.landed and not self.crashed

    def land(self, now: float) -> None:
        """The pilot lands and stays armed (the landing itself is not emulated, as the take-off is not)."""
        s = self.drone.s
        s.z, s.vx, s.vy, s.vz = 0.0, 0.0, 0.0, 0.0
        self.landed = True
        self.on_event({"type": "landed", "t": now, "armed": self.armed})

    def set_sticks(self, a_ref: tuple[float, float] | None) -> None:
        """The pilot's right stick at (pitch, roll) in [-1, 1] (None: centred), as PWMs on the mapped channels."""
        p, r = (0.0, 0.0) if a_ref is None else a_ref
        self.rc[self.stick.pitch_channel] = self.stick.pitch.pwm(p)
        self.rc[self.stick.roll_channel] = self.stick.roll.pwm(r)  # in the next RC_CHANNELS, as on PX4

    def set_channel(self, channel: int, pwm: int) -> None:
        self.rc[channel] = int(pwm)

    # --- input ----------------------------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> None:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # a corrupt datagram: MAVLink links are lossy, drop it as PX4 does
            return
        for msg in msgs:
            kind = msg.get_type()
            self.counts[kind] = self.counts.get(kind, 0) + 1
            handler = getattr(self, f"_on_{kind.lower()}", None)
            if handler is not None:
                handler(msg, now)

    def _ack(self, msg: Any, result: int) -> None:
        self.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command_long(self, msg: Any, now: float) -> None:
        c = msg.command
        result = mav.MAV_RESULT_ACCEPTED
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = msg.param1 > 0.5
            if arm and self.crashed:
                result = mav.MAV_RESULT_DENIED
            elif arm != self.armed:
                self.armed = arm
                # armed and idle on the ground (landed) until a take-off that is not emulated, when asked
                self.landed = arm and not self.takeoff_on_arm
                s = self.drone.s
                # the pilot's take-off (or landing) is instantaneous: armed means hovering at flight height
                s.z = self.cfg.height if arm and self.takeoff_on_arm else 0.0
                s.vx = s.vy = s.vz = 0.0
                self.z_ref, self.yaw_ref = self.cfg.height, s.yaw
                self.drone._alt_integral = 0.0
                self.t_physics = now
                self.on_event({"type": "arm" if arm else "disarm", "t": now, "by": "command"})
        elif c == mav.MAV_CMD_DO_SET_MODE:
            name = px4.mode_of_set_mode(msg.param2, msg.param3) if int(msg.param1) & 1 else "UNKNOWN"
            if name == "UNKNOWN":
                result = mav.MAV_RESULT_DENIED
            elif name == "OFFBOARD" and not self.offboard_signal(now):
                result = mav.MAV_RESULT_TEMPORARILY_REJECTED  # PX4: "offboard signal not available"
                self.on_event(
                    {"type": "rejected", "t": now, "mode": name, "by": "command", "why": "no setpoint stream"}
                )
            else:
                self.set_mode(name, now, "command")
        elif c == mav.MAV_CMD_REQUEST_MESSAGE:
            if not self._send_requested(int(msg.param1), now):
                result = mav.MAV_RESULT_UNSUPPORTED
        elif c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_requested(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)
        elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._set_interval(int(msg.param1), float(msg.param2), now)
        else:
            result = mav.MAV_RESULT_UNSUPPORTED
        if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.on_event({"type": "interval", "t": now, "message": int(msg.param1), "us": float(msg.param2)})
        elif c != mav.MAV_CMD_REQUEST_MESSAGE:
            self.on_event(
                {
                    "type": "command",
                    "t": now,
                    "command": int(c),
                    "result": int(result),
                    "params": [msg.param1, msg.param2, msg.param3],
                }
            )
        self._ack(msg, result)

    def _set_interval(self, msg_id: int, interval_us: float, now: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL as PX4: interval in microseconds, 0 the default rate, -1 off (kept on
        here: the actor needs every stream); with `fixed_rates` acknowledged and ignored."""
        name = STREAM_OF_MSG_ID.get(msg_id)
        if name is None or self.fixed_rates or interval_us < 0:
            return
        hz = self.default_rates[name] if interval_us == 0 else 1e6 / max(interval_us, 1e3)  # at most 1 kHz
        self.rates[name] = hz
        self._next[name] = min(self._next[name], now + 1.0 / hz)

    def _send_requested(self, msg_id: int, now: float) -> bool:
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            )
            self.mav.autopilot_version_send(
                caps, (1 << 24) | (15 << 16), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1
            )
            return True
        if msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home()
            return True
        if msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send_extended()
            return True
        return False

    def _on_set_attitude_target(self, msg: Any, now: float) -> None:
        roll, pitch, yaw = frames.quaternion_to_euler(tuple(msg.q))
        ignore_attitude = bool(msg.type_mask & 128)
        thrust = float(msg.thrust) if not msg.type_mask & 64 else self.hover_thrust
        if not all(math.isfinite(v) for v in (roll, pitch, yaw, thrust)):
            return
        self.on_event(
            {
                "type": "setpoint",
                "t": now,
                "mode": self.mode,
                "roll": roll,
                "pitch": pitch,
                "yaw": yaw,
                "thrust": thrust,
                "ignore_attitude": ignore_attitude,
            }
        )
        if not ignore_attitude:
            self.setpoint = Setpoint(now, roll, pitch, yaw, thrust)
            if self.mode == "OFFBOARD" and self.first_offboard is None:
                self.first_offboard = now  # the pilot's switch to OFFBOARD counts once it is flown

    def _on_param_request_read(self, msg: Any, now: float) -> None:
        name = (
            msg.param_id
            if msg.param_index < 0
            else (self._param_names[msg.param_index] if msg.param_index < len(self._param_names) else None)
        )
        self.on_event({"type": "param_read", "t": now, "name": name, "answered": name in self.params})
        if name in self.params:
            self._send_param(name)  # a name it lacks: PX4 answers nothing (the reader times out)

    def _on_param_request_list(self, msg: Any, now: float) -> None:
        for name in self._param_names:
            self._send_param(name)

    def _on_param_set(self, msg: Any, now: float) -> None:
        if msg.param_id in self.params:
            ptype = self.params[msg.param_id][1]
            self.params[msg.param_id] = (_param_from_wire(msg.param_value, ptype), ptype)
            self._send_param(msg.param_id)

    def _on_ping(self, msg: Any, now: float) -> None:
        if msg.target_system == 0:  # a request: answer it as PX4 does
            self.mav.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())

    def _send_param(self, name: str) -> None:
        value, ptype = self.params[name]
        self.mav.param_value_send(
            name.encode(),
            _param_wire_value(value, ptype),
            ptype,
            len(self._param_names),
            self._param_names.index(name),
        )

    # --- physics ----------------------------------------------------------------------------------------------
    def _commands(self, now: float) -> tuple[float, float]:
        """(pitch, roll) commands in the simulation's frame for this physics block, by mode."""
        s = self.drone.s
        limit = self.stick_tilt
        fresh = self.setpoint is not None and self.setpoint.t >= self._offboard_since - OFFBOARD_SIGNAL_S
        if self.mode == "OFFBOARD" and fresh:  # a setpoint from before a hand-back is not flown
            sp = self.setpoint
            self.yaw_ref = frames.yaw_ned_to_sim(sp.yaw)
            # thrust as ALTCTL's throttle stick: hover holds, full climbs at max_climb
            climb = (sp.thrust - self.hover_thrust) / max(1.0 - self.hover_thrust, 1e-3) * self.max_climb
            self.z_ref = max(0.2, self.z_ref + max(-self.max_climb, min(self.max_climb, climb)) / PHYSICS_HZ)
            return -sp.pitch, sp.roll
        if self.mode in px4.PILOT_MODES:
            a = self.stick.a_ref(self.rc) or (0.0, 0.0)
            return a[0] * limit, a[1] * limit
        # HOLD and anything else: brake toward zero velocity (position hold, roughly)
        cy, sy = math.cos(s.yaw), math.sin(s.yaw)
        v_f, v_r = s.vx * cy + s.vy * sy, s.vx * sy - s.vy * cy
        return max(-limit, min(limit, -0.5 * v_f)), max(-limit, min(limit, -0.5 * v_r))

    def _physics(self, now: float) -> None:
        dt = 1.0 / PHYSICS_HZ
        if not self.in_air:
            self.t_physics = now
            return
        blocks = 0
        while self.t_physics + dt <= now and blocks < PHYSICS_HZ:  # catch up at most 1 s after a stall
            self.t_physics += dt
            blocks += 1
            last = max(self.setpoint.t if self.setpoint is not None else -math.inf, self._offboard_since)
            if self.mode == "OFFBOARD" and self.t_physics - last > self.offboard_loss_s:
                self.set_mode("HOLD", self.t_physics, "failsafe")  # PX4's offboard loss: COM_OF_LOSS_T
            pitch, roll = self._commands(self.t_physics)
            if self.drone.cfg.height != self.z_ref or self.drone.cfg.heading != self.yaw_ref:
                self.drone.cfg = dataclasses.replace(self.drone.cfg, height=self.z_ref, heading=self.yaw_ref)
            self.drone.step(pitch, roll, self._substeps)
            s = self.drone.s
            s.vx += self.wind[0] * dt
            s.vy += self.wind[1] * dt
            if self.world is not None and self.world.in_contact(s.x, s.y, s.z):
                self.crashed = True
                self.armed = False
                s.vx = s.vy = s.vz = 0.0
                self.on_event({"type": "collision", "t": self.t_physics, "x": s.x, "y": s.y})
                break
        if blocks == PHYSICS_HZ:
            self.t_physics = now

    # --- output -----------------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Advance the physics to `now` and send whatever telemetry is due."""
        self._physics(now)
        for name, hz in self.rates.items():
            if now >= self._next[name]:
                self._next[name] = max(self._next[name] + 1.0 / hz, now)
                getattr(self, f"_send_{name}")(now)

    def next_due(self) -> float:
        return min(min(self._next.values()), self.t_physics + 1.0 / PHYSICS_HZ)

    def _send_heartbeat(self, now: float) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        self.mav.heartbeat_send(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, px4.custom_mode(self.mode), status
        )

    def _send_sys_status(self, now: float) -> None:
        sensors = (
            mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS
            | mav.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        )
        self.mav.sys_status_send(sensors, sensors, sensors, 200, 16000, 1000, 90, 0, 0, 0, 0, 0, 0)

    def _send_extended(self) -> None:
        landed = mav.MAV_LANDED_STATE_IN_AIR if self.in_air else mav.MAV_LANDED_STATE_ON_GROUND
        self.mav.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, landed)

    def _send_extended_sys_state(self, now: float) -> None:
        self._send_extended()

    def _send_attitude(self, now: float) -> None:
        roll, pitch, yaw = self.attitude()
        s = self.drone.s
        ms = self._ms(now)
        self.mav.attitude_send(ms, roll, pitch, yaw, s.roll_rate, -s.pitch_rate, -s.yaw_rate)
        self.mav.attitude_quaternion_send(
            ms, *frames.euler_to_quaternion(roll, pitch, yaw), s.roll_rate, -s.pitch_rate, -s.yaw_rate
        )

    def _send_local_position(self, now: float) -> None:
        self.mav.local_position_ned_send(self._ms(now), *self.ned())

    def _latlon(self, north: float, east: float) -> tuple[int, int]:
        lat = HOME[0] + math.degrees(north / EARTH_R)
        lon = HOME[1] + math.degrees(east / (EARTH_R * math.cos(math.radians(HOME[0]))))
        return int(lat * 1e7), int(lon * 1e7)

    def _send_global_position(self, now: float) -> None:
        n, e, d, vn, ve, vd = self.ned()
        lat, lon = self._latlon(n, e)
        hdg = int(math.degrees(self.attitude()[2]) % 360 * 100)
        self.mav.global_position_int_send(
            self._ms(now),
            lat,
            lon,
            int((HOME[2] - d) * 1000),
            int(-d * 1000),
            int(vn * 100),
            int(ve * 100),
            int(vd * 100),
            hdg,
        )

    def _send_home(self, now: float | None = None) -> None:
        lat, lon = self._latlon(0.0, 0.0)
        self.mav.home_position_send(
            lat, lon, int(HOME[2] * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0
        )

    def _send_distance(self, now: float) -> None:
        if self.world is not None:
            self.ranges = [float(r) for r in self.world.ultrasonic(self.drone.s)]
        max_cm = int(self.cfg.ultrasonic_max * 100)
        for (orientation, sensor_id), r in zip(ULTRASONIC, self.ranges, strict=True):
            if ORIENTATION_DEG[orientation] not in self.range_orientations:
                continue  # not fitted on this drone
            cm = max(US_MIN_CM, min(max_cm, round(r * 100)))
            self.mav.distance_sensor_send(
                self._ms(now),
                US_MIN_CM,
                max_cm,
                cm,
                mav.MAV_DISTANCE_SENSOR_ULTRASOUND,
                sensor_id,
                orientation,
                0,
            )

    def _send_rc(self, now: float) -> None:
        ch = [self.rc.get(i, 0) for i in range(1, 19)]
        self.mav.rc_channels_send(self._ms(now), 8, *ch, 200)
