"""Child-process hygiene shared by everything that starts `iarl` processes."""

from __future__ import annotations

import contextlib
import signal


def die_with_parent() -> None:
    """For a child's `preexec_fn`: the kernel sends it SIGTERM if its parent dies, even by SIGKILL, so an
    orchestrator that is killed outright still leaves no process behind (Linux; elsewhere a no-op)."""
    import ctypes

    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
