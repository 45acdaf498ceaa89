"""Child-process hygiene and layout shared by everything that starts `iarl` processes."""

from __future__ import annotations

import contextlib
import os
import signal


def die_with_parent() -> None:
    """For a child's `preexec_fn`: the kernel sends it SIGTERM if its parent dies, even by SIGKILL, so an
    orchestrator that is killed outright still leaves no process behind (Linux; elsewhere a no-op)."""
    import ctypes

    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def learner_threads(actors: int, cores: int | None = None) -> int:
    """Torch threads for the learner: every core, up to 8 (more stop paying for this model).

    With flow control (iarl.flow) the actors are idle while the learner updates, so the update may use the
    whole machine; `actors` is kept for callers that size it per cluster. The evaluator runs at a lower
    priority (its share is a stated choice: docs/architecture.md, "Cores").
    """
    del actors
    cores = cores or os.cpu_count() or 1
    return max(1, min(8, cores))
