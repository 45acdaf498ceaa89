"""The validation split: ten of the paper's 90 training scenes held out for every choice, never flown by actors
and never seen by G's fit; the ten test scenes flown only for the report."""

from __future__ import annotations

import pytest

from iarl.config import ScenarioConfig
from iarl.sim import scenarios as scen


def test_train_validation_and_test_scenes_are_disjoint_and_cover_the_hundred(scenes) -> None:
    parts = {name: scen.subset(scenes, name) for name in scen.SPLITS}
    index = {name: {s.index for s in part} for name, part in parts.items()}
    assert index["train"] == set(range(80))
    assert index["validation"] == set(range(80, 90))
    assert index["test"] == set(range(90, 100))  # the paper's 10 test scenes, unchanged
    assert set().union(*index.values()) == set(range(100))
    train, test = scen.split(scenes)
    assert train == parts["train"] and test == parts["test"]
    with pytest.raises(ValueError):
        scen.subset(scenes, "holdout")
    with pytest.raises(ValueError):
        scen.subset(scenes, "train", ScenarioConfig(n_validation=95))


def test_what_actors_and_g_fly_is_the_train_split_only(scenes, monkeypatch) -> None:
    from iarl.expert import gate_fit
    from iarl.sim.env import NavigationEnv

    env = NavigationEnv(render=False)
    try:
        assert {s.index for s in env.scenes} == set(range(80))  # the default world of actors and tools
    finally:
        env.close()
    seen: list[int] = []
    real = NavigationEnv.reset

    def reset(self, *, seed=None, options=None):
        obs, info = real(self, seed=seed, options=options)
        seen.append(info["scenario"])
        return obs, info

    monkeypatch.setattr(NavigationEnv, "reset", reset)
    gate_fit.collect(300, workers=1)  # in this process, so the patched reset sees every episode
    assert seen and max(seen) < 80, sorted(set(seen))
