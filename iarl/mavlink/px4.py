"""PX4 conventions the actor and the emulator must agree on: custom flight modes and RC calibration.

PX4 puts its flight mode in HEARTBEAT.custom_mode as `main_mode << 16 | sub_mode << 24` (px4_custom_mode.h);
MAVSDK decodes it into its FlightMode enum, and `MAV_CMD_DO_SET_MODE` carries the same two numbers in param2
and param3. RC sticks arrive as PWM microseconds in RC_CHANNELS and are normalised as PX4's rc_update does,
with the vehicle's calibration parameters RCx_MIN / RCx_TRIM / RCx_MAX / RCx_REV / RCx_DZ.
"""

from __future__ import annotations

from dataclasses import dataclass

# main modes (px4_custom_mode.h)
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = (
    1,
    2,
    3,
    4,
    5,
    6,
    7,
)
# AUTO sub modes
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = (
    1,
    2,
    3,
    4,
    5,
    6,
)

# the modes used here, by the names MAVSDK's telemetry FlightMode gives them
MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (MAIN_MANUAL, 0),
    "ALTCTL": (MAIN_ALTCTL, 0),
    "POSCTL": (MAIN_POSCTL, 0),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
    "STABILIZED": (MAIN_STABILIZED, 0),
    "HOLD": (MAIN_AUTO, SUB_AUTO_LOITER),
    "LAND": (MAIN_AUTO, SUB_AUTO_LAND),
    "RETURN_TO_LAUNCH": (MAIN_AUTO, SUB_AUTO_RTL),
}
# modes a safety pilot flies with the sticks: in ALTCTL the sticks command tilt (what a_ref means)
PILOT_MODES = ("MANUAL", "ALTCTL", "POSCTL", "STABILIZED")


def custom_mode(name: str) -> int:
    """HEARTBEAT.custom_mode of a PX4 mode name (KeyError for a mode not in MODES)."""
    main, sub = MODES[name]
    return (main << 16) | (sub << 24)


def mode_name(custom: int) -> str:
    """The name of a PX4 custom mode, or UNKNOWN."""
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    for name, (m, s) in MODES.items():
        if m == main and (s == sub or (s == 0 and main != MAIN_AUTO)):
            return name
    return "UNKNOWN"


def mode_of_set_mode(param2: float, param3: float) -> str:
    """The mode a MAV_CMD_DO_SET_MODE asks for (param2 main mode, param3 sub mode)."""
    return mode_name((int(param2) << 16) | (int(param3) << 24))


# --- RC calibration ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RcChannel:
    """One RC channel's calibration, as the vehicle's RCx_* parameters hold it."""

    min: float = 1000.0
    trim: float = 1500.0
    max: float = 2000.0
    rev: float = 1.0  # -1: reversed
    dz: float = 0.0  # dead zone around trim, microseconds

    def normalise(self, pwm: float) -> float:
        """PWM microseconds -> [-1, 1] as PX4's rc_update: each side of trim scaled to its own span."""
        lo, hi = self.trim - self.dz, self.trim + self.dz
        if pwm > hi:
            span = self.max - hi
            v = (pwm - hi) / span if span > 0 else 0.0
        elif pwm < lo:
            span = lo - self.min
            v = (pwm - lo) / span if span > 0 else 0.0
        else:
            v = 0.0
        return max(-1.0, min(1.0, v * (-1.0 if self.rev < 0 else 1.0)))

    def pwm(self, value: float) -> int:
        """The inverse of `normalise`: the PWM a stick at `value` in [-1, 1] sends (for an emulated pilot)."""
        v = max(-1.0, min(1.0, float(value))) * (-1.0 if self.rev < 0 else 1.0)
        if v > 0:
            return round(self.trim + self.dz + v * (self.max - self.trim - self.dz))
        if v < 0:
            return round(self.trim - self.dz + v * (self.trim - self.dz - self.min))
        return round(self.trim)


def rc_param_names(channel: int) -> dict[str, str]:
    """The PX4 parameter of each RcChannel field for channel `channel` (1-based)."""
    return {f: f"RC{channel}_{f.upper()}" for f in ("min", "trim", "max", "rev", "dz")}


@dataclass(frozen=True)
class StickMap:
    """Which channels carry roll and pitch (PX4's RC_MAP_ROLL / RC_MAP_PITCH) and their calibration."""

    roll_channel: int = 1
    pitch_channel: int = 2
    roll: RcChannel = RcChannel()
    pitch: RcChannel = RcChannel()

    def a_ref(self, channels: dict[int, int]) -> tuple[float, float] | None:
        """(pitch, roll) in [-1, 1], the project's action layout, from raw PWMs by channel; None if missing.

        PX4's normalised pitch stick is + forward and roll + right, the same signs as the action, so a full
        stick is a full action (+-0.1 rad in the simulation)."""
        p, r = channels.get(self.pitch_channel), channels.get(self.roll_channel)
        if p is None or r is None or p in (0, 65535) or r in (0, 65535):  # 0 / UINT16_MAX: channel unused
            return None
        return self.pitch.normalise(p), self.roll.normalise(r)
