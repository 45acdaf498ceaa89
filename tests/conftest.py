"""Fixtures shared by the test modules (plain helpers live in algo_util.py, sim_util.py and cluster_util.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def default_gate():
    """The cached default G, fitted here once (about a minute on 2 cores) before any test starts services that
    load it: otherwise each service fits its own copy at the same time, and a test's deadlines run out."""
    from iarl.expert.gate_fit import ensure_default_gate

    return ensure_default_gate(log=lambda _m: None)


@pytest.fixture(scope="module")
def one_torch_thread():
    """For modules of small nets (`pytestmark = pytest.mark.usefixtures("one_torch_thread")`): one thread is
    faster than two for them, and far faster when the host is busy."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def scenes():
    """The 100 scenes of the default configs: the same lru_cache key Expert and gate.collect use, so they are
    generated (or read from the cache) once per process."""
    from iarl.config import ExpertConfig, ScenarioConfig, SimConfig
    from iarl.sim import scenarios

    return scenarios.generate(ScenarioConfig(), SimConfig(), ExpertConfig())
