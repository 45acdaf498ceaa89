"""`iarl learner`: ingest trajectory chunks, run the algorithm's update every N frames, checkpoint atomically,
broadcast the new weights.

Zenoh's callback only offers chunks to a bounded queue (drops are counted); this thread validates them
(schema, shapes, finite values, sizes), drops duplicates by (actor, sequence number) and chunks older than
`--max-lag` weights versions, and forms iterations. After each update the full training state (weights,
optimizers, beta, version, counters, and the sequence numbers of every chunk trained on) goes to
`<run-dir>/checkpoints/latest.pt` in one atomic write; a restarted learner resumes from it and continues the
version count. The current weights are also served on `iarl/<run>/weights/latest`, so a late-joining actor gets
them at once. With `--signing-key` every weights message is signed (Ed25519 over run, version and hash).

Acknowledgements come after the checkpoint: a chunk's seq is acked on `iarl/<run>/ack/<actor>` only once a
checkpoint that holds its update is on disk, so an acked chunk survives a learner crash and an unacked one is
resent by a spooling actor; a duplicate of a checkpointed chunk is acked again at once (the first ack may have
been lost), a duplicate of one still waiting for its checkpoint is not.

The shape is Sample Factory's learner worker (docs/architecture.md, "Learner"): `Ingest` (ingest.py) judges each
message and keeps the ack bookkeeping, with no Zenoh in it; `Collection` holds the chunks toward the next
iteration and flow control's rule for when they make one; `Learner.train_iteration` updates, checkpoints and
writes versions.jsonl; `EpisodeRecord` (episodes.py) appends how each training episode ended, as the actors
report it, to episodes.jsonl; `_run` opens Zenoh and joins them in a short loop.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from iarl import algorithms
from iarl.board import Board, open_board
from iarl.config import PRESETS, SEQ_MODES
from iarl.dataset import Archive, DatasetError
from services.common import (
    ServiceError,
    add_sim_flag,
    add_standard_args,
    limit_threads,
    open_zenoh,
    run_service,
    setup_logging,
    sim_from_flags,
    start_metrics,
)
from services.learner.episodes import EpisodeRecord
from services.learner.ingest import Ingest, ack_messages
from services.learner.learner_metrics import LearnerMetrics

if TYPE_CHECKING:
    from iarl.flow import GrantLedger
    from iarl.trajectory import Chunk

log = logging.getLogger("learner")
ACK_EVERY_S = 0.5  # how often re-acks of duplicates go out; first acks go right after their checkpoint
# 128 MiB: ~400 chunks of the paper's size (0.3 MB), 32 of the largest the codec accepts (4 MiB), so a flood of
# maximum-size puts during an update costs at most this much beyond the learner's own memory
DEFAULT_QUEUE_MB = 128.0
STATUS_EVERY_S = 1.0
EPISODE_QUEUE = 4096  # episode ends waiting to be written: an update's worth of episodes many times over
# flow control's settling (docs/architecture.md, "Flow control"): once every granted frame is flown, train when
# the queue is empty and no chunk came for SETTLE_QUIET_S, or after SETTLE_MAX_S whatever is still in flight
SETTLE_QUIET_S = 0.1
SETTLE_MAX_S = 1.0


# per-iteration statistics kept in versions.jsonl (Learner.train_iteration)
VERSION_STATS = (
    "intervened_frac",
    "sigma",
    "kl",
    "beta",
    "imitation_loss",
    "explained_variance",
    "update_s",
    "samples_per_s",
)


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl learner", description=__doc__)
    p.add_argument(
        "--algo",
        choices=algorithms.NAMES,
        default="iarl",
        help="algorithm (default: iarl)",
    )
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default="paper",
        help="defaults for the sizes below (default: paper)",
    )
    p.add_argument(
        "--init-from",
        metavar="CHECKPOINT",
        help="start a new run from this checkpoint's (or final_weights.npz's) nets, e.g. `iarl finetune`'s "
        "start-up policy; a run that resumes from its own checkpoint ignores it",
    )
    p.add_argument("--iteration-frames", type=int, help="frames per iteration (paper: 10000)")
    p.add_argument("--epochs", type=int, help="epochs per iteration (paper: 20)")
    p.add_argument(
        "--total-frames", type=int, help="stop after training on this many frames (paper: 1,000,000)"
    )
    p.add_argument(
        "--seq-mode",
        choices=SEQ_MODES,
        default="chunk",
        help="LSTM sequence mode; actors must match (default: chunk)",
    )
    p.add_argument("--device", default="cpu", help="torch device, e.g. cuda (default: cpu)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default: 2)")
    p.add_argument(
        "--linger",
        type=float,
        default=5.0,
        help="seconds to keep serving the final weights after the budget is reached (default: 5)",
    )
    p.add_argument("--max-lag", type=int, help="drop chunks more than this many versions old (default: 2)")
    p.add_argument("--queue", type=int, default=512, help="bounded ingest queue, in chunks (default: 512)")
    p.add_argument(
        "--queue-mb",
        type=float,
        default=DEFAULT_QUEUE_MB,
        help="bound of the ingest queue in MiB of payload: the oldest chunks go first past it "
        f"(default: {DEFAULT_QUEUE_MB:g})",
    )
    p.add_argument(
        "--signing-key",
        metavar="PATH",
        default=os.environ.get("IARL_SIGNING_KEY") or None,
        help="Ed25519 private key (PEM) to sign every weights message with; followers given its public half "
        "(--learner-key) load nothing else (iarl up writes <run-dir>/secrets/learner.key; env IARL_SIGNING_KEY)",
    )
    p.add_argument(
        "--grant-frames",
        type=int,
        default=100,
        help="frames an actor may fly per grant of flow control (default: 100)",
    )
    p.add_argument(
        "--grant-lease",
        type=float,
        default=10.0,
        help="seconds after which an actor that has not come back for a new grant is written off (default: 10)",
    )
    p.add_argument(
        "--run-dir",
        default="runs/default",
        help="checkpoints go to <run-dir>/checkpoints (default: runs/default)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights and minibatch order")
    p.add_argument(
        "--archive",
        choices=("real", "sim", "all", "none"),
        default="real",
        help="which accepted chunks go to <run-dir>/dataset/ as Parquet before they are acked: a real drone's "
        "(scenario 1000 or negative), the simulation's, all or none (default: real; iarl/dataset.py)",
    )
    add_standard_args(p)
    add_sim_flag(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, "learner")
    return run_service("learner", lambda stop: _run(args, stop))


def algo_config(args: argparse.Namespace):
    from iarl.config import dagger_period, preset

    cfg = preset(args.preset)
    changes = {"algo": args.algo, "seq_mode": args.seq_mode, "device": args.device}
    for flag, field in (
        ("iteration_frames", "iteration_frames"),
        ("epochs", "epochs"),
        ("max_lag", "max_policy_lag"),
    ):
        if getattr(args, flag) is not None:
            changes[field] = getattr(args, flag)
    if args.epochs is not None and args.algo == "sl":
        changes["sl_epochs"] = args.epochs
    total = args.total_frames or cfg.total_frames
    algo_cfg = dataclasses.replace(cfg.algo, **changes)
    period = dagger_period(algo_cfg, total)
    return dataclasses.replace(algo_cfg, dagger_aggregate_frames=period), total, cfg


def seqs_to_ranges(seqs: dict[str, set[int]]) -> dict[str, list[list[int]]]:
    """{actor: [[lo, hi], ...]}: plain values for the checkpoint (weights_only loads them), compact for the
    consecutive seqs an actor sends."""
    from iarl.wire import codec

    return {a: [[lo, hi] for lo, hi in codec.seq_ranges(v)] for a, v in sorted(seqs.items()) if v}


def ranges_to_seqs(ranges: dict) -> dict[str, set[int]]:
    out: dict[str, set[int]] = {}
    for actor, items in ranges.items():
        out[str(actor)] = {s for lo, hi in items for s in range(int(lo), int(hi) + 1)}
    return out


class Collection:
    """The chunks accepted toward the next iteration, and flow control's rule for when they make one
    (docs/architecture.md, "Flow control"): enough frames, or every granted frame flown and the last chunks in
    flight settled; an iteration left short by more than half (held episodes, dropped collisions) asks the
    ledger to grant the rest instead."""

    def __init__(self, ledger: GrantLedger, iteration_frames: int, now: float) -> None:
        self.ledger = ledger
        self.iteration_frames = iteration_frames
        self.chunks: list[Chunk] = []
        self.frames = 0
        self.received = 0  # frames accepted since the learner started (the status line's fps)
        self.since = now
        self.last_chunk_at = now
        self.started = now  # when this epoch's collection began (iarl_learner_collect_seconds_total)
        self.complete_since: float | None = None

    def add(self, chunk: Chunk, now: float) -> None:
        self.chunks.append(chunk)
        self.frames += len(chunk)
        self.received += len(chunk)
        self.last_chunk_at = now

    def ready(self, now: float, queue_empty: bool) -> bool:
        """Whether to train now; may extend the ledger's epoch (then not yet)."""
        if self.frames >= self.iteration_frames:
            return True
        if not self.ledger.complete():
            self.complete_since = None
            return False
        # every granted frame is flown: wait a moment for the last chunks in flight, then train
        self.complete_since = self.complete_since or now
        settled = queue_empty and now - self.last_chunk_at >= SETTLE_QUIET_S
        if not settled and now - self.complete_since < SETTLE_MAX_S:
            return False
        if self.frames < self.iteration_frames // 2:
            # held episodes and dropped collisions left the iteration short: grant the rest
            self.ledger.extend(self.iteration_frames - self.frames)
            self.complete_since = None
            return False
        return True

    def take(self) -> tuple[list[Chunk], int]:
        """The iteration's chunks and frames; collection starts again from none."""
        out = self.chunks, self.frames
        self.chunks, self.frames = [], 0
        return out

    def restart(self, now: float) -> None:
        """A new epoch is open (after an update)."""
        self.complete_since, self.started = None, now

    def fps(self, now: float) -> float:
        return self.received / max(now - self.since, 1e-9)


class Learner:
    """The training state of one learner and its iteration step, without Zenoh (docs/architecture.md,
    "Learner"): `train_iteration` updates on one iteration's chunks, checkpoints (with the seqs `Ingest` says
    the checkpoint holds), and writes versions.jsonl; what goes out (acks, weights) goes through the callables
    it is given."""

    def __init__(
        self,
        algo: Any,
        algo_cfg: Any,
        *,
        name: str,
        run: str,
        intervention_penalty: float,
        ingest: Ingest,
        metrics: LearnerMetrics,
        ckpt_path: Path,
        versions_path: Path,
        encode: Callable[[int], bytes],
        version: int = 0,
        frames_total: int = 0,
        archive: Archive | None = None,
        board: Board | None = None,
    ) -> None:
        self.archive = archive  # the dataset (iarl/dataset.py): written before each checkpoint
        self.board = board  # TensorBoard curves (iarl/board.py), keyed by frames trained
        self._last_version_at = time.monotonic()
        self.algo, self.algo_cfg = algo, algo_cfg
        self.name, self.run = name, run
        self.intervention_penalty = intervention_penalty
        self.ingest, self.m = ingest, metrics
        self.ckpt_path, self.versions_path = ckpt_path, versions_path
        self.encode = encode
        self.version, self.frames_total = version, frames_total
        self.weights = encode(version)  # the current weights message: broadcast, and served on weights/latest

    def train_iteration(
        self,
        chunks: list[Chunk],
        frames: int,
        *,
        send_acks: Callable[[], None],
        broadcast: Callable[[bytes], None],
    ) -> dict[str, Any]:
        """Update on `chunks` (`frames` frames), checkpoint, ack what the checkpoint holds (`send_acks`, once it
        is on disk), broadcast the new version (`broadcast`), log; returns the update's statistics."""
        from iarl.algos import Batch, save_checkpoint
        from iarl.algos.checkpoint import CheckpointError

        m, g = self.m, self.m.g
        t0 = time.perf_counter()
        batch = Batch.from_chunks(chunks, self.algo_cfg, self.intervention_penalty)
        stats = self.algo.update(batch)
        elapsed = time.perf_counter() - t0
        self.frames_total += frames
        self.ingest.mark_trained(chunks)
        if stats.get("trained", True):
            self.version += 1
        if stats.get("rejected"):
            m.rejected_batches.inc()
        saved = self.ingest.checkpoint_seqs()
        try:
            self._archive(chunks)  # before the checkpoint: an acked chunk's rows are on disk
            save_checkpoint(
                self.ckpt_path,
                self.algo,
                extra={
                    "version": self.version,
                    "frames_total": self.frames_total,
                    "algo": self.name,
                    "run": self.run,
                    "consumed": seqs_to_ranges(saved),
                },
            )
        except DatasetError as e:
            # the rows are kept pending: the next checkpoint holds these seqs too, so its part must hold them
            m.checkpoint_failures.inc()
            log.error("%s; the checkpoint waits for the dataset: retrying at the next iteration", e)
        except CheckpointError as e:
            # e.g. a full disk: the previous checkpoint is intact; keep training and try again next time.
            # Nothing of this iteration is acked: a crash now would lose it, so the actors keep it.
            m.checkpoint_failures.inc()
            log.error("%s; retrying at the next iteration", e)
        else:
            self.ingest.checkpoint_saved(saved)
            send_acks()  # at once: the actors' spools can let go of what is now on disk
        if stats.get("trained", True):
            self.weights = self.encode(self.version)
            broadcast(self.weights)
            # frames trained at each version: what a report's x-axis needs (eval lines carry versions);
            # the training statistics beside them give the training-time curves (IR of the trained frames)
            row = {"version": self.version, "frames": self.frames_total, "time": time.time()}
            row |= {k: float(stats[k]) for k in VERSION_STATS if k in stats}
            with self.versions_path.open("a") as f:
                f.write(json.dumps(row) + "\n")
            if self.board is not None:
                now = time.monotonic()
                rates = {
                    "frames_per_s": frames / max(now - self._last_version_at, 1e-9),
                    "version": self.version,
                }
                self._last_version_at = now
                self.board.scalars("train", {**stats, **rates}, self.frames_total)
        g["iteration"].set(self.algo.iterations)
        g["version"].set(self.version)
        g["frames"].set(self.frames_total)
        g["last_update_seconds"].set(elapsed)
        m.update_time.inc(elapsed)
        if "samples_per_s" in stats and "update_s" in stats:
            m.samples.inc(float(stats["samples_per_s"]) * float(stats["update_s"]))
        for name in (
            "policy_loss",
            "value_loss",
            "imitation_loss",
            "kl",
            "beta",
            "sigma",
        ):
            if name in stats:
                g[name].set(float(stats[name]))
        log.info(
            "version %d: %d frames, update %.1fs, %s",
            self.version,
            self.frames_total,
            elapsed,
            ", ".join(f"{k} {float(v):.4g}" for k, v in stats.items() if isinstance(v, int | float)),
        )
        return stats

    def _archive(self, chunks: list[Chunk]) -> None:
        """The dataset's part of this iteration (`--archive`), fsynced; raises DatasetError."""
        if self.archive is not None:
            self.archive.add(chunks)
            self.archive.flush(self.version)


def _resume(ckpt_path: Path, algo: Any) -> tuple[int, int, dict[str, set[int]]]:
    """(version, frames trained, consumed seqs) of the checkpoint on disk, loaded into `algo`; (0, 0, {}) with
    none. Anything at `ckpt_path` that is not a usable checkpoint (a folder, a dangling symlink, a file with a bad
    field) is a ServiceError of one line: starting fresh over it would silently drop the run's training so far."""
    from iarl.algos.checkpoint import CheckpointError, restore_checkpoint

    folder = ckpt_path.parent
    if os.path.lexists(folder) and not folder.is_dir():
        # nothing could be saved there: every iteration would fail to checkpoint, and so none would be acked
        raise ServiceError(f"{folder} is not a folder: the learner keeps its checkpoints there; move it away")
    if not os.path.lexists(ckpt_path):  # lexists: a dangling symlink is there, and an error below
        return 0, 0, {}
    try:
        ckpt = restore_checkpoint(ckpt_path, algo, require_extra=("version", "frames_total"))
    except CheckpointError as e:
        raise ServiceError(str(e)) from None
    extra = ckpt["extra"]  # version, frames_total and consumed are checked by restore_checkpoint
    version, frames_total = extra["version"], extra["frames_total"]
    consumed = ranges_to_seqs(extra.get("consumed", {}))
    log.info("resumed from %s: version %d, %d frames trained", ckpt_path, version, frames_total)
    return version, frames_total, consumed


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    limit_threads(args.threads)
    import torch

    from iarl.algos import make_algorithm
    from iarl.config import ModelConfig
    from iarl.flow import GrantLedger
    from iarl.trajectory import ChunkLimits
    from iarl.wire import codec, keys
    from iarl.wire.session import (
        BoundedQueue,
        declare_alive,
        declare_publisher,
        direct,
        put,
        serve_bytes,
        subscribe_to_queue,
    )

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ServiceError("--device cuda asked for, but torch sees no CUDA device: use --device cpu")
    algo_cfg, total_frames, run_cfg = algo_config(args)
    model_cfg = ModelConfig()
    algo = make_algorithm(args.algo, model_cfg, algo_cfg, seed=args.seed)
    ckpt_path = Path(args.run_dir) / "checkpoints" / "latest.pt"
    # seqs of the chunks whose update is in the checkpoint on disk, per actor: exactly what has been acked
    version, frames_total, consumed = _resume(ckpt_path, algo)
    if args.init_from:
        if version > 0 or os.path.lexists(ckpt_path):
            log.info("--init-from %s not used: the run resumes from its own checkpoint", args.init_from)
        else:
            from iarl.finetune import initial_weights

            try:
                loaded = initial_weights(algo, args.init_from)
            except (ValueError, OSError) as e:
                raise ServiceError(f"--init-from {args.init_from}: {e}") from None
            log.info(
                "starting from %s's nets (%s%s): fresh optimizers and counters",
                args.init_from,
                loaded["kind"],
                ", with its value normaliser" if loaded["value_norm"] else "",
            )

    start_metrics(args.metrics_port, args.metrics_host)
    m = LearnerMetrics.create()
    g = m.g

    sign = None
    if args.signing_key:
        from iarl.wire.signing import KeyFileError, Signer

        try:
            sign = Signer(args.signing_key).sign
        except KeyFileError as e:
            raise ServiceError(str(e)) from None
    else:
        log.warning(
            "weights are broadcast unsigned (no --signing-key): followers cannot tell them from forgeries"
        )

    def encode(v: int) -> bytes:
        return codec.encode_weights(v, algo.export_weights(), run=args.run, sign=sign)

    ingest = Ingest(
        args.run,
        hidden=model_cfg.lstm_hidden,
        state_rows=4 if algo_cfg.seq_mode == "chunk" else 0,
        max_lag=algo_cfg.max_policy_lag,
        consumed=consumed,
        metrics=m.ingest_hooks(),
        grant_frames=args.grant_frames,
        limits=ChunkLimits.from_config(sim_from_flags(args.sim)),
    )
    session = open_zenoh(args)
    token = declare_alive(session, args.run, "learner", "learner")
    learner = Learner(
        algo,
        algo_cfg,
        name=args.algo,
        run=args.run,
        intervention_penalty=sim_from_flags(args.sim).intervention_penalty,  # b in r_mix = r - b g
        ingest=ingest,
        metrics=m,
        ckpt_path=ckpt_path,
        versions_path=Path(args.run_dir) / "versions.jsonl",
        encode=encode,
        version=version,
        frames_total=frames_total,
        archive=Archive(Path(args.run_dir) / "dataset", args.archive),
        board=open_board(args.run_dir, "learner"),
    )
    latest_q = serve_bytes(session, keys.weights_latest(args.run), lambda: learner.weights)
    weights_pub = declare_publisher(session, keys.weights(args.run))
    ledger = GrantLedger(
        slice_frames=args.grant_frames,
        lease_s=args.grant_lease,
        on_granted=m.frames_granted.inc,
        on_written_off=m.frames_written_off.inc,
    )
    ledger.open(learner.version, algo_cfg.iteration_frames)

    def on_grant_request(query) -> None:
        # Zenoh's thread: decode, ask the ledger (a lock and some arithmetic), reply
        try:
            payload = query.payload
            req = codec.decode_grant_request(payload.to_bytes() if payload is not None else b"")
            # the router lets a login ask only its own grant/<actor> key (iarl.wire.acl), so the key, not the
            # payload, says who asks: a request naming another actor would spend or write off that one's grant
            try:
                keyed = keys.actor_of_grant_key(args.run, str(query.key_expr))
            except ValueError as e:
                raise codec.WireError("wrong_actor", str(e)) from None
            if keyed != req.actor:
                raise codec.WireError("wrong_actor", f"grant request for {req.actor} on {query.key_expr}")
            query.reply(query.key_expr, codec.encode_grant(ledger.request(req)))
        except codec.WireError as e:
            m.grant_rejects.reject(e.reason, e.detail)
        finally:
            query.drop()

    grant_q = session.declare_queryable(keys.grant_all(args.run), direct(on_grant_request))
    status_key = keys.status(args.run, "learner")
    if args.queue_mb * 1024 * 1024 < codec.MAX_BYTES["traj"]:
        raise ServiceError(
            f"--queue-mb must hold at least one chunk of the largest size ({codec.MAX_BYTES['traj'] // 2**20} MiB)"
        )
    q = BoundedQueue(
        args.queue, "drop_oldest", on_drop=m.queue_drops.inc, max_bytes=int(args.queue_mb * 1024 * 1024)
    )
    sub = subscribe_to_queue(
        session, keys.traj_all(args.run), q, max_bytes=codec.MAX_BYTES["traj"], on_reject=m.rejects.reject
    )

    def count_episode(ep: codec.EpisodeEnd) -> None:
        outcome = "collision" if ep.collision else "success" if ep.success else "other"
        m.training_episodes.labels(outcome=outcome).inc()

    episodes = EpisodeRecord(
        args.run, Path(args.run_dir) / "episodes.jsonl", m.episode_rejects.reject, on_recorded=count_episode
    )
    episode_q = BoundedQueue(EPISODE_QUEUE, "drop_oldest", on_drop=m.episode_drops.inc)
    episode_sub = subscribe_to_queue(
        session,
        keys.episode_all(args.run),
        episode_q,
        max_bytes=codec.MAX_BYTES["episode"],
        on_reject=m.episode_rejects.reject,
    )

    def record_episodes() -> None:
        for msg in episode_q.drain():
            episodes.offer(msg.payload, msg.key, learner.frames_total + collection.frames)

    weights_pub.put(learner.weights)
    g["version"].set(learner.version)
    g["frames"].set(learner.frames_total)
    g["beta"].set(float(getattr(algo, "beta", 0.0)))
    g["sigma"].set(algo.sigma())

    now = time.monotonic()
    collection = Collection(ledger, algo_cfg.iteration_frames, now)
    last_ack = last_status = now
    done = learner.frames_total >= total_frames
    log.info(
        "learning %s (%s mode): %d frames per iteration, %d epochs, until %d frames",
        args.algo,
        algo_cfg.seq_mode,
        algo_cfg.iteration_frames,
        algo_cfg.epochs,
        total_frames,
    )

    def send_acks() -> None:
        nonlocal last_ack
        for actor, payload in ack_messages(ingest.take_acks()):
            # reliable and blocking: a dropped ack makes the actor resend its chunk (or wait its grant out)
            put(session, keys.ack(args.run, actor), payload)
        last_ack = time.monotonic()

    def publish_status(state: str) -> None:
        status = {
            "state": state,
            "version": learner.version,
            "frames": learner.frames_total,
            "pending": collection.frames,
            "total": total_frames,
            "fps": collection.fps(time.monotonic()),
            "iteration": algo.iterations,
        }
        # blocking, unlike a default put: "done" right after the final weights' 2 MB broadcast was dropped
        # from a full link queue, and an evaluator that never hears it never tests the final version
        put(session, status_key, json.dumps(status).encode())

    # Sample Factory's learner-worker shape: take what arrived, let Ingest judge it, and train once flow control
    # says the iteration is formed; acks and status go out on their clocks in between
    try:
        while not stop.is_set() and not done:
            try:
                msg = q.get(timeout=0.1)
            except queue.Empty:
                msg = None
            if msg is not None:
                verdict = ingest.offer(msg.payload, msg.key, learner.version)
                if verdict.outcome == "accepted":
                    collection.add(verdict.chunk, time.monotonic())
            now = time.monotonic()
            if episode_q.qsize():
                record_episodes()
            if now - last_ack >= ACK_EVERY_S and ingest.to_ack:
                send_acks()
            if now - last_status >= STATUS_EVERY_S:
                g["queue_depth"].set(q.qsize())
                g["pending_frames"].set(collection.frames)
                publish_status("collecting")
                last_status = now
            if not collection.ready(now, q.qsize() == 0):
                continue
            ledger.close()
            m.grant_wait.inc(time.monotonic() - collection.started)
            publish_status("updating")
            chunks, frames = collection.take()
            learner.train_iteration(chunks, frames, send_acks=send_acks, broadcast=weights_pub.put)
            done = learner.frames_total >= total_frames
            if not done:
                ledger.open(learner.version, algo_cfg.iteration_frames)
            collection.restart(time.monotonic())
        if ingest.to_ack:
            send_acks()
        record_episodes()
        publish_status("done" if done else "stopped")
        m.g["done"].set(1 if done else 0)
        if done:
            # A put leaves asynchronously and closing the session can drop it: without this the final
            # version's broadcast was lost whenever the learner exited right after it. Send it again and
            # keep answering weights/latest a moment, so the evaluator and late actors get it.
            weights_pub.put(learner.weights)
            linger_end = time.monotonic() + args.linger
            while not stop.wait(min(1.0, max(0.0, linger_end - time.monotonic()))):
                if time.monotonic() >= linger_end:
                    break
                publish_status("done")  # said again through the linger: one lost message does not decide it
    finally:
        sub.undeclare()
        episode_sub.undeclare()
        grant_q.undeclare()
        latest_q.undeclare()
        weights_pub.undeclare()
        token.undeclare()
        session.close()
        if learner.board is not None:
            learner.board.close()
    log.info(
        "finished at version %d, %d frames" if done else "stopped at version %d, %d frames",
        learner.version,
        learner.frames_total,
    )
    return 0
