"""PyBullet, imported quietly.

PyBullet's C core prints its build time to stdout on import, which would corrupt `--json` output; the file
descriptor is pointed at /dev/null for the import only.
"""

from __future__ import annotations

import os
import sys


def _import_quietly():
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        import pybullet

        return pybullet
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


pb = _import_quietly()
