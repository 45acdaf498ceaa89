"""The learner's ingest rules and ack bookkeeping, calling no Zenoh and importing no torch (docs/architecture.md,
"Learner"), so they are unit-tested directly (tests/test_ingest.py).

`Ingest.offer(payload, key, version)` takes one raw `traj` message as it came off the subscriber's queue and
returns a `Verdict`, whose `chunk` is to be trained on when its `outcome` is "accepted": the message is decoded
and validated (`iarl.wire.codec`), the key must name the chunk's actor, the LSTM state rows must be those of the
learner's `--seq-mode`, the chunk must be at most `max_lag` versions old (and not from a version the learner has
not made), and its (actor, seq) must be new. A chunk shorter than `SEQ_LEN` must be one an actor makes (below):
the update gives every chunk a row of `SEQ_LEN` steps (`iarl.algos.batch.Batch`), so 3,000 valid one-frame
chunks held 3,000 rows for 3,000 frames, and one such iteration grew the learner by 980 MB and took its update
from 6-10 s to 28.5 s.
Every message not accepted is counted through the injected `IngestMetrics` hooks, the same counters and labels
the learner has always exported.

Short chunks. An actor ends a chunk early only at an episode's end (terminated or truncated on its last step) or
at a cut: when its grant of frames is spent (at most once per grant slice of `grant_frames`) or when its weights
change (once per epoch; docs/architecture.md, "Flow control"). So, per actor and collection epoch (the learner's
weights version: each epoch trains into the next one), with F the frames and E the episode ends accepted so far:

- cuts (short, no episode end) are at most `CUT_SLACK + F // grant_frames + E`. The E term is IARL's: an episode
  is published only at its end, a collided one never, so the frames of a slice spent on a dropped episode never
  arrive while the cut of the episode flying at the slice's end does; each published episode brings at most one
  such cut beyond its own frames / grant_frames. The slack holds the weights change's cut, an epoch's smaller
  last slice and the floor.
- rows (chunks of any length) are at most `ROW_SLACK + F / FRAMES_PER_ROW`, which bounds what E lets through:
  an actor's rows in an iteration, and so the update's padded memory and time, follow its frames. The actors'
  shortest episodes in the route study had 20 steps; an actor whose episodes all last 6 steps, cut at every
  slice, still stays inside one row per 5 frames.

A short chunk past either bound is refused as `short_chunk` and its frames counted dropped (never seen, so it
is not acked either). Chunks of `SEQ_LEN` steps are never refused for this: they are the densest rows there are.

The same object keeps the exactly-once bookkeeping (docs/architecture.md, "Flow control" and "Learner"): a
chunk's seq is acked only once a checkpoint holding its update is on disk (`mark_trained`, then
`checkpoint_seqs` for the save and `checkpoint_saved` after it), and a duplicate of a seq already in a saved
checkpoint is acked again (the first ack may have been lost); a duplicate of one still waiting for its
checkpoint is not, since its ack follows the save. `take_acks` hands what is due to whoever sends it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator

from iarl.config import SEQ_LEN
from iarl.trajectory import Chunk, ChunkLimits
from iarl.wire import codec, keys

GRANT_FRAMES = 100  # the learner's --grant-frames default: frames per grant slice (iarl.flow.GrantLedger)
CUT_SLACK = 3  # cuts per actor and epoch beyond one per slice and one per episode end (see above)
ROW_SLACK = 8  # rows per actor and epoch beyond one per FRAMES_PER_ROW frames
FRAMES_PER_ROW = 5  # an actor's accepted frames per row it may hold, at the least (see above)


def _nothing(*_args: object) -> None:
    return None


@dataclasses.dataclass(frozen=True)
class IngestMetrics:
    """Where `Ingest` counts what it sees; each hook defaults to doing nothing (the unit tests pass recorders,
    the learner its Prometheus counters: `services/learner/main.py`)."""

    reject: Callable[[str, str], object] = _nothing  # (reason, detail): `metrics.Rejections("traj").reject`
    # (reason "stale" | "duplicate" | "short_chunk", frames)
    frames_dropped: Callable[[str, int], object] = _nothing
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


@dataclasses.dataclass
class _Epoch:
    """What one actor had accepted in the current collection epoch: the short-chunk bounds' inputs."""

    frames: int = 0
    rows: int = 0
    ends: int = 0  # chunks ending an episode
    cuts: int = 0  # short chunks not ending an episode


class Ingest:
    """Decode, validate, drop stale, duplicate and unasked-for short chunks, and keep the ack bookkeeping of one
    learner.

    `consumed`: {actor: seqs} of the chunks whose update is in the checkpoint on disk (what a resumed learner
    read back), exactly what has been acked. `state_rows`: 4 in chunk mode (the LSTM state at the chunk's
    start), 0 in window mode. `hidden`: the LSTM width the state rows must have. `grant_frames`: the learner's
    grant slice (--grant-frames), which bounds how often an actor cuts a chunk. `limits`: the physical bounds of
    the run's SimConfig (`ChunkLimits.from_config`; default: the default world's). Not thread-safe: the learner's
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
        grant_frames: int = GRANT_FRAMES,
        limits: ChunkLimits | None = None,
    ) -> None:
        if grant_frames < 1:
            raise ValueError("grant_frames must be at least 1")
        self.run = run
        self.hidden = hidden
        self.state_rows = state_rows
        self.max_lag = max_lag
        self.grant_frames = grant_frames
        # the run's world (its --sim overrides) bounds a chunk's values: a harsher collision penalty is a lower
        # reward, not a forgery
        self.limits = limits
        self.metrics = metrics or IngestMetrics()
        # the short-chunk bounds' counts per actor, for the epoch of the learner's weights version `_epoch`
        self._epoch: int | None = None
        self._epochs: dict[str, _Epoch] = {}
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
            chunk = codec.decode_chunk(payload, hidden=self.hidden, limits=self.limits)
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
        refused = self._short_chunk(chunk, version)
        if refused is not None:
            # dropped, not seen: as for a stale chunk, the same seq may still come as an actor makes it
            m.reject("short_chunk", refused)
            m.frames_dropped("short_chunk", len(chunk))
            return Verdict("rejected", "short_chunk", chunk, lag)
        seqs.add(chunk.seq)
        m.accepted(chunk, lag)
        return Verdict("accepted", None, chunk, lag)

    def _short_chunk(self, chunk: Chunk, version: int) -> str | None:
        """Count `chunk` into its actor's epoch, or say why it is a short chunk no actor makes (the bounds of
        the module's docstring); a refused chunk is not counted."""
        if version != self._epoch:  # a new collection epoch: each trains into a version of its own
            self._epoch, self._epochs = version, {}
        e = self._epochs.setdefault(chunk.actor, _Epoch())
        t = len(chunk)
        frames, rows = e.frames + t, e.rows + 1
        ends = chunk.ends_episode
        if t < SEQ_LEN:
            if rows > ROW_SLACK + frames / FRAMES_PER_ROW:
                return (
                    f"{t}-step chunk of {chunk.actor}: {rows} rows for {frames} frames this epoch, at most "
                    f"{ROW_SLACK} + one per {FRAMES_PER_ROW} frames"
                )
            cuts_allowed = CUT_SLACK + frames // self.grant_frames + e.ends
            if not ends and e.cuts + 1 > cuts_allowed:
                return (
                    f"{t}-step chunk of {chunk.actor} ends no episode: cut {e.cuts + 1} this epoch, at most "
                    f"{cuts_allowed} ({CUT_SLACK} + one per {self.grant_frames} frames + one per episode end)"
                )
        e.frames, e.rows = frames, rows
        e.ends += int(ends)
        e.cuts += int(t < SEQ_LEN and not ends)
        return None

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
