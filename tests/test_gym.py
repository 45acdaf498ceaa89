"""`gymnasium.make("iarl/Navigation-v0", ...)`: registered by `import iarl.sim` without PyBullet, its options are
SimConfig fields, and Gymnasium's own checker passes on what it makes."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import iarl.sim  # noqa: F401  (registers the id)
from iarl.config import SimConfig
from iarl.sim.env import NavigationEnv
from iarl.sim.gym_registration import ENV_ID, sim_from_options


def _make(**kw):
    env = gymnasium.make(ENV_ID, **kw)
    assert isinstance(env.unwrapped, NavigationEnv)
    return env


def test_importing_iarl_sim_registers_the_id_without_importing_pybullet() -> None:
    code = (
        "import sys, gymnasium, iarl.sim; "
        "assert 'iarl/Navigation-v0' in gymnasium.registry, 'not registered'; "
        "assert 'pybullet' not in sys.modules, 'pybullet imported'; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_the_module_prefixed_id_makes_the_env_in_a_fresh_process() -> None:
    # Gymnasium imports the module named before the colon: no `import iarl.sim` needed first
    code = (
        "import gymnasium; env = gymnasium.make('iarl.sim:iarl/Navigation-v0', scenes=[3]); "
        "obs, info = env.reset(seed=0); print(info['scenario'], obs['depth'].shape, obs['features'].shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "3 (30, 45) (120,)"


def test_flat_options_and_sim_mapping_set_simconfig_fields() -> None:
    env = _make(collision_penalty=50, sim={"max_steps": 300, "collision_penalty": 10}, scenes=[0, 1])
    try:
        cfg = env.unwrapped.cfg
        # the flat field wins over sim=; the rest of sim= is kept; everything else is the default
        assert cfg.collision_penalty == 50 and cfg.max_steps == 300
        assert cfg.max_tilt == SimConfig().max_tilt
        assert [s.index for s in env.unwrapped.scenes] == [0, 1]
    finally:
        env.close()


def test_a_simconfig_instance_and_list_values_are_taken() -> None:
    base = SimConfig(max_tilt=0.2)
    cfg = sim_from_options(base, start=[4.0, -1.0])
    assert cfg.max_tilt == 0.2 and cfg.start == (4.0, -1.0)
    hash(cfg)  # still a hashable frozen config


@pytest.mark.parametrize(
    ("split", "indices"), [("train", range(0, 80)), ("validation", range(80, 90)), ("test", range(90, 100))]
)
def test_split_picks_the_scenes_iarl_flies(split: str, indices: range) -> None:
    env = _make(split=split, render=False)
    try:
        assert [s.index for s in env.unwrapped.scenes] == list(indices)
    finally:
        env.close()


def test_an_unknown_option_is_a_type_error_naming_it() -> None:
    with pytest.raises(TypeError, match="colision_penalty"):
        gymnasium.make(ENV_ID, colision_penalty=50)
    with pytest.raises(TypeError, match="sim=.*nope"):
        gymnasium.make(ENV_ID, sim={"nope": 1})
    with pytest.raises(ValueError, match="scene indices"):
        gymnasium.make(ENV_ID, scenes=[100])
    with pytest.raises(ValueError, match="no render modes"):
        gymnasium.make(ENV_ID, render_mode="rgb_array")


@pytest.mark.parametrize(
    "options",
    [
        {},
        # the noisy and delayed observations draw from the env's seeded generator: reset(seed) must reproduce them
        {"depth_noise": 0.05, "scalar_noise": 0.05, "obs_delay_steps": 3},
    ],
    ids=["default", "noisy-delayed"],
)
def test_gymnasium_env_checker_passes(options: dict) -> None:
    env = _make(scenes=[0, 1, 2], **options)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the checker's warnings are failures too
            # the unwrapped env, as the checker asks; the spec is there, so the render check runs as well
            check_env(env.unwrapped, skip_render_check=False)
    finally:
        env.close()


def test_the_made_env_flies_an_episode_within_its_spaces_and_ends_itself() -> None:
    env = _make(scenes=[5], max_steps=40)
    try:
        obs, info = env.reset(seed=7)
        assert env.observation_space.contains(obs) and info["scenario"] == 5
        for _ in range(1000):
            obs, r, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
            assert env.observation_space.contains(obs) and isinstance(r, float)
            if terminated or truncated:
                break
        # no TimeLimit in the spec: the env's own max_steps ended it (or it crashed or arrived first)
        assert env.spec.max_episode_steps is None
        assert info["step"] <= 40 and truncated == (info["step"] == 40 and not terminated)
    finally:
        env.close()
