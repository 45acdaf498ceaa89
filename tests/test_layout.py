"""The layering of docs/architecture.md holds: no import cycle, the library never imports a service, and no
module imports another's private name (scripts/check_imports.py reads the source; nothing is imported)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_no_import_cycle_no_upward_or_private_import() -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "check_imports.py")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stdout


def test_every_algorithm_choice_comes_from_the_table() -> None:
    from iarl.algorithms import NAMES
    from services.actor.main import build_parser as actor_parser
    from services.learner.main import build_parser as learner_parser
    from services.up import build_parser as up_parser

    for parser in (actor_parser(), learner_parser(), up_parser()):
        action = next(a for a in parser._actions if a.dest == "algo")
        assert tuple(action.choices) == NAMES
