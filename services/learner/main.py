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
from pathlib import Path

from iarl import algorithms
from services.common import (
    ServiceError,
    add_standard_args,
    limit_threads,
    open_zenoh,
    run_service,
    setup_logging,
    start_metrics,
)

log = logging.getLogger("learner")
ACK_EVERY_S = 0.5  # how often re-acks of duplicates go out; first acks go right after their checkpoint
# 128 MiB: ~400 chunks of the paper's size (0.3 MB), 32 of the largest the codec accepts (4 MiB), so a flood of
# maximum-size puts during an update costs at most this much beyond the learner's own memory
DEFAULT_QUEUE_MB = 128.0
STATUS_EVERY_S = 1.0


# per-iteration statistics kept in versions.jsonl (see the iteration loop)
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
        choices=("smoke", "quick", "paper"),
        default="paper",
        help="defaults for the sizes below (default: paper)",
    )
    p.add_argument("--iteration-frames", type=int, help="frames per iteration (paper: 10000)")
    p.add_argument("--epochs", type=int, help="epochs per iteration (paper: 20)")
    p.add_argument(
        "--total-frames", type=int, help="stop after training on this many frames (paper: 1,000,000)"
    )
    p.add_argument(
        "--seq-mode",
        choices=("chunk", "window"),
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
    add_standard_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, "learner")
    return run_service("learner", lambda stop: _run(args, stop))


def algo_config(args: argparse.Namespace):
    from iarl.config import preset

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
    # DAgger's aggregation period scales with the run (the paper: 20 periods of 50,000 in 1M frames), so a
    # short run trains too; never shorter than an iteration
    period = max(algo_cfg.iteration_frames, total // max(1, algo_cfg.dagger_refits))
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


def _run(args: argparse.Namespace, stop: threading.Event) -> int:
    limit_threads(args.threads)
    import torch

    from iarl import metrics
    from iarl.algos import Batch, load_checkpoint, make_algorithm, save_checkpoint
    from iarl.algos.base import CheckpointError
    from iarl.config import ModelConfig
    from iarl.flow import GrantLedger
    from iarl.wire import codec, keys
    from iarl.wire.session import (
        BoundedQueue,
        declare_alive,
        declare_publisher,
        serve_bytes,
        subscribe_to_queue,
    )

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ServiceError("--device cuda asked for, but torch sees no CUDA device: use --device cpu")
    algo_cfg, total_frames, run_cfg = algo_config(args)
    model_cfg = ModelConfig()
    algo = make_algorithm(args.algo, model_cfg, algo_cfg, seed=args.seed)
    ckpt_path = Path(args.run_dir) / "checkpoints" / "latest.pt"
    versions_path = Path(args.run_dir) / "versions.jsonl"
    version, frames_total = 0, 0
    # seqs of the chunks whose update is in the checkpoint on disk, per actor: exactly what has been acked
    consumed: dict[str, set[int]] = {}
    if ckpt_path.is_file():
        try:
            ckpt = load_checkpoint(ckpt_path)
            algo.load_state_dict(ckpt["state"])
            consumed = ranges_to_seqs(ckpt["extra"].get("consumed", {}))
        except (ValueError, RuntimeError, KeyError, TypeError) as e:
            raise ServiceError(f"cannot resume from {ckpt_path}: {e}; move it away to start fresh") from None
        version, frames_total = int(ckpt["extra"]["version"]), int(ckpt["extra"]["frames_total"])
        log.info("resumed from %s: version %d, %d frames trained", ckpt_path, version, frames_total)

    start_metrics(args.metrics_port, args.metrics_host)
    g = {
        name: metrics.gauge(f"iarl_learner_{name}", doc)
        for name, doc in (
            ("iteration", "iterations completed"),
            ("version", "weights version broadcast"),
            ("frames", "frames trained on"),
            ("samples_per_second", "update throughput, samples per second"),
            ("policy_loss", "policy surrogate loss of the last iteration"),
            ("value_loss", "value loss of the last iteration"),
            ("imitation_loss", "imitation loss of the last iteration"),
            ("kl", "mean KL(pi_old || pi_new) on g = 0 steps"),
            ("beta", "adaptive KL penalty coefficient"),
            ("sigma", "policy standard deviation"),
            ("queue_depth", "chunks waiting in the ingest queue"),
            ("policy_lag", "version lag of the last accepted chunk"),
            ("pending_frames", "frames collected toward the next iteration"),
            ("last_update_seconds", "seconds the last update took"),
        )
    }
    chunks_in = metrics.counter("iarl_learner_chunks_accepted_total", "chunks accepted", ["actor"])
    frames_in = metrics.counter("iarl_learner_frames_received_total", "frames in accepted chunks")
    update_time = metrics.counter(
        "iarl_learner_update_seconds_total", "seconds spent in updates (the learner's share of time)"
    )
    duplicates = metrics.counter(
        "iarl_learner_chunks_duplicate_total", "chunks already received (same actor and seq)"
    )
    queue_drops = metrics.counter("iarl_learner_queue_dropped_total", "chunks dropped: ingest queue full")
    lag_hist = metrics.histogram(
        "iarl_learner_policy_lag_versions", "version lag of accepted chunks", buckets=(0, 1, 2, 3, 5, 10)
    )
    rejects = metrics.Rejections("traj", log)
    grant_rejects = metrics.Rejections("grant_request", log)
    rejected_batches = metrics.counter(
        "iarl_learner_batches_rejected_total", "updates rolled back because they made a non-finite state"
    )
    checkpoint_failures = metrics.counter(
        "iarl_learner_checkpoint_failures_total", "checkpoint saves that failed"
    )
    frames_dropped = metrics.counter(
        "iarl_learner_frames_dropped_total",
        "frames received and not trained on, by reason (stale: past --max-lag; duplicate)",
        ["reason"],
    )
    frames_granted = metrics.counter("iarl_learner_frames_granted_total", "frames granted to actors")
    frames_written_off = metrics.counter(
        "iarl_learner_frames_written_off_total", "granted frames of actors that went silent (lease expired)"
    )
    grant_wait = metrics.counter(
        "iarl_learner_collect_seconds_total", "seconds the learner waited for granted frames to arrive"
    )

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

    session = open_zenoh(args)
    token = declare_alive(session, args.run, "learner", "learner")
    current = {"bytes": encode(version)}
    latest_q = serve_bytes(session, keys.weights_latest(args.run), lambda: current["bytes"])
    weights_pub = declare_publisher(session, keys.weights(args.run))
    ledger = GrantLedger(
        slice_frames=args.grant_frames,
        lease_s=args.grant_lease,
        on_granted=frames_granted.inc,
        on_written_off=frames_written_off.inc,
    )
    ledger.open(version, algo_cfg.iteration_frames)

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
            grant_rejects.reject(e.reason, e.detail)
        finally:
            query.drop()

    grant_q = session.declare_queryable(keys.grant_all(args.run), on_grant_request)
    status_key = keys.status(args.run, "learner")
    if args.queue_mb * 1024 * 1024 < codec.MAX_BYTES["traj"]:
        raise ServiceError(
            f"--queue-mb must hold at least one chunk of the largest size ({codec.MAX_BYTES['traj'] // 2**20} MiB)"
        )
    q = BoundedQueue(
        args.queue, "drop_oldest", on_drop=queue_drops.inc, max_bytes=int(args.queue_mb * 1024 * 1024)
    )
    sub = subscribe_to_queue(
        session, keys.traj_all(args.run), q, max_bytes=codec.MAX_BYTES["traj"], on_reject=rejects.reject
    )
    weights_pub.put(current["bytes"])
    g["version"].set(version)
    g["frames"].set(frames_total)
    g["beta"].set(float(getattr(algo, "beta", 0.0)))
    g["sigma"].set(algo.sigma())

    hidden = model_cfg.lstm_hidden
    state_rows = 4 if algo_cfg.seq_mode == "chunk" else 0
    seen: dict[str, set[int]] = {
        a: set(v) for a, v in consumed.items()
    }  # consumed + waiting for a checkpoint
    trained: dict[str, set[int]] = {}  # trained on, not yet in a checkpoint on disk (a save failed)
    to_ack: dict[str, list[int]] = {}
    pending: list = []
    pending_frames = 0
    last_ack = last_status = last_chunk_at = time.monotonic()
    complete_since: float | None = None
    collect_start = time.monotonic()
    ingest_start, ingested = time.monotonic(), 0
    done = frames_total >= total_frames
    log.info(
        "learning %s (%s mode): %d frames per iteration, %d epochs, until %d frames",
        args.algo,
        algo_cfg.seq_mode,
        algo_cfg.iteration_frames,
        algo_cfg.epochs,
        total_frames,
    )

    def send_acks() -> None:
        for actor, seqs in to_ack.items():
            # MAX_ACK_RANGES bounds one message; a long outage can leave more ranges than that to ack
            ranges = codec.seq_ranges(seqs)
            for i in range(0, len(ranges), codec.MAX_ACK_RANGES // 2):
                part = [s for lo, hi in ranges[i : i + codec.MAX_ACK_RANGES // 2] for s in range(lo, hi + 1)]
                session.put(keys.ack(args.run, actor), codec.encode_ack(actor, part))
        to_ack.clear()

    def publish_status(state: str) -> None:
        fps = ingested / max(time.monotonic() - ingest_start, 1e-9)
        status = {
            "state": state,
            "version": version,
            "frames": frames_total,
            "pending": pending_frames,
            "total": total_frames,
            "fps": fps,
            "iteration": algo.iterations,
        }
        session.put(status_key, json.dumps(status).encode())

    try:
        while not stop.is_set() and not done:
            try:
                msg = q.get(timeout=0.1)
            except queue.Empty:
                msg = None
            if msg is not None:
                try:
                    chunk = codec.decode_chunk(msg.payload, hidden=hidden)
                    if keys.actor_of_traj_key(args.run, msg.key) != chunk.actor:
                        raise codec.WireError("bad_value", f"chunk of {chunk.actor} published on {msg.key}")
                    if chunk.state.shape[0] != state_rows:
                        raise codec.WireError(
                            "bad_shape",
                            f"LSTM state rows {chunk.state.shape[0]}: the actor runs another --seq-mode",
                        )
                    lag = version - chunk.version
                    if lag > algo_cfg.max_policy_lag or lag < 0:
                        raise codec.WireError(
                            "stale", f"chunk from version {chunk.version}, learner at {version}"
                        )
                except (codec.WireError, ValueError) as e:
                    if isinstance(e, codec.WireError) and e.reason == "stale":
                        frames_dropped.labels(reason="stale").inc(len(chunk))
                    if isinstance(e, codec.WireError):
                        rejects.reject(e.reason, e.detail)
                    else:
                        rejects.reject("bad_value", str(e))
                else:
                    seqs = seen.setdefault(chunk.actor, set())
                    if chunk.seq in seqs:
                        duplicates.inc()
                        frames_dropped.labels(reason="duplicate").inc(len(chunk))
                        if chunk.seq in consumed.get(chunk.actor, ()):
                            # ack again: the first ack can be lost (the actor restarted meanwhile), and a
                            # spooling actor resends until it hears one; one still waiting for its checkpoint
                            # is acked once that is on disk
                            to_ack.setdefault(chunk.actor, []).append(chunk.seq)
                    else:
                        seqs.add(chunk.seq)
                        pending.append(chunk)
                        pending_frames += len(chunk)
                        ingested += len(chunk)
                        frames_in.inc(len(chunk))
                        chunks_in.labels(chunk.actor).inc()
                        g["policy_lag"].set(lag)
                        lag_hist.observe(lag)
                        last_chunk_at = time.monotonic()
            now = time.monotonic()
            if now - last_ack >= ACK_EVERY_S and to_ack:
                send_acks()
                last_ack = now
            if now - last_status >= STATUS_EVERY_S:
                g["queue_depth"].set(q.qsize())
                g["pending_frames"].set(pending_frames)
                publish_status("collecting")
                last_status = now
            if pending_frames < algo_cfg.iteration_frames:
                if not ledger.complete():
                    complete_since = None
                    continue
                # every granted frame is flown: wait a moment for the last chunks in flight, then train
                complete_since = complete_since or now
                settled = q.qsize() == 0 and now - last_chunk_at >= 0.1
                if not settled and now - complete_since < 1.0:
                    continue
                if pending_frames < algo_cfg.iteration_frames // 2:
                    # held episodes and dropped collisions left the iteration short: grant the rest
                    ledger.extend(algo_cfg.iteration_frames - pending_frames)
                    complete_since = None
                    continue
            # --- one iteration -----------------------------------------------------------------------------
            ledger.close()
            grant_wait.inc(time.monotonic() - collect_start)
            publish_status("updating")
            t0 = time.perf_counter()
            batch = Batch.from_chunks(pending, algo_cfg, run_cfg.sim.intervention_penalty)
            stats = algo.update(batch)
            elapsed = time.perf_counter() - t0
            frames_total += pending_frames
            for c in pending:
                trained.setdefault(c.actor, set()).add(c.seq)
            pending, pending_frames = [], 0
            if stats.get("trained", True):
                version += 1
            if stats.get("rejected"):
                rejected_batches.inc()
            saved = {a: consumed.get(a, set()) | trained.get(a, set()) for a in {*consumed, *trained}}
            try:
                save_checkpoint(
                    ckpt_path,
                    algo,
                    extra={
                        "version": version,
                        "frames_total": frames_total,
                        "algo": args.algo,
                        "run": args.run,
                        "consumed": seqs_to_ranges(saved),
                    },
                )
            except CheckpointError as e:
                # e.g. a full disk: the previous checkpoint is intact; keep training and try again next time.
                # Nothing of this iteration is acked: a crash now would lose it, so the actors keep it.
                checkpoint_failures.inc()
                log.error("%s; retrying at the next iteration", e)
            else:
                for a, seqs in trained.items():
                    to_ack.setdefault(a, []).extend(seqs)
                consumed, trained = saved, {}
                send_acks()  # at once: the actors' spools can let go of what is now on disk
                last_ack = time.monotonic()
            if stats.get("trained", True):
                current["bytes"] = encode(version)
                weights_pub.put(current["bytes"])
                # frames trained at each version: what a report's x-axis needs (eval lines carry versions);
                # the training statistics beside them give the training-time curves (IR of the trained frames)
                row = {"version": version, "frames": frames_total, "time": time.time()}
                row |= {k: float(stats[k]) for k in VERSION_STATS if k in stats}
                with versions_path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
            g["iteration"].set(algo.iterations)
            g["version"].set(version)
            g["frames"].set(frames_total)
            g["last_update_seconds"].set(elapsed)
            update_time.inc(elapsed)
            for name in (
                "samples_per_second",
                "policy_loss",
                "value_loss",
                "imitation_loss",
                "kl",
                "beta",
                "sigma",
            ):
                key = "samples_per_s" if name == "samples_per_second" else name
                if key in stats:
                    g[name].set(float(stats[key]))
            log.info(
                "version %d: %d frames, update %.1fs, %s",
                version,
                frames_total,
                elapsed,
                ", ".join(f"{k} {float(v):.4g}" for k, v in stats.items() if isinstance(v, int | float)),
            )
            done = frames_total >= total_frames
            if not done:
                ledger.open(version, algo_cfg.iteration_frames)
            complete_since, collect_start = None, time.monotonic()
        if to_ack:
            send_acks()
        publish_status("done" if done else "stopped")
        if done and current.get("bytes") is not None:
            # A put leaves asynchronously and closing the session can drop it: without this the final
            # version's broadcast was lost whenever the learner exited right after it. Send it again and
            # keep answering weights/latest a moment, so the evaluator and late actors get it.
            weights_pub.put(current["bytes"])
            stop.wait(args.linger)
    finally:
        sub.undeclare()
        grant_q.undeclare()
        latest_q.undeclare()
        weights_pub.undeclare()
        token.undeclare()
        session.close()
    log.info(
        "finished at version %d, %d frames" if done else "stopped at version %d, %d frames",
        version,
        frames_total,
    )
    return 0
