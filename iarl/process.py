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
    """Torch threads for the learner: the cores the actors and the evaluator leave free, at least 1.

    On 2 cores a 2-thread learner next to busy actors is several times slower than a 1-thread one:
    its threads meet at every op's barrier, and one of them is always waiting for a core.
    """
    cores = cores or os.cpu_count() or 1
    return max(1, min(8, cores - actors - 1))
