"""The dataset of flights: every accepted chunk the learner is told to keep, one Parquet row per step, in
`<run-dir>/dataset/` (issue 32).

An acknowledged chunk is deleted from a real drone's spool, so without this the interventions of a day's
flying were gone after the update. The learner keeps the iteration's chunks here before its checkpoint
(`Archive.flush` is called in `Learner.train_iteration` before `save_checkpoint`): an acked chunk's seq is in a
checkpoint on disk, and that checkpoint was saved after the part holding its rows was fsynced, so no acked
row can be missing after a crash. A crash between the part and the checkpoint leaves rows whose chunk is not
acked: the actor resends it and a later part holds it again, so readers dedupe by (actor, seq, t)
(`read_table`, `summary`).

Parts are `part-v<version>-<ns>.parquet`, one per iteration, written atomically (a hidden temporary file,
fsynced, renamed, the folder fsynced); the nanosecond stamp keeps a restarted learner, which repeats a version
number, from overwriting a part of before the crash.

A chunk is from a real drone when its scenario is the MAVSDK actor's REAL_SCENARIO (1000,
services/actor/mavsdk_episodes.py) or negative (the telemetry's -1, "no known map"); the simulation's scenes
are 0..99.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from iarl.config import ACTION_DIM, DEPTH_H, DEPTH_W, N_FEATURES

if TYPE_CHECKING:
    import pyarrow as pa

    from iarl.trajectory import Chunk

REAL_SCENARIO = 1000  # services/actor/mavsdk_episodes.py's; not imported: iarl does not import services
ARCHIVE_MODES = ("real", "sim", "all", "none")
PART_GLOB = "part-*.parquet"
KEY = ("actor", "seq", "t")  # one step of one chunk: what dedup keys on


class DatasetError(Exception):
    """A dataset folder or file that cannot be read or written: one line for the user."""


def is_real(chunk: Chunk) -> bool:
    return chunk.scenario == REAL_SCENARIO or chunk.scenario < 0


def wanted(chunk: Chunk, mode: str) -> bool:
    """Whether `--archive mode` keeps `chunk`."""
    if mode == "all":
        return True
    if mode == "none":
        return False
    return is_real(chunk) == (mode == "real")


def schema() -> pa.Schema:
    import pyarrow as pa

    f32 = pa.float32()
    return pa.schema(
        [
            ("actor", pa.string()),
            ("seq", pa.int64()),
            ("t", pa.int32()),  # the step's index within its episode (chunk t0 + i)
            ("episode", pa.int64()),
            ("version", pa.int32()),  # weights version that flew it
            ("scenario", pa.int32()),
            ("depth", pa.list_(f32, DEPTH_H * DEPTH_W)),  # row-major DEPTH_H x DEPTH_W
            ("features", pa.list_(f32, N_FEATURES)),
            ("action", pa.list_(f32, ACTION_DIM)),
            ("a_ref", pa.list_(f32, ACTION_DIM)),
            ("g", pa.uint8()),
            ("reward", f32),
            ("terminated", pa.uint8()),
            ("truncated", pa.uint8()),
            ("logp", f32),
        ],
        metadata={b"depth_shape": f"{DEPTH_H},{DEPTH_W}".encode()},
    )


def _fixed(arr: np.ndarray, width: int) -> pa.FixedSizeListArray:
    import pyarrow as pa

    flat = np.ascontiguousarray(arr, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), width)


def chunks_table(chunks: Iterable[Chunk]) -> pa.Table:
    """One row per step of `chunks`."""
    import pyarrow as pa

    chunks = list(chunks)
    if not chunks:
        return schema().empty_table()

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(c, name) for c in chunks])

    def per_step(values: list[Any], dtype: str) -> np.ndarray:
        return np.concatenate([np.full(len(c), v, dtype) for c, v in zip(chunks, values, strict=True)])

    cols = {
        "actor": pa.array([c.actor for c in chunks for _ in range(len(c))], pa.string()),
        "seq": per_step([c.seq for c in chunks], "int64"),
        "t": np.concatenate([np.arange(c.t0, c.t0 + len(c), dtype=np.int32) for c in chunks]),
        "episode": per_step([c.episode for c in chunks], "int64"),
        "version": per_step([c.version for c in chunks], "int32"),
        "scenario": per_step([c.scenario for c in chunks], "int32"),
        "depth": _fixed(cat("depth"), DEPTH_H * DEPTH_W),
        "features": _fixed(cat("features"), N_FEATURES),
        "action": _fixed(cat("action"), ACTION_DIM),
        "a_ref": _fixed(cat("a_ref"), ACTION_DIM),
        "g": cat("g").astype(np.uint8),
        "reward": cat("reward").astype(np.float32),
        "terminated": cat("terminated").astype(np.uint8),
        "truncated": cat("truncated").astype(np.uint8),
        "logp": cat("logp").astype(np.float32),
    }
    return pa.table(cols, schema=schema())


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(table: pa.Table, path: Path) -> None:
    """`table` to `path` as Parquet: written to a hidden temporary file, fsynced, renamed, the folder fsynced,
    so `path` is either absent or whole, and on disk once this returns."""
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            pq.write_table(table, f, compression="zstd")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise DatasetError(f"cannot write {path}: {e.strerror or e}") from None


class Archive:
    """The learner's side: `add` the accepted chunks `--archive` keeps, `flush` them as one part before the
    checkpoint. A failed flush (a full disk) keeps them pending for the next one: their seqs go into the next
    checkpoint too, so the next part must hold them."""

    def __init__(self, folder: Path, mode: str = "real") -> None:
        if mode not in ARCHIVE_MODES:
            raise ValueError(f"archive mode {mode!r} not one of {', '.join(ARCHIVE_MODES)}")
        self.folder, self.mode = Path(folder), mode
        self.pending: list[Chunk] = []

    def add(self, chunks: Iterable[Chunk]) -> None:
        self.pending.extend(c for c in chunks if wanted(c, self.mode))

    def flush(self, version: int) -> Path | None:
        """Write what is pending as one part, durable on return; None when nothing is. Raises DatasetError."""
        if not self.pending:
            return None
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise DatasetError(f"cannot make {self.folder}: {e.strerror or e}") from None
        path = self.folder / f"part-v{version:06d}-{time.time_ns()}.parquet"
        write_atomic(chunks_table(self.pending), path)
        self.pending = []
        return path


# --- reading ----------------------------------------------------------------------------------------------------


def parts(folder: Path) -> list[Path]:
    """The parts of a dataset folder, in name order (version, then time); DatasetError if it is none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder} is not a dataset folder (no such folder)")
    return sorted(folder.glob(PART_GLOB))


def _read(path: Path) -> pa.Table:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, schema=schema())
    except (OSError, pa.ArrowException) as e:
        raise DatasetError(f"cannot read {path}: {str(e).splitlines()[0]}") from None


def dedup(table: pa.Table) -> pa.Table:
    """The first row of each (actor, seq, t): a chunk archived before a crash and again after its resend."""
    import pyarrow as pa

    if table.num_rows == 0:
        return table
    idx = pa.array(np.arange(table.num_rows, dtype=np.int64))
    firsts = (
        table.select(list(KEY))
        .append_column("_i", idx)
        .group_by(list(KEY), use_threads=False)
        .aggregate([("_i", "min")])
    )
    keep = np.sort(firsts.column("_i_min").to_numpy())
    return table.take(pa.array(keep))


def read_table(folders: Iterable[Path], deduplicate: bool = True) -> pa.Table:
    """Every part of `folders` as one table (deduplicated by (actor, seq, t) unless told otherwise)."""
    import pyarrow as pa

    tables = [_read(p) for folder in folders for p in parts(folder)]
    table = pa.concat_tables(tables) if tables else schema().empty_table()
    return dedup(table) if deduplicate else table


def summary(folder: Path) -> dict[str, Any]:
    """{parts, rows, duplicates, actors: {actor: {rows, episodes, interventions}}}; an intervention is a
    take-over: a step with g = 1 whose previous step of the same episode had g = 0 (or none)."""
    import pyarrow.compute as pc

    files = parts(folder)
    raw = read_table([folder], deduplicate=False)
    table = dedup(raw)
    actors: dict[str, dict[str, int]] = {}
    for actor in sorted(set(table.column("actor").to_pylist())):
        sub = table.filter(pc.equal(table.column("actor"), actor))
        ep = sub.column("episode").to_numpy()
        t = sub.column("t").to_numpy()
        g = sub.column("g").to_numpy().astype(np.int8)
        order = np.lexsort((t, ep))
        ep, t, g = ep[order], t[order], g[order]
        prev_g = np.concatenate([[0], g[:-1]])
        same_episode = np.concatenate([[False], (ep[1:] == ep[:-1]) & (t[1:] == t[:-1] + 1)])
        onsets = (g == 1) & ~(same_episode & (prev_g == 1))
        actors[actor] = {
            "rows": int(sub.num_rows),
            "episodes": len(set(ep.tolist())),
            "interventions": int(onsets.sum()),
            "intervened_steps": int(g.sum()),
        }
    return {
        "parts": len(files),
        "rows": table.num_rows,
        "duplicates": raw.num_rows - table.num_rows,
        "actors": actors,
    }


def export(folder: Path, out: Path) -> int:
    """Every row of `folder`, deduplicated, in one Parquet file `out` (atomically); returns the rows."""
    table = read_table([folder])
    write_atomic(table, Path(out))
    return table.num_rows


def merge(folders: list[Path], out: Path) -> tuple[int, int]:
    """The rows of `folders`, deduplicated, as one part in the dataset folder `out`; returns (rows, parts
    read). `out` may be one of `folders`: its old parts are removed only once the merged part is on disk."""
    out = Path(out)
    old = [p for f in folders for p in parts(f)]
    table = read_table(folders)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DatasetError(f"cannot make {out}: {e.strerror or e}") from None
    target = out / f"part-merged-{time.time_ns()}.parquet"
    write_atomic(table, target)
    for p in old:
        if p.parent.resolve() == out.resolve():
            p.unlink()  # merged into `target`, which is on disk
    return table.num_rows, len(old)
