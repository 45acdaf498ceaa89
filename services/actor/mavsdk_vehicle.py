"""The MAVSDK side of the real-drone actor: the exclusive connection, the parameters, the telemetry
subscriptions (feeding `services.actor.mavsdk_telemetry.Telemetry`), and the few messages it sends
(docs/architecture.md, "Real drones").

Nothing here blocks past a fraction of a second without looking at `stop` (SIGINT / SIGTERM): the autopilot
wait is cut into 0.25 s slices, parameter reads run in a worker thread the caller waits on in 0.1 s slices,
and commands go out through MavlinkDirect's asynchronous `send_command_async` (their acks come back on
MAVSDK's thread). Setpoints are SET_ATTITUDE_TARGET messages the actor sends itself, one per decision:
MAVSDK's Offboard plugin would keep re-sending the last setpoint at 20 Hz until its 1 Hz heartbeat shows the
pilot's mode, which is how tilted setpoints reached a vehicle the pilot had already taken.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

from services.actor.mavsdk_telemetry import Telemetry
from services.common import ServiceError

log = logging.getLogger("actor")

MAV_CMD_DO_SET_MODE, MAV_CMD_ARM_DISARM, MAV_CMD_SET_MESSAGE_INTERVAL = 176, 400, 511
MAV_RESULT = {
    0: "accepted",
    1: "temporarily rejected",
    2: "denied",
    3: "unsupported",
    4: "failed",
    5: "in progress",
}
RC_CHANNELS_ID = 65
RC_RATE_HZ = 20.0  # asked of the autopilot, so the pilot's switch is seen within 50 ms (PX4 streams 10 Hz)
RC_RATE_TRIES = 3  # SET_MESSAGE_INTERVAL for RC_CHANNELS, sent again while not accepted, at most this often
RC_RATE_RETRY_S = 3.0
OPTIONAL_WAIT_S = 0.5  # an optional parameter unanswered this long (and 3 round trips) is absent


class Interrupted(Exception):
    """SIGINT / SIGTERM during a wait."""


def wait_call(fn: Callable[[], Any], stop: threading.Event, what: str, timeout_s: float) -> Any:
    """Run a blocking MAVSDK call in a worker thread; return its result, re-raise its exception, raise
    Interrupted within 0.1 s of `stop`, or TimeoutError after `timeout_s` (the thread is left to MAVSDK)."""
    box: dict[str, Any] = {}

    def body() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001  (handed to the waiting thread)
            box["error"] = e

    t = threading.Thread(target=body, name=f"mavsdk-{what}", daemon=True)
    t.start()
    deadline = time.monotonic() + timeout_s
    while t.is_alive():
        if stop.is_set():
            raise Interrupted(what)
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: no answer within {timeout_s:.0f}s")
        t.join(0.1)
    if "error" in box:
        raise box["error"]
    return box.get("value")


class PortLock:
    """Exclusive use of the vehicle's connection by one actor on this machine.

    MAVSDK opens `udpin://` sockets with address reuse, so a second actor on the same port used to bind it too
    and both received (and answered) the vehicle. An abstract-namespace Unix socket named after the port is
    the lock (the kernel frees it when the process dies, however it dies); a plain bind of the UDP port, closed
    at once, finds any other program holding it."""

    def __init__(self, url: str) -> None:
        self.sock: socket.socket | None = None
        kind, _, rest = url.partition("://")
        if kind not in ("udpin", "udp", "serial", "tcpin"):
            return  # udpout / tcpout: this side binds nothing
        name = f"iarl-vehicle-{kind}-{rest}"
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            s.bind("\0" + name)
        except OSError:
            s.close()
            raise ServiceError(
                f"another iarl actor already uses the vehicle connection {url}: one actor per vehicle"
            ) from None
        self.sock = s
        if kind in ("udpin", "udp"):
            host, _, port = rest.rpartition(":")
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                probe.bind((host or "0.0.0.0", int(port)))
            except OSError as e:
                self.release()
                if e.errno == errno.EADDRINUSE:
                    raise ServiceError(f"UDP port {port} of {url} is in use by another program") from None
                raise ServiceError(f"cannot listen on {url}: {e.strerror}") from None
            except ValueError:
                self.release()
                raise ServiceError(f"{url!r} is not udpin://HOST:PORT") from None
            finally:
                probe.close()

    def release(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class Vehicle:
    """Connection, parameters, telemetry subscriptions, and the setpoints and commands the actor sends."""

    def __init__(self, args: argparse.Namespace, stop: threading.Event) -> None:
        try:
            import mavsdk
        except ImportError:
            raise ServiceError(
                "the MAVSDK backend needs the mavsdk package (4.x): pip install -c constraints.txt -e '.[drone]'"
            ) from None
        from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
        from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry as MavTelemetry

        self.stop, self.Message = stop, MavlinkMessage
        self._install_log(mavsdk, args.mavsdk_log)
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        result = self.mavsdk.add_any_connection(args.system_address)
        if result != ConnectionResult.SUCCESS:
            raise ServiceError(
                f"MAVSDK cannot open {args.system_address}: {result.name}; check the URL (udpin://HOST:PORT, serial:///dev/...:BAUD) and that the port is free"
            )
        deadline = time.monotonic() + args.connect_wait
        system = None
        try:
            while system is None:  # in slices, so SIGINT is honoured within 0.25 s
                if stop.is_set():
                    raise Interrupted("connect")
                if time.monotonic() > deadline:
                    raise ServiceError(
                        f"no autopilot heartbeat on {args.system_address} within {args.connect_wait:.0f}s: is the vehicle (or `iarl sitl`) sending there?"
                    )
                system = self.mavsdk.first_autopilot(0.25)
        except BaseException:
            self.mavsdk.destroy()
            raise
        self.system = system
        kind = system.autopilot_type().name
        if kind != "PX4":
            log.warning("the autopilot reports itself as %s: flight modes are read as PX4's", kind)
        self.sysid = 1
        self.tel = Telemetry()
        self.telemetry = MavTelemetry(system)
        self.param = Param(system)
        self.direct = MavlinkDirect(system)
        t = self.tel
        self.telemetry.subscribe_in_air(t.on_in_air)
        self.telemetry.subscribe_position_velocity_ned(t.on_position_velocity)
        self.telemetry.subscribe_attitude_euler(t.on_attitude)
        self.direct.subscribe_message("HEARTBEAT", t.on_heartbeat)
        self.direct.subscribe_message("RC_CHANNELS", t.on_rc)
        self.direct.subscribe_message("DISTANCE_SENSOR", t.on_distance)
        self._pending: dict[str, float] = {}  # command name -> when sent, while its ack is outstanding
        self.acks: dict[str, tuple[str, float]] = {}  # command name -> (result, when)
        self._ack_lock = threading.Lock()
        self._t_boot = time.monotonic()
        self._slowest_read = 0.0  # the longest a required parameter read took: the link's round trip, roughly
        self._optional: dict[str, float] = {}  # optional parameter -> when its one request went out
        self._answers: dict[str, float] = {}  # PARAM_VALUE of those, by name (int32 bytewise, as PX4 sends)
        self.direct.subscribe_message("PARAM_VALUE", self._on_param_value)
        # PX4 streams RC_CHANNELS at 10 Hz (some links less): ask for RC_RATE_HZ, so the pilot's switch shows
        # within 50 ms; the request is repeated while not accepted (keep_rc_rate) and after a lost link
        self._rc_rate_tries, self._rc_rate_t = 0, -math.inf
        self.keep_rc_rate(time.monotonic())

    @staticmethod
    def _install_log(mavsdk: Any, level_name: str) -> None:
        """MAVSDK's log lines into our logging, at or above `level_name`."""
        lowest = getattr(logging, str(level_name).upper(), logging.WARNING)
        to_py = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}
        mlog = logging.getLogger("mavsdk")

        def handler(level, message, _file, _line) -> bool:
            lv = to_py.get(int(level), logging.INFO)
            if lv >= lowest:
                mlog.log(lv, "%s", message)
            return True  # never MAVSDK's own colour lines on stdout

        mavsdk.log_subscribe(handler)

    # --- the RC_CHANNELS rate ---------------------------------------------------------------------------------
    def keep_rc_rate(self, now: float) -> None:
        """Ask for RC_CHANNELS at RC_RATE_HZ (MAV_CMD_SET_MESSAGE_INTERVAL, what MAVSDK's set_rate_* send),
        again every RC_RATE_RETRY_S while the autopilot has not accepted it, RC_RATE_TRIES times at most.
        Called every tick; returns at once."""
        if self._rc_rate_tries >= RC_RATE_TRIES or now - self._rc_rate_t < RC_RATE_RETRY_S:
            return
        if self._rc_rate_tries and self.ack("rc-rate", self._rc_rate_t) == "accepted":
            self._rc_rate_tries = RC_RATE_TRIES  # done
            return
        if self.command("rc-rate", MAV_CMD_SET_MESSAGE_INTERVAL, RC_CHANNELS_ID, 1e6 / RC_RATE_HZ):
            self._rc_rate_tries += 1
            self._rc_rate_t = now

    def rc_rate_again(self) -> None:
        """After a lost link: the vehicle may have rebooted, forgetting the rate; ask again."""
        self._rc_rate_tries, self._rc_rate_t = 0, -math.inf

    # --- parameters (each read bounded, interruptible) ------------------------------------------------------
    def _param(self, name: str, kind: str) -> float:
        get = self.param.get_param_int if kind == "int" else self.param.get_param_float
        t = time.monotonic()
        try:
            value = wait_call(lambda: get(name), self.stop, f"param {name}", 10.0)
        except Interrupted:
            raise
        except Exception as e:  # MAVSDK's ParamError (TIMEOUT, WRONG_TYPE, ...) or our TimeoutError
            raise LookupError(str(e)) from None
        self._slowest_read = max(self._slowest_read, time.monotonic() - t)
        return value

    def ask_optional(self, *names: str) -> None:
        """One PARAM_REQUEST_READ per name, now, through MavlinkDirect, so the answers come in while the
        required parameters are read (`optional_int` collects them).

        PX4 answers nothing for a name it lacks (RC_MAP_OFFB_SW, absent from recent PX4), so absence shows
        only as silence. MAVSDK's own read times out and retries six times (3 s), and its parameter queue holds
        every other read behind it: a missing optional parameter would cost 3 s at every start. Read here
        once, its silence costs nothing while the required reads run."""
        for name in names:
            if name in self._optional:
                continue
            self._optional[name] = time.monotonic()
            fields = {"target_system": self.sysid, "target_component": 1, "param_id": name, "param_index": -1}
            try:
                self.direct.send_message(
                    self.Message("PARAM_REQUEST_READ", 0, 0, self.sysid, 1, json.dumps(fields))
                )
            except Exception as e:  # the link is checked by the required reads
                log.debug("optional parameter %s not asked: %s", name, e)

    def _on_param_value(self, msg: Any, _ud: Any = None) -> None:
        f = json.loads(msg.fields_json)
        name = str(f.get("param_id", "")).rstrip("\x00")
        if name in self._optional and name not in self._answers:
            value = float(f.get("param_value", 0.0))
            if int(f.get("param_type", 9)) != 9:  # not REAL32: PX4 sends an integer's bytes in the float
                value = float(struct.unpack("<i", struct.pack("<f", value))[0])
            self._answers[name] = value

    def optional_int(self, name: str) -> int | None:
        """An optional parameter (None: this vehicle lacks it). Its one request (sent by `ask_optional`, here if
        not yet) is awaited until OPTIONAL_WAIT_S after it went out, or three of the slowest required read's
        round trips if longer: past that, a link that answered every required read did not lose this one
        answer, the vehicle has no such parameter. Never retried."""
        self.ask_optional(name)
        deadline = self._optional[name] + max(OPTIONAL_WAIT_S, 3.0 * self._slowest_read)
        while name not in self._answers and time.monotonic() < deadline:
            if self.stop.is_set():
                raise Interrupted(f"param {name}")
            time.sleep(0.02)
        value = self._answers.get(name)
        if value is None:
            log.info("vehicle parameter %s: no answer to its one request, this vehicle has none", name)
            return None
        return int(value)

    def param_int(self, name: str, why: str) -> int:
        """A required integer parameter: a read that fails is said in one line, and the actor does not fly."""
        try:
            return int(self._param(name, "int"))
        except LookupError as e:
            raise ServiceError(
                f"cannot read the vehicle parameter {name} ({e}): {why}; not flying (check the link and the PX4 version)"
            ) from None

    def param_float(self, name: str, why: str, default: float | None = None) -> float:
        try:
            return float(self._param(name, "float"))
        except LookupError as e:
            if default is not None:
                log.info("vehicle parameter %s unreadable (%s): using %g", name, e, default)
                return default
            raise ServiceError(f"cannot read the vehicle parameter {name} ({e}): {why}; not flying") from None

    def _calibration(self, ch: int, what: str):
        from iarl.mavlink import px4

        names = px4.rc_param_names(ch)
        why = f"the calibration of RC{ch} ({what})"
        values = {f: self.param_float(n, why) for f, n in names.items() if f in ("min", "trim", "max")}
        values["rev"] = self.param_float(names["rev"], why, 1.0)
        values["dz"] = self.param_float(names["dz"], why, 0.0)
        if not values["min"] <= values["trim"] <= values["max"] or values["min"] >= values["max"]:
            raise ServiceError(
                f"RC{ch} calibration min {values['min']} / trim {values['trim']} / max {values['max']} is not ordered: calibrate the radio"
            )
        return px4.RcChannel(**values)

    def stick_map(self):
        """RC_MAP_ROLL / RC_MAP_PITCH and their calibration: the pilot's sticks, a_ref. Never assumed."""
        from iarl.mavlink import px4

        chans = {}
        for axis in ("roll", "pitch"):
            ch = self.param_int(
                f"RC_MAP_{axis.upper()}", f"the {axis} stick's channel is unknown (no fallback to a default)"
            )
            if not 1 <= ch <= 18:
                raise ServiceError(f"RC_MAP_{axis.upper()} is {ch}: map the {axis} stick to a channel 1..18")
            chans[axis] = ch
        return px4.StickMap(
            chans["roll"],
            chans["pitch"],
            self._calibration(chans["roll"], "roll"),
            self._calibration(chans["pitch"], "pitch"),
        )

    def mode_switch(self):
        """RC_MAP_FLTMODE with COM_FLTMODE1..6, and RC_MAP_OFFB_SW / RC_OFFB_TH where this PX4 has them."""
        from iarl.mavlink import px4

        why = "the pilot's mode switch must be read from RC_CHANNELS to see a take-over within 0.2 s"
        ch = self.param_int("RC_MAP_FLTMODE", why)
        slots: tuple[str | None, ...] = (None,) * px4.MODE_SLOT_NUM
        cal = px4.RcChannel()
        if ch:
            cal = self._calibration(ch, "mode switch")
            values = [self.param_int(f"COM_FLTMODE{i}", why) for i in range(1, px4.MODE_SLOT_NUM + 1)]
            slots = tuple(None if v < 0 else px4.FLTMODE_VALUES.get(v, f"MODE{v}") for v in values)
        offb = self.optional_int("RC_MAP_OFFB_SW") or 0  # gone from recent PX4: optional
        offb_cal, offb_th = px4.RcChannel(), 0.75
        if offb:
            offb_cal = self._calibration(offb, "offboard switch")
            offb_th = self.param_float("RC_OFFB_TH", "the offboard switch's threshold", 0.75)
        if not ch and not offb:
            raise ServiceError(
                "the vehicle has no mode switch (RC_MAP_FLTMODE 0) nor offboard switch: the actor cannot see the "
                "pilot's take-over in time; map the mode switch (RC_MAP_FLTMODE, COM_FLTMODE1..6)"
            )
        return px4.ModeSwitch(ch, cal, slots, offb, offb_cal, offb_th)

    # --- out ----------------------------------------------------------------------------------------------------
    def send_attitude(self, roll: float, pitch: float, yaw: float, thrust: float) -> None:
        """One SET_ATTITUDE_TARGET (FRD / NED radians, normalised thrust), body rates ignored."""
        from iarl.mavlink.frames import euler_to_quaternion

        fields = {
            "time_boot_ms": int((time.monotonic() - self._t_boot) * 1000) & 0xFFFFFFFF,
            "target_system": self.sysid,
            "target_component": 1,
            "type_mask": 7,  # ignore the body rates: attitude + thrust
            "q": list(euler_to_quaternion(roll, pitch, yaw)),
            "body_roll_rate": 0.0,
            "body_pitch_rate": 0.0,
            "body_yaw_rate": 0.0,
            "thrust": float(thrust),
            "thrust_body": [0.0, 0.0, 0.0],
        }
        try:
            self.direct.send_message(
                self.Message("SET_ATTITUDE_TARGET", 0, 0, self.sysid, 1, json.dumps(fields))
            )
        except Exception as e:  # a dead link: the loss is seen by the link watch, not here
            log.debug("setpoint not sent: %s", e)

    def command(self, name: str, command: int, *params: float) -> bool:
        """Send a COMMAND_LONG without waiting; its ack lands in `acks[name]`. False if one is outstanding."""
        now = time.monotonic()
        with self._ack_lock:
            if now - self._pending.get(name, -math.inf) < 3.0:
                return False
            self._pending[name] = now
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        fields = {"target_system": self.sysid, "target_component": 1, "command": command, "confirmation": 0}
        fields |= {f"param{i + 1}": v for i, v in enumerate(p)}

        def done(result, ack, _ud) -> None:
            if result.name == "SUCCESS":
                r = MAV_RESULT.get(int(json.loads(ack.fields_json).get("result", 4)), "failed")
            else:
                r = f"no ack ({result.name.lower()})"
            with self._ack_lock:
                self._pending.pop(name, None)
                self.acks[name] = (r, time.monotonic())

        try:
            self.direct.send_command_async(
                self.Message("COMMAND_LONG", 0, 0, self.sysid, 1, json.dumps(fields)), done
            )
        except Exception as e:
            with self._ack_lock:
                self._pending.pop(name, None)
                self.acks[name] = (f"not sent ({e})", now)
        return True

    def ack(self, name: str, since: float) -> str | None:
        """The result of the command `name` acknowledged after `since` (None: not yet)."""
        with self._ack_lock:
            r = self.acks.get(name)
        return r[0] if r is not None and r[1] >= since else None

    def set_mode(self, mode: str) -> bool:
        from iarl.mavlink import px4

        main, sub = px4.MODES[mode]
        return self.command(f"mode-{mode}", MAV_CMD_DO_SET_MODE, 1, main, sub)  # 1: custom mode enabled

    def arm(self, arm: bool = True) -> bool:
        return self.command("arm" if arm else "disarm", MAV_CMD_ARM_DISARM, 1.0 if arm else 0.0)

    def close(self) -> None:
        self.tel.on_rc_hook = None
        self.mavsdk.destroy()
