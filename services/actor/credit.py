"""The actor's side of flow control (iarl.flow): ask the learner for frames, fly only what it grants."""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("actor")

POLL_S = 0.05  # how often a waiting actor asks again: the wake-up delay after an update
WARN_EVERY_S = 10.0


class CreditClient:
    """Holds this actor's grant. `spend()` counts a frame about to be flown; `acquire()` blocks (honouring
    `stop`) until the learner grants more and returns the weights version those frames must be flown with.
    """

    def __init__(
        self, session, run: str, actor: str, stop: threading.Event, m: dict, ask_timeout_s: float = 1.0
    ) -> None:
        from iarl.wire import keys

        self.session, self.run, self.actor, self.stop, self.m = session, run, actor, stop, m
        self.key = keys.grant(run, actor)  # its own key: the router lets this login ask no other
        self.ask_timeout_s = ask_timeout_s
        self.epoch, self.flown, self.limit, self.version = 0, 0, 0, -1
        self.reported = 0  # the flown count the learner last heard (this epoch)
        self.answered = True  # whether the last ask had an answer

    @property
    def unreported(self) -> bool:
        """Frames flown that the learner has not heard of: it cannot close its epoch until it has."""
        return self.flown > self.reported

    @property
    def remaining(self) -> int:
        return self.limit - self.flown

    def spend(self) -> None:
        self.flown += 1

    def ask(self) -> bool:
        """Ask the learner once (a deadline of `ask_timeout_s`): True when a grant with frames left is held
        afterwards. An actor flying K drones asks for a drone whose grant is spent without holding the others."""
        from iarl.wire import codec
        from iarl.wire.session import query

        req = codec.GrantRequest(self.actor, self.epoch, self.flown)
        data = query(
            self.session, self.key, timeout_s=self.ask_timeout_s, payload=codec.encode_grant_request(req)
        )
        self.answered = data is not None
        if data is None:
            self.m["grant_timeouts"].inc()
            return False
        try:
            g = codec.decode_grant(data)
        except codec.WireError as e:
            self.m["grant_rejects"].reject(e.reason, e.detail)
            return False
        before = self.limit
        self.reported = req.flown if g.epoch == self.epoch else 0
        if g.epoch != self.epoch:  # a new epoch: its count starts at zero
            self.epoch, self.flown, before = g.epoch, 0, 0
        self.limit, self.version = g.limit, g.version
        if g.limit > before:
            self.m["granted"].inc(g.limit - before)
        return g.state == "open" and self.remaining > 0

    def acquire(self) -> int | None:
        """Wait for a grant with frames left; its weights version, or None when stopped."""
        started = last_warn = time.monotonic()
        try:
            while not self.stop.is_set():
                if self.ask():
                    return self.version
                now = time.monotonic()
                if now - last_warn > WARN_EVERY_S:
                    last_warn = now
                    log.info(
                        "waiting for the learner to grant frames on %s (%.0fs)%s",
                        self.key,
                        now - started,
                        "" if self.answered else ": no answer, is the learner running?",
                    )
                self.stop.wait(POLL_S)
            return None
        finally:
            self.m["credit_wait"].inc(time.monotonic() - started)
