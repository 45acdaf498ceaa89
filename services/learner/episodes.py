"""The learner's record of training episodes: every `episode` message an actor puts when an episode ends, kept or
dropped, checked and appended to `<run-dir>/episodes.jsonl` (docs/architecture.md, "Learner").

This is the run's training-safety record: how many episodes crashed while the policy learned, and how often the
expert flew. The chunks cannot tell it, because an IARL actor drops a collided episode before publishing it (the
paper trains on none). No Zenoh in here: `_run` in main.py hands over each message with the frames collected so
far, so the record is tested directly.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from iarl.wire import codec, keys

log = logging.getLogger("learner")
RECENT_PER_ACTOR = 1024  # episode ids remembered per actor, to drop a message that arrives twice
MAX_ACTORS = 4096  # actor names remembered: a flood of made-up names (an open router) cannot grow it further


class EpisodeRecord:
    """Appends one line per accepted episode end: the message's fields, plus `frames` (frames collected by the
    learner when it arrived) and `time` (unix seconds). `reject(reason, detail)` counts a refused message
    (e.g. `iarl.metrics.Rejections.reject`); `on_recorded(episode)` sees each accepted one (metrics)."""

    def __init__(
        self,
        run: str,
        path: Path,
        reject: Callable[[str, str], Any],
        on_recorded: Callable[[codec.EpisodeEnd], Any] | None = None,
    ) -> None:
        self.run, self.path, self.reject, self.on_recorded = run, Path(path), reject, on_recorded
        self._recent: dict[str, tuple[deque, set]] = {}
        self.recorded = 0
        self.write_failures = 0

    def offer(self, payload: bytes, key: str, frames: int) -> codec.EpisodeEnd | None:
        """Check one `episode` message that arrived on `key`; append it and return it, or count it and None."""
        try:
            actor = keys.actor_of_episode_key(self.run, key)
            # the router lets a login put only on its own episode/<actor> (iarl.wire.acl): the key says who sent it
            ep = codec.decode_episode(payload, expect_actor=actor)
        except codec.WireError as e:
            self.reject(e.reason, e.detail)
            return None
        except ValueError as e:  # a key of another shape
            self.reject("bad_value", str(e))
            return None
        if ep.actor not in self._recent and len(self._recent) >= MAX_ACTORS:
            self.reject(
                "unknown_actor", f"more than {MAX_ACTORS} actors reported episodes; {ep.actor} refused"
            )
            return None
        order, seen = self._recent.setdefault(ep.actor, (deque(), set()))
        if ep.episode in seen:
            self.reject("duplicate", f"episode {ep.episode} of {ep.actor} again")
            return None
        order.append(ep.episode)
        seen.add(ep.episode)
        if len(order) > RECENT_PER_ACTOR:
            seen.discard(order.popleft())
        row = {**ep.as_row(), "frames": int(frames), "time": round(time.time(), 3)}
        try:
            self.path.parent.mkdir(
                parents=True, exist_ok=True
            )  # the run folder may not exist before a checkpoint
            with self.path.open("a") as f:
                f.write(json.dumps(row) + "\n")
        except OSError as e:  # a full disk costs lines of the record, never the training
            self.write_failures += 1
            if self.write_failures == 1:
                log.warning("cannot write %s (%s): episode ends are counted in Prometheus only", self.path, e)
        self.recorded += 1
        if self.on_recorded is not None:
            self.on_recorded(ep)
        return ep
