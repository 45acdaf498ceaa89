"""Fixtures shared by the test modules."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def default_gate():
    """The cached default G, fitted here once (about a minute on 2 cores) before any test starts services that
    load it: otherwise each service fits its own copy at the same time, and a test's deadlines run out."""
    from iarl.expert.gate_fit import ensure_default_gate

    return ensure_default_gate(log=lambda _m: None)
