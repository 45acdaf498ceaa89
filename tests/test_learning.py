"""Learning on real simulator data: behaviour cloning of the reference policy (the paper's SL baseline).

Frames are flown by pi_ref (the expert has every step) over training scenes and recorded by the same
ChunkRecorder the actors use; SL trains on them; the test checks held-out MSE against the untrained net and
flies the cloned policy alone on a test scene.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from iarl.algos import Batch, make_algorithm
from iarl.config import AlgoConfig, ModelConfig
from iarl.expert.expert import Expert
from iarl.expert.planner import plan_for
from iarl.policy.model import PolicyRunner
from iarl.rollout import ChunkRecorder, run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv

pytestmark = pytest.mark.slow


def _fly_reference(env: NavigationEnv, runner: PolicyRunner, expert: Expert, scenes, seed: int) -> list:
    chunks: list = []
    rng = np.random.default_rng(seed)
    for k, scene in enumerate(scenes):
        expert.reset(scene.index)
        rec = ChunkRecorder("bc", k, 0, scene.index, chunks.append, seq_start=len(chunks) * 1000 + k * 100)
        stats = run_episode(env, runner, expert.act, rng, scene=scene, recorder=rec)
        assert stats.success and not stats.collision  # pi_ref itself must be flying these
    return chunks


def test_behaviour_cloning_of_the_reference_policy_learns_and_flies_a_test_scene():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 inference while flying: more threads only spin
    scenes = scen.generate()
    train, test = scen.split(scenes)
    env = NavigationEnv(scenes=scenes)
    expert = Expert(mode="always")
    # a small data set (a few minutes of flight), so more and smaller steps than the paper's 50 epochs
    algo_cfg = dataclasses.replace(AlgoConfig(seq_mode="chunk"), lr_policy=1e-3, sl_epochs=8, minibatch=8)
    runner = PolicyRunner(ModelConfig(), "chunk")
    train_batch = Batch.from_chunks(_fly_reference(env, runner, expert, train[:10], seed=1), algo_cfg)
    held_batch = Batch.from_chunks(_fly_reference(env, runner, expert, train[60:62], seed=2), algo_cfg)

    sl = make_algorithm("sl", ModelConfig(), algo_cfg, seed=0)
    before = sl.mse(held_batch)
    torch.set_num_threads(threads)
    stats = sl.update(train_batch)
    torch.set_num_threads(1)
    after = sl.mse(held_batch)
    assert np.isfinite(stats["policy_loss"])
    assert after < 0.35 * before, f"held-out MSE {before:.4f} -> {after:.4f}"

    # the cloned policy alone (mean action, no expert) on the two test scenes with the clearest paths
    runner.load_weights(sl.export_weights())
    clearest = sorted(test, key=lambda s: plan_for(s).cost_at(5.0, -1.0))[:2]
    flights = [
        run_episode(env, runner, None, np.random.default_rng(3), scene=s, deterministic=True)
        for s in clearest
    ]
    env.close()
    torch.set_num_threads(threads)
    assert any(f.success and not f.collision for f in flights), f"cloned policy: {flights}"
