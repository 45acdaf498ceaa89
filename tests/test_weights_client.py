"""iarl.wire.weights_client.WeightsClient's queue of versions for an in-order follower (the evaluator)."""

from __future__ import annotations

import threading
import time

import numpy as np

from iarl.wire import codec, keys
from iarl.wire.session import BoundedQueue, Message
from iarl.wire.weights_client import WeightsClient


class _Rejects:
    def __init__(self) -> None:
        self.reasons: list[str] = []

    def reject(self, reason: str, detail: str = "") -> None:
        self.reasons.append(reason)


def _follow(versions: range, **kw) -> tuple[list[int], int, _Rejects]:
    """Feed broadcasts of `versions` to a client (no session) and return what `next()` hands out in order."""
    got, skipped, rejects, _ = _follow_client(versions, **kw)
    return got, skipped, rejects


def _follow_client(versions: range, **kw) -> tuple[list[int], int, _Rejects, WeightsClient]:
    """_follow, and the client itself (its validation thread stopped)."""
    source = BoundedQueue(64, "drop_oldest")
    stop = threading.Event()
    skipped = []
    rejects = _Rejects()
    client = WeightsClient(
        None, "run1", {"w": (3,)}, rejects, stop, source=source, on_skip=lambda: skipped.append(1), **kw
    )
    try:
        for v in versions:
            source.put(
                Message(keys.weights("run1"), codec.encode_weights(v, {"w": np.full(3, v, np.float32)}))
            )
        deadline = time.monotonic() + 10
        while not source.empty() and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)  # the last one decoded and placed
        got = []
        while (w := client.next()) is not None:
            got.append(w.version)
        return got, len(skipped), rejects, client
    finally:
        stop.set()


def test_versions_it_will_not_test_do_not_push_out_the_next_one_it_must() -> None:
    # an evaluator testing every 5th version, busy while versions 1..12 arrive, with room for 4 waiting
    got, skipped, rejects = _follow(range(1, 13), keep=4, wanted=lambda v: v % 5 == 0)
    assert got == [5, 10] and skipped == 0 and not rejects.reasons
    # without the filter the 4 newest crowd version 5 out: the study would miss the test at 10,000 frames
    got, skipped, _ = _follow(range(1, 13), keep=4)
    assert got == [9, 10, 11, 12] and skipped == 8


def test_a_final_version_learned_after_its_broadcast_is_still_there_to_test() -> None:
    # the learner's last version (12) is not a multiple of 5, and its "done" reached the evaluator only after
    # the broadcast had been turned away: the client keeps that broadcast aside, so the learner need not be alive
    got, _, _, client = _follow_client(range(1, 13), keep=4, wanted=lambda v: v % 5 == 0)
    assert got == [5, 10]
    assert client.passed_over(11) is None  # not the newest turned away: only the last one is kept
    w = client.passed_over(12)
    assert w is not None and w.version == 12 and float(w.tensors["w"][0]) == 12.0
    assert client.held == 12 and client.passed_over(12) is None  # handed out once
