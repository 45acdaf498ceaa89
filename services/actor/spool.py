"""The real-drone actor's on-disk spool: every recorded chunk stays on disk until the learner acknowledges it.

Real-flight data is precious, so a chunk is written before it is published, one file per chunk named by its
sequence number and weights version (`<seq>-v<version>.chunk`, the encoded `traj` message), atomically:
written to a temporary name, fsynced, renamed, and the directory fsynced, so a crash leaves either the whole
file or none. Files are resent until an ack (`iarl/<run>/ack/<actor>`, `iarl.wire.codec.decode_ack`) names
their seq, then deleted. A restarted actor finds its unacknowledged files and sends them again; the learner
drops duplicates by seq.

Resends back off per file (doubling up to `max_backoff_s`) and are rate-limited by the caller, so a learner
that stays away costs a bounded trickle rather than a flood; when a learner (re)appears the caller calls
`reset_backoff`, so the backlog goes out at once, oldest first, before the learner's version moves on.
Chunks the learner can no longer take (weights older than its version minus its --max-lag: it rejects them
as stale and never acknowledges them) are `retire`d into `stale/` beside the spool: kept, never resent. The
spool is bounded by `max_bytes`: past it the oldest files go first, counted and logged.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("actor.spool")
_NAME = re.compile(r"(\d{1,20})-v(\d{1,19})\.chunk")


@dataclass
class _Entry:
    size: int
    version: int
    next_send: float  # monotonic time of the next (re)send
    backoff: float
    sends: int = 0


class Spool:
    def __init__(
        self,
        directory: Path | str,
        *,
        resend_after_s: float = 2.0,
        max_backoff_s: float = 60.0,
        max_bytes: int = 1 << 30,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if resend_after_s <= 0 or max_backoff_s < resend_after_s:
            raise ValueError("need 0 < resend_after_s <= max_backoff_s")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.resend_after_s, self.max_backoff_s, self.max_bytes = resend_after_s, max_backoff_s, max_bytes
        self.clock = clock
        self.entries: dict[int, _Entry] = {}
        self.evicted = 0
        self.acked = 0
        now = clock()
        # a write interrupted by a crash was never renamed, so it is incomplete: drop it
        for tmp in self.dir.glob(".*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()
        for path in self.dir.iterdir():
            m = _NAME.fullmatch(path.name)
            if m is not None:
                self.entries[int(m.group(1))] = _Entry(
                    path.stat().st_size, int(m.group(2)), now, resend_after_s
                )
        if self.entries:
            log.info("spool %s: %d unacknowledged chunks from before, resending", self.dir, len(self.entries))

    def path(self, seq: int, version: int | None = None) -> Path:
        v = self.entries[seq].version if version is None else version
        return self.dir / f"{seq:020d}-v{v}.chunk"

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def bytes(self) -> int:
        return sum(e.size for e in self.entries.values())

    def put(self, seq: int, version: int, data: bytes) -> None:
        """Write one chunk atomically; the caller sends it now, so its first resend is `resend_after_s` away."""
        if seq in self.entries:
            return
        self.write_file(seq, version, data)
        self.register(seq, version, len(data))

    def write_file(self, seq: int, version: int, data: bytes) -> None:
        """The durable part of `put`: the file written, fsynced, renamed, the folder fsynced. It touches only
        this chunk's files, so a writer thread may run it (`SpoolWriter`) while the actor's loop reads the spool."""
        final = self.dir / f"{seq:020d}-v{version}.chunk"
        tmp = self.dir / f".{seq}.tmp"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        self._fsync_dir()

    def register(self, seq: int, version: int, size: int) -> None:
        """The bookkeeping part of `put`, on the caller's thread: a chunk on disk, sent now."""
        if seq in self.entries:
            return
        self.entries[seq] = _Entry(size, version, self.clock() + self.resend_after_s, self.resend_after_s, 1)
        self._evict()

    def _fsync_dir(self) -> None:
        with contextlib.suppress(OSError):  # not every filesystem lets a directory be fsynced
            fd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def _evict(self) -> None:
        total = self.bytes
        while total > self.max_bytes and len(self.entries) > 1:
            seq = min(self.entries)
            total -= self.entries[seq].size
            self._remove(seq)
            self.evicted += 1
            log.warning(
                "spool over %d bytes: dropped the oldest unacknowledged chunk %d", self.max_bytes, seq
            )

    def _remove(self, seq: int) -> None:
        if seq not in self.entries:
            return
        path = self.path(seq)
        del self.entries[seq]
        with contextlib.suppress(FileNotFoundError):
            path.unlink()

    def reset_backoff(self) -> None:
        """Everything is due now, with the base backoff again (a learner has just come up)."""
        now = self.clock()
        for e in self.entries.values():
            e.next_send, e.backoff, e.sends = now, self.resend_after_s, 0

    def retire(self, min_version: int) -> list[int]:
        """Move chunks of weights older than `min_version` to `stale/` (kept, never resent); their seqs."""
        old = sorted(seq for seq, e in self.entries.items() if e.version < min_version)
        if old:
            stale = self.dir / "stale"
            stale.mkdir(exist_ok=True)
            for seq in old:
                path = self.path(seq)
                del self.entries[seq]
                with contextlib.suppress(FileNotFoundError):
                    os.replace(path, stale / path.name)
            self._fsync_dir()
        return old

    def take_due(self, limit: int) -> list[tuple[int, bytes]]:
        """Up to `limit` chunks due for a (re)send, oldest first, with their next resend scheduled."""
        now = self.clock()
        due = sorted(seq for seq, e in self.entries.items() if e.next_send <= now)[: max(0, limit)]
        out = []
        for seq in due:
            e = self.entries[seq]
            try:
                data = self.path(seq).read_bytes()
            except FileNotFoundError:  # deleted under us: nothing to send
                del self.entries[seq]
                continue
            if e.sends:
                e.backoff = min(e.backoff * 2.0, self.max_backoff_s)
            e.sends += 1
            e.next_send = now + e.backoff
            out.append((seq, data))
        return out

    def ack(self, seqs: Iterable[int]) -> int:
        """Delete the acknowledged chunks; returns how many of ours were among `seqs`."""
        n = 0
        for seq in seqs:
            if seq in self.entries:
                self._remove(seq)
                n += 1
        self.acked += n
        return n

    def ack_ranges(self, ranges: Iterable[tuple[int, int]]) -> int:
        """`ack` for inclusive ranges (an Ack's), without expanding ranges wider than the spool."""
        ranges = tuple(ranges)
        ours = [seq for seq in self.entries if any(lo <= seq <= hi for lo, hi in ranges)]
        return self.ack(ours)


class SpoolWriter:
    """Writes chunks into a `Spool` on its own thread, so the actor's 10 Hz loop never waits on fsync.

    On a companion computer's SD card one chunk's two fsyncs took up to 1.5 s; inside the loop that stopped the
    setpoint stream long enough for PX4's offboard-loss failsafe. `submit` only queues; the thread writes each
    chunk durably (`Spool.write_file`) and hands it back through `written()`, which the loop drains once a tick to
    register and publish it: a chunk still goes on the wire only once it is on disk. `flush` waits (bounded)
    for the queue to empty, at the end. The queue is bounded: when it is full (the disk has stopped keeping up)
    `submit` writes on the caller's thread instead, so no chunk is dropped.
    """

    def __init__(self, spool: Spool, capacity: int = 256) -> None:
        self.spool = spool
        self._todo: queue.Queue = queue.Queue(maxsize=capacity)
        self._done: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self.failed = 0
        self._thread = threading.Thread(target=self._run, name="spool-writer", daemon=True)
        self._thread.start()

    def submit(self, seq: int, version: int, data: bytes) -> None:
        try:
            self._todo.put_nowait((seq, version, data))
        except queue.Full:
            log.warning(
                "spool writer %d chunks behind: writing chunk %d on the actor's thread",
                self._todo.qsize(),
                seq,
            )
            self._write(seq, version, data)

    def written(self) -> list[tuple[int, int, bytes, bool]]:
        """(seq, version, data, on disk) of the chunks written since the last call; on disk is False where the
        write failed (the chunk is sent once, without a copy)."""
        out = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self._done.get_nowait())
        return out

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until every submitted chunk is written (at most `timeout_s`); True when none is left."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._todo.unfinished_tasks == 0:
                return True
            time.sleep(0.01)
        return self._todo.unfinished_tasks == 0

    def close(self, timeout_s: float = 10.0) -> None:
        self.flush(timeout_s)
        self._stop.set()
        self._thread.join(timeout=1.0)

    def _write(self, seq: int, version: int, data: bytes) -> None:
        try:
            self.spool.write_file(seq, version, data)
        except OSError as e:
            self.failed += 1
            log.error("could not spool chunk %d (%s): it is sent without a copy on disk", seq, e)
            self._done.put((seq, version, data, False))
            return
        self._done.put((seq, version, data, True))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                seq, version, data = self._todo.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._write(seq, version, data)
            finally:
                self._todo.task_done()
