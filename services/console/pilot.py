"""The person's side of the console: validating the page's stick input and deciding who holds the drone.

Nothing here touches the network, so the rules that keep the channel safe are tested on their own
(tests/test_console.py):

- An input message is validated like a wire message: bounded size, JSON object, known fields only, each of
  its type, numbers finite; sticks beyond [-1, 1] (a gamepad overshoots a little) are clamped, absurd ones
  refused. A refused message refreshes nothing, so a broken page loses control within `stale_s`.
- At most one connection flies. It takes over with `hold = true` and keeps the drone only while its input is
  fresh: `stale_s` (0.3 s) after its last valid message, a closed tab, or `hold = false`, the take-over ends
  and the next answer is the fallback expert's. The last stick is never left held.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

STALE_S = 0.3  # no valid input for this long ends a take-over
MAX_INPUT_BYTES = 512
MAX_STICK = 1.5  # beyond this a value is not a stick reading but garbage: refused, not clamped
SOURCES = ("keyboard", "gamepad")
_FIELDS = {"type", "seq", "hold", "pitch", "roll", "t_key", "source"}
# a key press time (browser clock, unix ms) further than this from ours is not believed: the press is then
# timed from the message's arrival
_MAX_CLOCK_SKEW_S = 5.0


class InputError(ValueError):
    """A refused input message; `reason` labels the rejection counter, as `codec.WireError` does."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


@dataclass(frozen=True)
class StickInput:
    seq: int
    hold: bool  # the hold-to-fly key (or gamepad button) is down
    pitch: float  # [-1, 1], + flies forward
    roll: float  # [-1, 1], + flies right
    t_key: float | None  # when the hold key went down, browser clock, unix seconds (only on the press)
    source: str


def _stick(x: object, name: str) -> float:
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        raise InputError("bad_value", f"{name} must be a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise InputError("non_finite", f"{name} is {x}")
    if abs(x) > MAX_STICK:
        raise InputError("bad_value", f"{name}={x} outside [-{MAX_STICK}, {MAX_STICK}]")
    return min(1.0, max(-1.0, x))


def parse_drawn(text: str | bytes) -> int | None:
    """A `{"type": "drawn", "n": N}` message (the page drew frame N), validated; None for any other type,
    which `parse_input` then judges. The page sends one after each frame it draws, so the console sends it
    another only when it is ready (services/console/main.py, "frame window")."""
    if len(text) > MAX_INPUT_BYTES:
        return None  # parse_input counts it as oversized
    try:
        msg = json.loads(text)
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(msg, dict) or msg.get("type") != "drawn":
        return None
    if set(msg) != {"type", "n"}:
        raise InputError("unknown_field", "a drawn message has exactly type and n")
    n = msg["n"]
    if not isinstance(n, int) or isinstance(n, bool) or not 0 <= n < 2**53:
        raise InputError("bad_value", "n must be an integer in 0..2**53")
    return n


def parse_input(text: str | bytes) -> StickInput:
    """One `{"type": "input", ...}` message from the page, validated and clamped."""
    if len(text) > MAX_INPUT_BYTES:
        raise InputError("oversized", f"{len(text)} bytes, at most {MAX_INPUT_BYTES}")
    try:
        msg = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError("not_json", str(e)[:80]) from None
    if not isinstance(msg, dict):
        raise InputError("bad_schema", "an input message is a JSON object")
    if msg.get("type") != "input":
        raise InputError("bad_schema", f"type {str(msg.get('type'))[:20]!r} is not 'input'")
    unknown = set(msg) - _FIELDS
    if unknown:
        raise InputError("unknown_field", f"unknown field(s) {sorted(str(k)[:20] for k in unknown)[:3]}")
    for name in ("seq", "hold", "pitch", "roll", "source"):
        if name not in msg:
            raise InputError("missing_field", f"no {name!r}")
    seq, hold, source = msg["seq"], msg["hold"], msg["source"]
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 2**53:
        raise InputError("bad_value", "seq must be an integer in 0..2**53")
    if not isinstance(hold, bool):
        raise InputError("bad_value", "hold must be true or false")
    if source not in SOURCES:
        raise InputError("bad_value", f"source {str(source)[:20]!r} is not one of {SOURCES}")
    t_key = msg.get("t_key")
    if t_key is not None:
        if not isinstance(t_key, (int, float)) or isinstance(t_key, bool) or not math.isfinite(t_key):
            raise InputError("bad_value", "t_key must be a finite number (unix ms) or null")
        t_key = float(t_key) / 1000.0
    return StickInput(seq, hold, _stick(msg["pitch"], "pitch"), _stick(msg["roll"], "roll"), t_key, source)


@dataclass
class TakeOver:
    """One take-over, for the page and the latency measurement."""

    conn: int
    source: str
    pressed: float  # unix s: the key press (browser clock if believable, else the message's arrival)
    received: float  # unix s: the press message's arrival here
    first_reply: float | None = None  # unix s: the first answer with g = 1 (the actor flies it on arrival)
    first_step: int | None = None
    replies: int = 0
    ended: float | None = None  # unix s
    end_reason: str | None = None  # released | stale | closed | replaced
    first_reply_after_end: float | None = None  # unix s: the first answer with g = 0 after it ended

    def summary(self) -> dict:
        ms = lambda a, b: None if a is None or b is None else round((a - b) * 1000.0, 1)  # noqa: E731
        return {
            "source": self.source,
            "pressed": self.pressed,
            "first_reply": self.first_reply,
            "first_step": self.first_step,
            "replies": self.replies,
            "ended": self.ended,
            "end_reason": self.end_reason,
            "first_reply_after_end": self.first_reply_after_end,
            "press_to_first_g1_ms": ms(self.first_reply, self.pressed),
            "arrival_to_first_g1_ms": ms(self.first_reply, self.received),
            "end_to_hand_back_ms": ms(self.first_reply_after_end, self.ended),
        }


@dataclass
class Pilot:
    """Who holds the drone. Thread-safe: the web loop calls `update`/`disconnect`, the expert worker `sticks`."""

    stale_s: float = STALE_S
    clock: Callable[[], float] = time.monotonic
    wall: Callable[[], float] = time.time
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _conn: int | None = None  # the connection flying
    _last_input: float = 0.0  # monotonic time of its last valid input
    _sticks: tuple[float, float] = (0.0, 0.0)
    _seq: int = -1
    current: TakeOver | None = None
    history: deque = field(default_factory=lambda: deque(maxlen=32))

    def update(self, conn: int, inp: StickInput) -> str:
        """Apply one valid input of connection `conn`; returns its role: "flying", "watching" or "busy"
        (another connection flies)."""
        now, wall = self.clock(), self.wall()
        with self._lock:
            self._expire(now, wall)
            if self._conn is not None and self._conn != conn:
                return "busy" if inp.hold else "watching"
            if self._conn == conn:
                if inp.seq <= self._seq:
                    return "flying"  # a replayed or reordered message refreshes nothing
                if not inp.hold:
                    self._end(wall, "released")
                    return "watching"
                self._seq, self._last_input, self._sticks = inp.seq, now, (inp.pitch, inp.roll)
                return "flying"
            if not inp.hold:
                return "watching"
            pressed = wall
            if inp.t_key is not None and abs(inp.t_key - wall) < _MAX_CLOCK_SKEW_S:
                pressed = min(inp.t_key, wall)
            self._conn, self._seq, self._last_input = conn, inp.seq, now
            self._sticks = (inp.pitch, inp.roll)
            self.current = TakeOver(conn, inp.source, pressed, wall)
            return "flying"

    def disconnect(self, conn: int) -> None:
        """A closed tab (or a dropped WebSocket) ends its take-over at once."""
        with self._lock:
            if self._conn == conn:
                self._end(self.wall(), "closed")

    def sticks(self) -> tuple[float, float] | None:
        """The person's (pitch, roll) if a take-over is live and its input fresh, else None."""
        now = self.clock()
        with self._lock:
            self._expire(now, self.wall())
            return self._sticks if self._conn is not None else None

    def role(self, conn: int) -> str:
        with self._lock:
            self._expire(self.clock(), self.wall())
            if self._conn is None:
                return "watching"
            return "flying" if self._conn == conn else "busy"

    def replied(self, person: bool, step: int) -> None:
        """Record an answer sent to the actor, `person`: it carried the person's sticks (for the latency
        figures; any other answer after a take-over is the hand-back)."""
        wall = self.wall()
        with self._lock:
            cur = self.current
            if person and cur is not None:
                cur.replies += 1
                if cur.first_reply is None:
                    cur.first_reply, cur.first_step = wall, step
            elif not person and self.history:
                last = self.history[-1]
                if last.first_reply_after_end is None:
                    last.first_reply_after_end = wall

    def takeovers(self) -> list[dict]:
        with self._lock:
            items = list(self.history) + ([self.current] if self.current is not None else [])
            return [t.summary() for t in items]

    def _expire(self, now: float, wall: float) -> None:
        late = now - (self._last_input + self.stale_s)
        if self._conn is not None and late > 0:
            # it ended when its input went stale, whenever that is noticed: no answer after it carried the sticks
            self._end(wall - late, "stale")

    def _end(self, wall: float, reason: str) -> None:
        if self.current is not None:
            self.current.ended, self.current.end_reason = wall, reason
            self.history.append(self.current)
        self.current, self._conn, self._sticks, self._seq = None, None, (0.0, 0.0), -1
