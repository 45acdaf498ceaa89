"""The learner's Prometheus metrics (docs/architecture.md, "Learner"): one `LearnerMetrics` per process, and the
counting hooks `Ingest` takes from it."""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING

from services.learner.ingest import IngestMetrics

if TYPE_CHECKING:
    from prometheus_client import Counter, Gauge, Histogram

    from iarl.metrics import Rejections
    from iarl.trajectory import Chunk

log = logging.getLogger("learner")


@dataclasses.dataclass
class LearnerMetrics:
    """The learner's Prometheus metrics, created once per process (`iarl.metrics` returns existing ones)."""

    g: dict[str, Gauge]  # gauges by short name: iarl_learner_<name>
    chunks_in: Counter
    frames_in: Counter
    samples: Counter
    update_time: Counter
    duplicates: Counter
    queue_drops: Counter
    episode_drops: Counter
    lag_hist: Histogram
    rejects: Rejections
    grant_rejects: Rejections
    episode_rejects: Rejections
    training_episodes: Counter
    rejected_batches: Counter
    checkpoint_failures: Counter
    frames_dropped: Counter
    frames_granted: Counter
    frames_written_off: Counter
    grant_wait: Counter

    @classmethod
    def create(cls) -> LearnerMetrics:
        from iarl import metrics

        g = {
            name: metrics.gauge(f"iarl_learner_{name}", doc)
            for name, doc in (
                ("iteration", "iterations completed"),
                ("version", "weights version broadcast"),
                ("frames", "frames trained on"),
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
                # 1 once --total-frames is trained: a learner that exits then is finished, not down (the alerts
                # of deploy/prometheus/rules tell the two apart by it)
                ("done", "1 once the run's frame budget is trained, else 0"),
            )
        }
        return cls(
            g=g,
            chunks_in=metrics.counter("iarl_learner_chunks_accepted_total", "chunks accepted", ["actor"]),
            frames_in=metrics.counter("iarl_learner_frames_received_total", "frames in accepted chunks"),
            samples=metrics.counter(
                "iarl_learner_samples_trained_total",
                "samples trained (frames x epochs): over iarl_learner_update_seconds_total, the update's speed",
            ),
            update_time=metrics.counter(
                "iarl_learner_update_seconds_total", "seconds spent in updates (the learner's share of time)"
            ),
            duplicates=metrics.counter(
                "iarl_learner_chunks_duplicate_total", "chunks already received (same actor and seq)"
            ),
            queue_drops=metrics.counter(
                "iarl_learner_queue_dropped_total", "chunks dropped: ingest queue full"
            ),
            episode_drops=metrics.counter(
                "iarl_learner_episode_queue_dropped_total", "episode ends dropped: their queue was full"
            ),
            lag_hist=metrics.histogram(
                "iarl_learner_policy_lag_versions",
                "version lag of accepted chunks",
                buckets=(0, 1, 2, 3, 5, 10),
            ),
            rejects=metrics.Rejections("traj", log),
            grant_rejects=metrics.Rejections("grant_request", log),
            episode_rejects=metrics.Rejections("episode", log),
            training_episodes=metrics.counter(
                "iarl_learner_training_episodes_total",
                "training episodes the actors reported ended, by outcome (collision, success, other)",
                ["outcome"],
            ),
            rejected_batches=metrics.counter(
                "iarl_learner_batches_rejected_total",
                "updates rolled back because they made a non-finite state",
            ),
            checkpoint_failures=metrics.counter(
                "iarl_learner_checkpoint_failures_total", "checkpoint saves that failed"
            ),
            frames_dropped=metrics.counter(
                "iarl_learner_frames_dropped_total",
                "frames received and not trained on, by reason (stale: past --max-lag; duplicate; short_chunk: "
                "short chunks past what grant cuts and episode ends explain)",
                ["reason"],
            ),
            frames_granted=metrics.counter("iarl_learner_frames_granted_total", "frames granted to actors"),
            frames_written_off=metrics.counter(
                "iarl_learner_frames_written_off_total",
                "granted frames of actors that went silent (lease expired)",
            ),
            grant_wait=metrics.counter(
                "iarl_learner_collect_seconds_total",
                "seconds the learner waited for granted frames to arrive",
            ),
        )

    def ingest_hooks(self) -> IngestMetrics:
        """`Ingest`'s counting hooks on these metrics."""

        def accepted(chunk: Chunk, lag: int) -> None:
            self.frames_in.inc(len(chunk))
            self.chunks_in.labels(chunk.actor).inc()
            self.g["policy_lag"].set(lag)
            self.lag_hist.observe(lag)

        return IngestMetrics(
            reject=self.rejects.reject,
            frames_dropped=lambda reason, frames: self.frames_dropped.labels(reason=reason).inc(frames),
            duplicate=self.duplicates.inc,
            accepted=accepted,
        )
