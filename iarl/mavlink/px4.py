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


# --- the pilot's mode switch -------------------------------------------------------------------------------------
# PX4 maps one RC channel (RC_MAP_FLTMODE) to six mode slots; COM_FLTMODE1..6 say which mode each slot selects
# (values from PX4's commander_params.c; -1 = unassigned). The actor reads the switch from RC_CHANNELS because
# PX4 sends HEARTBEAT (the flight mode) at 1 Hz only: the switch is seen within one RC_CHANNELS period.
MODE_SLOT_NUM = 6
FLTMODE_VALUES: dict[int, str] = {
    0: "MANUAL",
    1: "ALTCTL",
    2: "POSCTL",
    3: "MISSION",
    4: "HOLD",
    5: "RETURN_TO_LAUNCH",
    6: "ACRO",
    7: "OFFBOARD",
    8: "STABILIZED",
    10: "TAKEOFF",
    11: "LAND",
}
FLTMODE_OF_NAME = {name: value for value, name in FLTMODE_VALUES.items()}


def mode_slot(value: float) -> int:
    """The slot 1..6 a normalised mode-switch value in [-1, 1] selects, as PX4's rc_update computes it."""
    half = 1.0 / MODE_SLOT_NUM
    lo, hi = -1.05, 1.05  # PX4 offsets the range a little beyond -1 / +1
    slot = int((((value - lo) * MODE_SLOT_NUM + half) / (hi - lo)) + half) + 1
    return max(1, min(MODE_SLOT_NUM, slot))


def slot_value(slot: int) -> float:
    """A normalised switch value in the middle of `slot` (the inverse of `mode_slot`, for an emulated radio)."""
    values = [v / 1000.0 for v in range(-1000, 1001)]
    inside = [v for v in values if mode_slot(v) == slot]
    if not inside:
        raise ValueError(f"mode slot {slot} is not reachable")
    return (inside[0] + inside[-1]) / 2.0


@dataclass(frozen=True)
class ModeSwitch:
    """The pilot's mode switch (RC_MAP_FLTMODE with COM_FLTMODE1..6) and, where mapped, the offboard switch
    (RC_MAP_OFFB_SW with its threshold RC_OFFB_TH, on PX4 versions that have it)."""

    channel: int = 0  # 0: no mode switch mapped
    cal: RcChannel = RcChannel()
    slots: tuple[str | None, ...] = (None,) * MODE_SLOT_NUM  # the mode each slot selects, None = unassigned
    offboard_channel: int = 0
    offboard_cal: RcChannel = RcChannel()
    offboard_th: float = 0.75

    def slot(self, channels: dict[int, int]) -> int | None:
        pwm = channels.get(self.channel) if self.channel else None
        if pwm is None or pwm in (0, 65535):
            return None
        return mode_slot(self.cal.normalise(pwm))

    def selected(self, channels: dict[int, int]) -> str | None:
        """The mode the switch selects now (None: no switch, no signal, or an unassigned slot)."""
        s = self.slot(channels)
        return None if s is None else self.slots[s - 1]

    def offboard_on(self, channels: dict[int, int]) -> bool | None:
        pwm = channels.get(self.offboard_channel) if self.offboard_channel else None
        if pwm is None or pwm in (0, 65535):
            return None
        v = 0.5 * self.offboard_cal.normalise(pwm) + 0.5  # PX4: [-1, 1] -> [0, 1], then the threshold
        return v < -self.offboard_th if self.offboard_th < 0 else v > self.offboard_th

    def pwm_for(self, mode: str) -> int:
        """The PWM that selects `mode` (for an emulated pilot); ValueError if no slot selects it."""
        if mode not in self.slots:
            raise ValueError(f"no mode slot selects {mode}")
        return self.cal.pwm(slot_value(self.slots.index(mode) + 1))

    def param_names(self) -> dict[str, str]:
        return {f"slot{i}": f"COM_FLTMODE{i}" for i in range(1, MODE_SLOT_NUM + 1)}
