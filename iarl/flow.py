"""Flow control between the learner and its actors: frames are flown only when the learner will use them.

The bounded rollout queue of IMPALA and Sample Factory, made explicit as credits (docs/architecture.md,
"Flow control"). The learner runs one *collection epoch* per iteration. In an epoch it grants each actor
frames in slices; an actor flies until its grant is spent, then asks for more. When the epoch's frames are
all granted and every grant is spent (or its holder has gone silent past a lease), collection is complete:
the actors are idle while the learner updates, so the update gets the cores, and the next epoch's grants
carry the new weights version, so every trained frame was flown by the newest policy or, for an episode
held across an update (IARL drops collided episodes, so an actor publishes an episode only at its end), by
the one before.

Why grants and not "pause while updating": a learner that stalls, dies or falls behind stops granting, and
collection stops with it instead of filling a queue; an actor can never run more than one slice ahead of
what the learner asked for; and a joining actor simply asks and gets the next slice.

`GrantLedger` is the learner's side: pure bookkeeping, thread-safe (Zenoh's queryable thread asks, the
learner's loop opens and closes epochs), with no I/O so its rules are tested directly.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from iarl.wire.codec import Grant, GrantRequest


@dataclass
class _Holder:
    granted: int = 0  # frames granted to this actor in the current epoch
    flown: int = 0  # frames it reported flown in the current epoch
    last_seen: float = 0.0


class GrantLedger:
    """Who may fly how many frames in the current epoch.

    `slice_frames`: frames per grant (small, so a joining actor gets work within the epoch and the last
    grants of an epoch are spread over the actors). `lease_s`: an actor that has not asked again within
    this long after its grant is written off (it died or stalls), and its unflown frames go to the others.
    """

    def __init__(
        self,
        slice_frames: int = 100,
        lease_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        on_granted: Callable[[int], None] | None = None,
        on_written_off: Callable[[int], None] | None = None,
    ) -> None:
        if slice_frames < 1:
            raise ValueError("slice_frames must be at least 1")
        self.slice_frames, self.lease_s, self.clock = slice_frames, lease_s, clock
        self._lock = threading.Lock()
        self.epoch = 0
        self.version = 0
        self.target = 0
        self.is_open = False
        self._holders: dict[str, _Holder] = {}
        # counters since start (the learner exports them as metrics)
        self.frames_granted = 0
        self.frames_written_off = 0
        # told each increment as it happens (the learner's Prometheus counters; cheap, called under the lock)
        self._on_granted = on_granted or (lambda _n: None)
        self._on_written_off = on_written_off or (lambda _n: None)

    # --- the learner's loop ---------------------------------------------------------------------------------

    def open(self, version: int, frames: int) -> None:
        """Start a new epoch: grant up to `frames` frames, to be flown with weights `version`."""
        with self._lock:
            self.epoch += 1
            self.version, self.target, self.is_open = version, max(0, frames), True
            self._holders = {}

    def extend(self, frames: int) -> None:
        """Grant `frames` more in this epoch (the frames that arrived fell short of an iteration)."""
        with self._lock:
            self.target += max(0, frames)

    def close(self) -> None:
        """No more grants this epoch (the learner is updating); actors that ask are told to wait."""
        with self._lock:
            self.is_open = False

    def complete(self) -> bool:
        """Every frame of the epoch is granted and every grant is spent or written off."""
        with self._lock:
            self._expire()
            return self.target > 0 and self._committed() >= self.target and self._outstanding() == 0

    def outstanding(self) -> int:
        """Frames granted but not yet reported flown (by actors still inside their lease)."""
        with self._lock:
            self._expire()
            return self._outstanding()

    def granted(self, actor: str) -> int:
        with self._lock:
            h = self._holders.get(actor)
            return h.granted if h else 0

    # --- Zenoh's thread: an actor asks --------------------------------------------------------------------

    def request(self, req: GrantRequest) -> Grant:
        """Answer one actor: its cumulative limit for this epoch (more than it flew if it gets a slice)."""
        with self._lock:
            now = self.clock()
            self._expire()
            h = self._holders.get(req.actor)
            if req.epoch != self.epoch or h is None:
                # first ask in this epoch (a new actor, or one still counting a past epoch): start at zero
                h = self._holders.setdefault(req.actor, _Holder())
                flown = 0 if req.epoch != self.epoch else req.flown
            else:
                flown = req.flown
            # an actor's count only grows, and never past what it was granted
            h.flown = min(max(h.flown, flown), h.granted)
            h.last_seen = now
            if self.is_open and h.flown >= h.granted:
                give = min(self.slice_frames, self.target - self._committed())
                if give > 0:
                    h.granted += give
                    self.frames_granted += give
                    self._on_granted(give)
            state = "open" if self.is_open and h.granted > h.flown else "wait"
            return Grant(epoch=self.epoch, version=self.version, limit=h.granted, state=state)

    # --- helpers (lock held) ------------------------------------------------------------------------------

    def _committed(self) -> int:
        """Frames of this epoch that are flown, or granted to an actor still inside its lease."""
        return sum(h.granted for h in self._holders.values())

    def _outstanding(self) -> int:
        return sum(h.granted - h.flown for h in self._holders.values())

    def _expire(self) -> None:
        now = self.clock()
        for h in self._holders.values():
            if h.granted > h.flown and now - h.last_seen > self.lease_s:
                # the holder went silent: its unflown frames are no longer expected and can be granted again
                lost = h.granted - h.flown
                self.frames_written_off += lost
                self._on_written_off(lost)
                h.granted = h.flown


class UpdateYield:
    """The evaluator's side of taking turns: it pauses while the learner updates, so the update has the cores.

    The learner says "updating" on its status key when an update starts and "collecting" (or "done",
    "stopped") once it is over (`services/learner/main.py`). Measured on 2 cores (docs/benchmarks.md, "A slower
    machine, and the evaluator beside the update"), the update's 2 OpenMP threads beside one busy process ran
    at full speed or up to 22 times slower, and the study's updates beside a test at 0.15-0.24 of their rate,
    while collection leaves about a third of the machine idle: so an evaluation step waits while an update runs and flies during collection. A learner
    that says "updating" and then goes silent (it died or hangs) is waited for at most `max_wait_s` from its
    last status; after that the evaluator goes on until the learner speaks again.
    """

    def __init__(self, max_wait_s: float = 120.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.max_wait_s, self.clock = max_wait_s, clock
        self._lock = threading.Lock()
        self._updating_since: float | None = None
        self.waited_s = 0.0  # total time spent waiting (the evaluator exports it)

    def on_status(self, state: str) -> None:
        """One status message's state (Zenoh's thread)."""
        with self._lock:
            if state == "updating":
                self._updating_since = self.clock()
            else:
                self._updating_since = None

    def should_wait(self) -> bool:
        with self._lock:
            since = self._updating_since
        return since is not None and self.clock() - since < self.max_wait_s

    def wait(self, stop: threading.Event, poll_s: float = 0.05) -> float:
        """Block while the learner updates (bounded by `max_wait_s` and `stop`); the seconds waited."""
        t0 = self.clock()
        while self.should_wait() and not stop.is_set():
            stop.wait(poll_s)
        waited = self.clock() - t0
        self.waited_s += waited
        return waited
