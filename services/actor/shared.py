"""What both actor backends (the simulated one, `services.actor.main`, and the MAVSDK one) use: the metrics every
actor serves and the MAVSDK actor's weights follower over `iarl.wire.weights_client` (docs/architecture.md,
"Roles"). Kept apart so neither backend imports the other.
"""

from __future__ import annotations

import logging
import threading
import time

from services.common import fetch_weights, weights_client

log = logging.getLogger("actor")


class WeightsWatcher:
    """The MAVSDK actor's weights follower: a thin wrapper of `iarl.wire.weights_client.WeightsClient` fed by a
    queue the caller subscribed to the weights key. Pass `learner_key` (and `run`) to load only signed weights."""

    def __init__(
        self,
        q,
        shapes: dict,
        rejects,
        stop: threading.Event,
        *,
        learner_key: str | None = None,
        run: str = "default",
    ) -> None:
        self.client = weights_client(None, run, shapes, rejects, stop, learner_key=learner_key, source=q)

    def take_newer(self, version: int):
        return self.client.take_newer(version)


def fetch_learner_weights(
    session, run: str, runner, wait_s: float, stop: threading.Event, rejects, *, watcher=None
):
    """The learner's current weights (kept for the MAVSDK actor): through `watcher`'s client when given, so
    signature checks and version bounds are shared with its broadcast; else an unsigned one-off client."""
    client = watcher.client if watcher is not None else None
    if client is None:
        shapes = {k: v.shape for k, v in runner.export_weights().items()}
        client = weights_client(session, run, shapes, rejects, stop, source=_NullQueue())
    if client.session is None:
        client.session = session
    return fetch_weights(client, wait_s)


class _NullQueue:
    """A source that never yields: a one-off fetch needs no broadcast."""

    def get(self, timeout: float):
        import queue

        time.sleep(timeout)
        raise queue.Empty


def actor_metrics(actor: str) -> dict:
    """The metrics every actor backend (simulated or MAVSDK) serves, labelled with the actor's name."""
    from iarl import metrics

    def counter(name: str, doc: str):
        return metrics.counter(name, doc, ["actor"]).labels(actor=actor)

    return {
        "frames": counter("iarl_actor_frames_total", "frames flown"),
        "episodes": counter("iarl_actor_episodes_total", "episodes flown"),
        "interventions": counter("iarl_actor_intervened_frames_total", "frames where the expert had control"),
        "chunks": counter("iarl_actor_chunks_published_total", "trajectory chunks published"),
        "version": metrics.gauge("iarl_actor_weights_version", "weights version in use", ["actor"]).labels(
            actor=actor
        ),
        "rejects": metrics.Rejections("weights", log),
    }
