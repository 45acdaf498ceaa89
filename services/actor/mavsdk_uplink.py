"""The real-drone actor's Zenoh side: the depth images of its camera, the learner's liveliness, status and acks
coming in, chunks going out through the spool (docs/architecture.md, "Wire" and "Real drones").

Zenoh's callbacks only fill bounded queues; `drain()` empties them on the actor's own thread once per tick.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

from services.actor.spool import Spool, SpoolWriter

log = logging.getLogger("actor")

LEARNER_BACK_S = 3.0  # a learner status after this long a silence is a learner (back) up: the backlog goes


@dataclass(frozen=True)
class DepthSample:
    """The newest depth image and when it arrived (monotonic)."""

    frame: Any  # iarl.mavlink.depth.DepthFrame
    arrived: float


class Uplink:
    """Subscriptions, the chunk publisher and the spool of one MAVSDK actor. `weights_q` is the queue of the
    weights broadcast, read by the weights follower (services/actor/shared.py), not here."""

    def __init__(self, args: argparse.Namespace, session: Any, spool: Spool, m: dict, dt: float) -> None:
        from iarl.mavlink import depth as depth_msg
        from iarl.wire import codec, keys
        from iarl.wire.session import BoundedQueue, declare_alive, subscribe_to_queue, watch_alive

        self.args, self.session, self.spool, self.m, self.codec = args, session, spool, m, codec
        self.writer = SpoolWriter(spool)  # fsync off the 10 Hz loop
        self.resend_limit = max(1, round(args.resend_rate * dt))  # resent chunks per tick
        self.token = declare_alive(session, args.run, "actor", args.actor)
        self.weights_q = BoundedQueue(8, "drop_oldest")
        self.depth_q = BoundedQueue(4, "drop_oldest")
        self.ack_q = BoundedQueue(256, "drop_oldest")
        self.alive_q = BoundedQueue(64, "drop_oldest")
        self.status_q = BoundedQueue(4, "drop_oldest")
        self.subs = [
            subscribe_to_queue(
                session,
                keys.weights(args.run),
                self.weights_q,
                max_bytes=codec.MAX_BYTES["weights"],
                on_reject=m["rejects"].reject,
            ),
            subscribe_to_queue(
                session,
                depth_msg.depth_key(args.run, args.actor),
                self.depth_q,
                max_bytes=depth_msg.MAX_BYTES,
                on_reject=m["depth_rejects"].reject,
            ),
            subscribe_to_queue(
                session,
                keys.ack(args.run, args.actor),
                self.ack_q,
                max_bytes=codec.MAX_BYTES["ack"],
                on_reject=m["ack_rejects"].reject,
            ),
            watch_alive(session, args.run, "learner", self.alive_q),
            # the learner's status (JSON, once a second, sent from its ingest loop): its version, and that it
            # is subscribed, so a returning learner gets the spooled backlog at once
            subscribe_to_queue(
                session, f"{keys.run_prefix(args.run)}/status/learner", self.status_q, max_bytes=4096
            ),
        ]
        self.publisher = session.declare_publisher(keys.traj(args.run, args.actor))
        self.episode_publisher = session.declare_publisher(keys.episode(args.run, args.actor))
        self.status_t = -math.inf  # when the learner's status last came
        self.depth: DepthSample | None = None
        self.learners: set[str] = set()
        self.learner_seen = time.monotonic()

    # --- in -------------------------------------------------------------------------------------------------
    def drain(self) -> None:
        """Everything that came since the last tick: the newest depth image, acks, learners, the status."""
        from iarl.mavlink import depth as depth_msg

        for msg in self.depth_q.drain():
            try:
                frame = depth_msg.decode_depth(msg.payload)
            except self.codec.WireError as e:
                self.m["depth_rejects"].reject(e.reason, e.detail)
                continue
            if self.depth is None or frame.stamp >= self.depth.frame.stamp:
                self.depth = DepthSample(frame, time.monotonic())
        for msg in self.ack_q.drain():
            try:
                ack = self.codec.decode_ack(msg.payload)
            except self.codec.WireError as e:
                self.m["ack_rejects"].reject(e.reason, e.detail)
                continue
            if ack.actor == self.args.actor:
                self.m["acked"].inc(self.spool.ack_ranges(ack.ranges))
        for _role, name, alive in self.alive_q.drain():
            (self.learners.add if alive else self.learners.discard)(name)
        if self.learners:
            self.learner_seen = time.monotonic()
        for msg in self.status_q.drain():
            self._status(msg.payload)
        self.m["spool"].set(len(self.spool))

    def _status(self, payload: Any) -> None:
        try:
            version = json.loads(payload)["version"]
        except (ValueError, KeyError, TypeError):
            return
        if not isinstance(version, int) or isinstance(version, bool) or version < 0:
            return
        now = time.monotonic()
        if now - self.status_t > LEARNER_BACK_S and len(self.spool):
            log.info("a learner is up at version %d: resending %d spooled chunks", version, len(self.spool))
            self.spool.reset_backoff()
        self.status_t = now
        retired = self.spool.retire(version - self.args.max_lag)
        if retired:
            self.m["retired"].inc(len(retired))
            log.warning(
                "%d spooled chunks are older than the learner's version %d allows (--max-lag %d): kept in %s",
                len(retired),
                version,
                self.args.max_lag,
                self.spool.dir / "stale",
            )

    def learner_gone_for(self, now: float) -> float | None:
        """Seconds without any learner alive, past --max-learner-gap (None: a learner is there, or no limit)."""
        gap = self.args.max_learner_gap
        if gap and not self.learners and now - self.learner_seen > gap:
            return now - self.learner_seen
        return None

    # --- out ------------------------------------------------------------------------------------------------
    def emit(self, chunk: Any) -> None:
        """A chunk on disk first, then on the wire: the writer thread writes it, `publish_written` (every tick)
        sends it once it is there."""
        self.writer.submit(chunk.seq, chunk.version, self.codec.encode_chunk(chunk))

    def publish_written(self) -> None:
        for seq, version, data, on_disk in self.writer.written():
            if on_disk:
                self.spool.register(seq, version, len(data))
            self.publisher.put(data)
            self.m["chunks"].inc()

    def send_spooled(self) -> None:
        self.publish_written()
        for _seq, data in self.spool.take_due(self.resend_limit):
            self.publisher.put(data)
            self.m["resent"].inc()

    def drain_on_stop(self) -> None:
        """At the end: a bounded wait (--drain-timeout) for the acks of what is still spooled."""
        deadline = time.monotonic() + self.args.drain_timeout
        self.writer.flush(max(0.0, deadline - time.monotonic()))
        self.publish_written()
        while len(self.spool) and time.monotonic() < deadline:
            time.sleep(0.1)
            self._acks_only()
            self.send_spooled()
        if len(self.spool):
            log.info("%d chunks stay in the spool %s until the next run", len(self.spool), self.spool.dir)

    def _acks_only(self) -> None:
        for msg in self.ack_q.drain():
            try:
                ack = self.codec.decode_ack(msg.payload)
            except self.codec.WireError:
                continue
            if ack.actor == self.args.actor:
                self.spool.ack_ranges(ack.ranges)

    def report_episode(self, ep: Any) -> None:
        """Tell the learner how an episode ended (`iarl.wire.codec.EpisodeEnd`); a lost one is only a lost line
        of its record, so it is not spooled."""
        self.episode_publisher.put(self.codec.encode_episode(ep))

    def close(self) -> None:
        self.writer.close(timeout_s=5.0)
        self.publish_written()
        for sub in self.subs:
            sub.undeclare()
        self.publisher.undeclare()
        self.episode_publisher.undeclare()
        self.token.undeclare()
        self.session.close()
