"""The learner's ingest rules and ack bookkeeping, calling no Zenoh and importing no torch (docs/architecture.md,
"Learner"), so they are unit-tested directly (tests/test_ingest.py).

`Ingest.offer(payload, key, version)` takes one raw `traj` message as it came off the subscriber's queue and
returns a `Verdict`, whose `chunk` is to be trained on when its `outcome` is "accepted": the message is decoded
and validated (`iarl.wire.codec`), the key must name the chunk's actor, the LSTM state rows must be those of the
learner's `--seq-mode`, the chunk must be at most `max_lag` versions old (and not from a version the learner has
not made), and its (actor, seq) must be new.
Every message not accepted is counted through the injected `IngestMetrics` hooks, the same counters and labels
the learner has always exported.

The same object keeps the exactly-once bookkeeping (docs/architecture.md, "Flow control" and "Learner"): a
chunk's seq is acked only once a checkpoint holding its update is on disk (`mark_trained`, then
`checkpoint_seqs` for the save and `checkpoint_saved` after it), and a duplicate of a seq already in a saved
checkpoint is acked again (the first ack may have been lost); a duplicate of one still waiting for its
checkpoint is not, since its ack follows the save. `take_acks` hands what is due to whoever sends it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator

from iarl.trajectory import Chunk
from iarl.wire import codec, keys


def _nothing(*_args: object) -> None:
    return None


@dataclasses.dataclass(frozen=True)
class IngestMetrics:
    """Where `Ingest` counts what it sees; each hook defaults to doing nothing (the unit tests pass recorders,
    the learner its Prometheus counters: `services/learner/main.py`)."""

    reject: Callable[[str, str], object] = _nothing  # (reason, detail): `metrics.Rejections("traj").reject`
    frames_dropped: Callable[[str, int], object] = _nothing  # (reason "stale" | "duplicate", frames)
    duplicate: Callable[[], object] = _nothing  # one chunk already received (same actor and seq)
    accepted: Callable[[Chunk, int], object] = _nothing  # (chunk, its version lag)


@dataclasses.dataclass(frozen=True)
class Verdict:
    """What `Ingest.offer` decided about one message: `outcome` is "accepted", "duplicate" or "rejected";
    `reason` the rejection counter's label (None otherwise); `chunk` the decoded chunk where decoding got that
    far; `lag` its version lag where it was computed."""

    outcome: str
    reason: str | None = None
    chunk: Chunk | None = None
    lag: int | None = None


class Ingest:
    """Decode, validate, drop stale and duplicate chunks, and keep the ack bookkeeping of one learner.

    `consumed`: {actor: seqs} of the chunks whose update is in the checkpoint on disk (what a resumed learner
    read back), exactly what has been acked. `state_rows`: 4 in chunk mode (the LSTM state at the chunk's
    start), 0 in window mode. `hidden`: the LSTM width the state rows must have. Not thread-safe: the learner's
    own thread owns it.
    """

    def __init__(
        self,
        run: str,
        *,
        hidden: int,
        state_rows: int,
        max_lag: int,
        consumed: dict[str, set[int]] | None = None,
        metrics: IngestMetrics | None = None,
    ) -> None:
        self.run = run
        self.hidden = hidden
        self.state_rows = state_rows
        self.max_lag = max_lag
        self.metrics = metrics or IngestMetrics()
        # seqs whose update is in the checkpoint on disk: acked, and re-acked when they come again
        self.consumed: dict[str, set[int]] = {a: set(v) for a, v in (consumed or {}).items()}
        # consumed, plus accepted and not yet in a checkpoint on disk: a second copy of any of them is a duplicate
        self.seen: dict[str, set[int]] = {a: set(v) for a, v in self.consumed.items()}
        # trained on, not yet in a checkpoint on disk (none saved since, or a save failed)
        self.trained: dict[str, set[int]] = {}
        self.to_ack: dict[str, list[int]] = {}

    # --- ingest ---------------------------------------------------------------------------------------------

    def offer(self, payload: bytes, key: str, version: int) -> Verdict:
        """Judge one `traj` message that arrived on `key` while the learner is at weights `version`."""
        m = self.metrics
        chunk: Chunk | None = None
        try:
            chunk = codec.decode_chunk(payload, hidden=self.hidden)
            # the router lets a login publish only on its own traj/<actor> (iarl.wire.acl): the key says who sent
            # it, and a chunk naming another actor would be trained (and acked) as that actor's
            if keys.actor_of_traj_key(self.run, key) != chunk.actor:
                raise codec.WireError("bad_value", f"chunk of {chunk.actor} published on {key}")
            if chunk.state.shape[0] != self.state_rows:
                raise codec.WireError(
                    "bad_shape",
                    f"LSTM state rows {chunk.state.shape[0]}: the actor runs another --seq-mode",
                )
            lag = version - chunk.version
            if lag > self.max_lag or lag < 0:
                raise codec.WireError("stale", f"chunk from version {chunk.version}, learner at {version}")
        except (codec.WireError, ValueError) as e:
            # a ValueError that is not a WireError: a key of another shape (decode_chunk maps its own to WireError)
            if isinstance(e, codec.WireError):
                if e.reason == "stale" and chunk is not None:
                    m.frames_dropped("stale", len(chunk))
                m.reject(e.reason, e.detail)
                return Verdict("rejected", e.reason, chunk)
            m.reject("bad_value", str(e))
            return Verdict("rejected", "bad_value", chunk)
        seqs = self.seen.setdefault(chunk.actor, set())
        if chunk.seq in seqs:
            m.duplicate()
            m.frames_dropped("duplicate", len(chunk))
            if chunk.seq in self.consumed.get(chunk.actor, ()):
                # ack again: the first ack can be lost (the actor restarted meanwhile), and a spooling actor
                # resends until it hears one; one still waiting for its checkpoint is acked once that is on disk
                self.to_ack.setdefault(chunk.actor, []).append(chunk.seq)
            return Verdict("duplicate", None, chunk, lag)
        seqs.add(chunk.seq)
        m.accepted(chunk, lag)
        return Verdict("accepted", None, chunk, lag)

    # --- acks after checkpoints -----------------------------------------------------------------------------

    def mark_trained(self, chunks: list[Chunk]) -> None:
        """These chunks' update is done; their seqs are acked once a checkpoint holding it is on disk."""
        for c in chunks:
            self.trained.setdefault(c.actor, set()).add(c.seq)

    def checkpoint_seqs(self) -> dict[str, set[int]]:
        """{actor: seqs} the next checkpoint holds: the consumed ones and everything trained since."""
        return {
            a: self.consumed.get(a, set()) | self.trained.get(a, set())
            for a in {*self.consumed, *self.trained}
        }

    def checkpoint_saved(self, saved: dict[str, set[int]]) -> None:
        """The checkpoint holding `saved` (from `checkpoint_seqs`) is on disk: what it adds is due to be acked.
        Not called when the save failed: then nothing of the iteration is acked, a crash would lose it."""
        for a, seqs in self.trained.items():
            self.to_ack.setdefault(a, []).extend(seqs)
        self.consumed, self.trained = saved, {}

    def take_acks(self) -> dict[str, list[int]]:
        """The seqs due to be acked, per actor, in the order they became due; empties the list."""
        out, self.to_ack = self.to_ack, {}
        return out


def ack_messages(acks: dict[str, list[int]]) -> Iterator[tuple[str, bytes]]:
    """(actor, `ack` message) pairs for `acks` ({actor: seqs}): one message per actor, or several where the seqs
    make more ranges than one message may hold (a long outage)."""
    for actor, seqs in acks.items():
        ranges = codec.seq_ranges(seqs)
        step = codec.MAX_ACK_RANGES // 2
        for i in range(0, len(ranges), step):
            part = [s for lo, hi in ranges[i : i + step] for s in range(lo, hi + 1)]
            yield actor, codec.encode_ack(actor, part)
