"""PyBullet, quietly.

PyBullet's C core prints its build time to stdout (on import or on the first `connect`), which would corrupt
`--json` output; the file descriptor is pointed at /dev/null around those calls only.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


def _libc_fflush() -> None:
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        _libc_fflush()  # C's stdio buffer still holds the text: flush it into /dev/null, not later
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


with quiet_stdout():
    import pybullet as pb  # noqa: E402

__all__ = ["pb", "quiet_stdout"]
