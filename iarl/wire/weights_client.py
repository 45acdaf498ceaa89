"""One weights client for every follower of the learner (sim actor, MAVSDK actor, evaluator), in the way of
Acme's `VariableClient`: fetch the latest with a deadline, follow the broadcast, validate off Zenoh's callback
thread, hand over only newer versions.

Validation of each message, cheapest first, so a forged message costs little:
1. size (before zenoh's bytes are even copied) and msgpack schema;
2. signature: with a learner public key (`--learner-key`), only weights whose Ed25519 signature over (run,
   version, content hash) verifies are considered (`unsigned`, `bad_signature`, `wrong_run` otherwise);
3. version: at most `max_step` ahead of the version the follower holds (`version_jump`), so that a message
   with a huge version, even one signed by a leaked key, cannot pin the follower (everything real after it
   would look old); versions not newer than the one held are skipped without counting;
4. tensors: finite float32 of the model's names and shapes, and the content hash the signature covers.

Every refusal is counted in `iarl_rejected_total{kind="weights", reason=...}`; nothing raises on the callback
thread. `WeightsUnavailable` (one line) is raised when the learner does not answer within the wait.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from iarl.wire import codec, keys
from iarl.wire.session import BoundedQueue, Message, query, subscribe_to_queue

log = logging.getLogger(__name__)

# A learner advances one version per iteration (10,000 frames in the paper: 100 versions in a 1M-frame run);
# a follower that falls 1000 behind while it is running is already broken, and one that restarts holds none.
MAX_VERSION_STEP = 1000


class WeightsUnavailable(RuntimeError):
    """No valid weights from the learner within the wait; `str(e)` is one line saying what to check."""


class WeightsClient:
    """Follows `iarl/<run>/weights` and fetches `iarl/<run>/weights/latest`.

    shapes: the model's tensor names and shapes. rejects: a `metrics.Rejections("weights")`. verifier: an
    `iarl.wire.signing.Verifier` of the learner's public key, or None to accept unsigned weights (an insecure
    cluster; a warning is logged once). keep: how many validated versions wait for the follower (the
    evaluator tests them in order; an actor only wants the newest); `on_skip` is called for each one pushed
    out unseen; `wanted(version)`, when given, says which versions may wait at all (the evaluator's every k-th:
    otherwise the versions it will not test push out, during one slow test, the next one it must). source: a queue the caller already subscribed to the weights key (then the client does not
    subscribe itself); session may then be None if `fetch` is not used.
    """

    def __init__(
        self,
        session: Any,
        run: str,
        shapes: Mapping[str, tuple[int, ...]],
        rejects: Any,
        stop: threading.Event,
        *,
        verifier: Any = None,
        max_step: int = MAX_VERSION_STEP,
        keep: int = 1,
        on_skip: Callable[[], Any] | None = None,
        wanted: Callable[[int], bool] | None = None,
        source: BoundedQueue | None = None,
    ) -> None:
        self.session, self.run, self.shapes = session, keys.check_name(run, "run name"), dict(shapes)
        self.rejects, self.stop, self.verifier, self.max_step = rejects, stop, verifier, max_step
        self.on_skip, self._wanted = on_skip, wanted
        self._lock = threading.Lock()
        self._ready: collections.deque[codec.Weights] = collections.deque()
        self._keep = keep
        self.held: int | None = None  # the version the follower has taken (None: none yet)
        self._newest_seen: int | None = None
        # the newest version `wanted` turned away, kept aside: the evaluator's final version may be one it
        # learns was final only after the broadcast (and after the learner, which could resend it, is gone)
        self._passed_over: codec.Weights | None = None
        if verifier is None:
            log.warning(
                "weights of run %s are loaded unsigned (no --learner-key): anyone who can publish on %s "
                "decides what this process flies",
                run,
                keys.weights(run),
            )
        self._sub = None
        if source is not None:
            self._raw = source
        else:
            # raw messages wait here for the validation thread; weights are up to 64 MiB, so bound bytes too
            self._raw = BoundedQueue(4, "drop_oldest", max_bytes=2 * codec.MAX_BYTES["weights"])
            self._sub = subscribe_to_queue(
                session,
                keys.weights(run),
                self._raw,
                max_bytes=codec.MAX_BYTES["weights"],
                on_reject=rejects.reject,
            )
        self._thread = threading.Thread(target=self._loop, name="weights-client", daemon=True)
        self._thread.start()

    # --- validation --------------------------------------------------------------------------------------------

    def _check_header(self, w: codec.Weights) -> None:
        """Signature and version bounds, before any tensor is decoded; raises WireError."""
        if self.verifier is not None:
            if w.sig is None:
                raise codec.WireError("unsigned", f"weights version {w.version} carry no signature")
            if not self.verifier.valid(w.sig, codec.weights_signed_bytes(w.run, w.version, w.hash)):
                raise codec.WireError(
                    "bad_signature", f"weights version {w.version}: signature does not verify"
                )
            if w.run != self.run:
                raise codec.WireError("wrong_run", f"weights signed for run {w.run!r}, this is {self.run!r}")
        with self._lock:
            base = self.held if self.held is not None else self._newest_seen
        if base is not None and w.version > base + self.max_step:
            raise codec.WireError(
                "version_jump", f"weights version {w.version} is more than {self.max_step} ahead of {base}"
            )

    def decode(self, payload: bytes) -> codec.Weights | None:
        """A validated Weights, or None (refused and counted, or not newer than the one held)."""
        with self._lock:
            held = self.held
        try:
            return codec.decode_weights(
                payload,
                expected_shapes=self.shapes,
                min_version=None if held is None else held + 1,
                verify=self._check_header,
            )
        except codec.WireError as e:
            if e.reason != "stale":  # an old version is a repeat, not an attack
                self.rejects.reject(e.reason, e.detail)
            return None

    def _loop(self) -> None:
        while not self.stop.is_set():
            try:
                msg: Message = self._raw.get(timeout=0.2)
            except queue.Empty:
                continue
            w = self.decode(msg.payload)
            if w is None:
                continue
            skipped = 0
            with self._lock:
                if self._ready and w.version <= self._ready[-1].version:
                    continue
                if self.held is not None and w.version <= self.held:
                    continue  # taken meanwhile (passed_over, query_latest): not handed out twice
                if self._wanted is not None and not self._wanted(w.version):
                    self._newest_seen = max(self._newest_seen or 0, w.version)
                    self._passed_over = w
                    continue
                self._ready.append(w)
                if self._passed_over is not None and self._passed_over.version <= w.version:
                    self._passed_over = None  # superseded: no second copy of the weights kept
                while len(self._ready) > self._keep:
                    self._ready.popleft()
                    skipped += 1
                self._newest_seen = max(self._newest_seen or 0, w.version)
            if self.on_skip is not None:
                for _ in range(skipped):
                    self.on_skip()

    # --- what the follower calls -------------------------------------------------------------------------------

    def take(self, w: codec.Weights) -> codec.Weights:
        """Record that the follower now holds `w` (what fetch/take_newer/next do)."""
        with self._lock:
            self.held = w.version if self.held is None else max(self.held, w.version)
            while self._ready and self._ready[0].version <= self.held:
                self._ready.popleft()
            if self._passed_over is not None and self._passed_over.version <= self.held:
                self._passed_over = None
        return w

    def take_newer(self, version: int | None = None) -> codec.Weights | None:
        """The newest validated broadcast newer than `version` (default: the one held), or None."""
        with self._lock:
            base = self.held if version is None else version
            w = self._ready[-1] if self._ready else None
            self._ready.clear()
        if w is None or (base is not None and w.version <= base):
            return None
        return self.take(w)

    def next(self) -> codec.Weights | None:
        """The oldest validated broadcast not yet taken (the evaluator's order), or None."""
        with self._lock:
            w = self._ready.popleft() if self._ready else None
        return None if w is None else self.take(w)

    def passed_over(self, version: int) -> codec.Weights | None:
        """The broadcast of `version` if it was the newest one `wanted` turned away (then taken), else None."""
        with self._lock:
            w = self._passed_over
            if w is None or w.version != version or (self.held is not None and w.version <= self.held):
                return None
            self._passed_over = None
        return self.take(w)

    def query_latest(self, timeout_s: float = 1.0) -> codec.Weights | None:
        """Ask `weights/latest` once; a validated newer version, or None."""
        data = query(self.session, keys.weights_latest(self.run), timeout_s=timeout_s)
        if data is None:
            return None
        w = self.decode(data)
        return None if w is None else self.take(w)

    def fetch(self, wait_s: float) -> codec.Weights | None:
        """The learner's current weights (newer than the one held), asked on `weights/latest` until `wait_s`
        passes; None when stopped; WeightsUnavailable past the wait."""
        deadline = time.monotonic() + wait_s
        while not self.stop.is_set():
            w = self.query_latest(timeout_s=1.0)
            if w is None:
                w = self.take_newer()  # the broadcast may have come first
            if w is not None:
                return w
            if time.monotonic() > deadline:
                raise WeightsUnavailable(
                    f"no valid weights from a learner on {keys.weights_latest(self.run)} within {wait_s:.0f}s: "
                    f"is `iarl learner --run {self.run}` running"
                    + (" with the signing key whose public half is --learner-key?" if self.verifier else "?")
                )
            self.stop.wait(0.5)
        return None

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


def load_verifier(path: str | None) -> Any:
    """An `iarl.wire.signing.Verifier` of `path`, or None; KeyFileError (one line) for a bad file."""
    if not path:
        return None
    from iarl.wire.signing import Verifier

    return Verifier(path)
