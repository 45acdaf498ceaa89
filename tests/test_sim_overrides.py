"""A run's `--sim` world reaches every encoder and decoder of chunks: a harsher collision penalty is a lower
reward the learner trains on, not a chunk the actor dies encoding or the learner refuses as a forgery; and the
run's config.json records the world it ran in."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from cluster_util import run_smoke_up

from iarl import algorithms
from iarl.config import SimConfig, sim_config
from iarl.expert.expert import Decision
from iarl.policy.model import BatchPolicyRunner
from iarl.rollout import ChunkRecorder, Flight
from iarl.trajectory import ChunkError, ChunkLimits
from iarl.wire import codec, keys
from services.learner.ingest import Ingest

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# fast (0.3 rad tilt) drones collide within a hundred steps or so; the penalty is twice the default's
OVERRIDES = ["collision_penalty=50", "max_tilt=0.3"]


def _collided_episode(sim: SimConfig, flies_mean: bool, scenes) -> list:
    """The chunks of the first episode that ends in a collision, flown as the algorithm's actors fly."""
    from iarl.sim.env import NavigationEnv

    env = NavigationEnv(cfg=sim, scenes=scenes[:80])
    runner = BatchPolicyRunner(1)
    rng = np.random.default_rng(0)
    try:
        for _ in range(20):
            chunks: list = []
            recorder = ChunkRecorder("actor0", 1, 0, 0, chunks.append)
            flight = Flight(env, rng, scene=scenes[int(rng.integers(80))], recorder=recorder)
            runner.reset(0)
            while not flight.done:
                flight.record(runner.slot(0))
                obs = flight.obs
                eps = None if flies_mean else rng.standard_normal((1, 2))
                a, lp, _ = runner.step(
                    np.array([0]), obs["depth"][None], obs["features"][None], eps, flies_mean
                )
                # a pilot flying hard in random directions: untrained means only hover, and so would SL's and
                # DAgger's drones, so every algorithm's chunks get a collision the same way
                push = Decision(1, np.clip(rng.normal(0.2, 0.8, 2), -1, 1).astype(np.float32), 1.0)
                flight.advance(push, a[0], float(lp[0]))
            if flight.stats.collision:
                return chunks
    finally:
        env.close()
    raise AssertionError("no episode of 20 collided")


@pytest.mark.parametrize("algo", algorithms.NAMES)
def test_every_algorithm_trains_through_a_collision_in_a_harsher_world(algo, scenes) -> None:
    sim = sim_config(OVERRIDES)
    chunks = _collided_episode(sim, algorithms.spec(algo).policy_mode == "mean", scenes)
    last = chunks[-1]
    assert last.terminated[-1] and last.reward[-1] < -SimConfig().collision_penalty  # below the default bound
    limits = ChunkLimits.from_config(sim)
    with pytest.raises(ChunkError):  # what the actor and the learner did with the default world's bounds
        codec.encode_chunk(last, ChunkLimits.from_config())
    # the actor encodes with its run's bounds, the learner decodes with the same: every chunk is accepted
    ingest = Ingest("r", hidden=128, state_rows=4, max_lag=2, limits=limits)
    for c in chunks:
        verdict = ingest.offer(codec.encode_chunk(c, limits), keys.traj("r", "actor0"), 0)
        assert verdict.outcome == "accepted", verdict
    # and a learner left at the default bounds refuses it with a counted reason, not a crash
    strict = Ingest("r", hidden=128, state_rows=4, max_lag=2)
    assert (
        strict.offer(codec.encode_chunk(last, limits), keys.traj("r", "actor0"), 0).reason == "out_of_range"
    )


@pytest.mark.slow
def test_ppo_with_a_harsher_collision_penalty_trains_past_version_2_and_records_its_world(tmp_path) -> None:
    """`iarl up --algo ppo --sim collision_penalty=50` (and fast drones, so collisions are certain)."""
    flags = ["--algo", "ppo", "--actors", "1", "--envs", "3", *[a for o in OVERRIDES for a in ("--sim", o)]]
    run_dir, versions, episodes = run_smoke_up(tmp_path, flags)
    assert max(v["version"] for v in versions) >= 3, versions
    assert any(e["collision"] for e in episodes), (
        episodes
    )  # the reward the default bounds refused was trained
    # actors fly training scenes only: the validation scenes (80..89) and the test scenes (90..99) never
    assert all(0 <= e["scenario"] < 80 for e in episodes), sorted({e["scenario"] for e in episodes})
    # config.json records the world the children ran in, and it reads back to the same SimConfig
    recorded = json.loads((run_dir / "config.json").read_text())
    assert recorded["args"]["sim"] == OVERRIDES
    world = recorded["config"]["sim"]
    assert world["collision_penalty"] == 50 and world["max_tilt"] == 0.3
    fields = {f.name for f in dataclasses.fields(SimConfig)}
    rebuilt = SimConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in world.items() if k in fields}
    )
    assert rebuilt == sim_config(OVERRIDES)
    assert "out_of_range" not in (run_dir / "logs" / "learner.log").read_text()
