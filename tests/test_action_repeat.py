"""Action repeat (supplement Table S2): pi_theta's draw flies for k steps, a take-over ends the hold, and only
the steps that drew an action carry the policy-gradient terms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from algo_util import SMALL, small_batch, small_cfg

from iarl.algos import make_algorithm
from iarl.algos.iarl import step_discounts
from iarl.config import AlgoConfig, ModelConfig, SimConfig
from iarl.expert.expert import Decision
from iarl.policy.model import PolicyRunner
from iarl.rollout import ChunkRecorder, run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TAKE_OVER = {9, 10, 11}  # steps where the scripted expert has control
A_REF = np.array([0.25, -0.5], np.float32)


def _fly(action_repeat: int, steps: int = 40, with_expert: bool = True) -> list:
    """One recorded episode of `steps` steps on a training scene; the expert takes over at TAKE_OVER."""
    scenes = scen.generate()
    env = NavigationEnv(SimConfig(max_steps=steps), scenes=scenes, render=False)
    runner = PolicyRunner(ModelConfig(), "chunk")
    calls = []

    def expert(_privileged) -> Decision:
        g = int(len(calls) in TAKE_OVER)
        calls.append(g)
        return Decision(g=g, a_ref=A_REF, p=float(g))

    chunks: list = []
    recorder = ChunkRecorder("a", 0, 0, 0, chunks.append)
    run_episode(
        env,
        runner,
        expert if with_expert else None,
        np.random.default_rng(0),
        scenes[0],
        recorder=recorder,
        action_repeat=action_repeat,
    )
    env.close()
    for c in chunks:
        c.check(hidden=runner.hidden_size)
    return chunks


def _steps(chunks: list, name: str) -> np.ndarray:
    return np.concatenate([getattr(c, name) for c in chunks])


def test_a_draw_flies_for_k_steps_and_a_take_over_ends_the_hold() -> None:
    chunks = _fly(action_repeat=4)
    g, sampled, action, logp = (_steps(chunks, k) for k in ("g", "sampled", "action", "logp"))
    n = len(g)
    assert n >= 20 and np.flatnonzero(g).tolist() == sorted(t for t in TAKE_OVER if t < n)
    # draws at 0, 4, 8; the take-over at 9-11 ends the hold begun at 8; draws again at 12, 16, ...
    want = [
        t for t in range(n) if t not in TAKE_OVER and (t < 9 and t % 4 == 0 or t >= 12 and (t - 12) % 4 == 0)
    ]
    assert np.flatnonzero(sampled).tolist() == want
    for t in range(n):
        if g[t]:
            np.testing.assert_array_equal(action[t], A_REF)
        elif not sampled[t]:  # a held step flies (and stores) the draw before it, with that draw's log-prob
            np.testing.assert_array_equal(action[t], action[t - 1])
            assert logp[t] == logp[t - 1]
    draws = action[sampled == 1]
    assert len({tuple(a) for a in draws}) == len(draws)  # every draw is a fresh sample


def test_without_repeat_every_step_the_policy_flies_is_a_draw() -> None:
    chunks = _fly(action_repeat=1)
    g, sampled, action = (_steps(chunks, k) for k in ("g", "sampled", "action"))
    np.testing.assert_array_equal(sampled, 1 - g)
    own = action[g == 0]
    assert len({tuple(a) for a in own}) == len(own)
    with pytest.raises(ValueError, match="action_repeat"):
        _fly(action_repeat=0, steps=2, with_expert=False)


def test_discounts_per_decision_are_the_kth_roots() -> None:
    cfg = AlgoConfig(action_repeat=4)
    assert step_discounts(cfg) == (cfg.gamma, cfg.lam)
    gamma, lam = step_discounts(dataclasses.replace(cfg, discount_per_decision=True))
    assert gamma**4 == pytest.approx(cfg.gamma) and lam**4 == pytest.approx(cfg.lam)
    assert step_discounts(dataclasses.replace(cfg, action_repeat=1, discount_per_decision=True)) == (
        cfg.gamma,
        cfg.lam,
    )


@pytest.mark.parametrize("name", ["iarl", "ppo"])
def test_held_steps_carry_no_ratio(name: str) -> None:
    """The stored log-prob of a held step is not pi_theta(a_t|s_t): the loss must not depend on it."""
    b = small_batch()
    b = dataclasses.replace(b, sampled=b.sampled & (torch.arange(b.n_steps) % 4 == 0))
    forged = dataclasses.replace(b, logp=torch.where(b.sampled, b.logp, torch.full_like(b.logp, -90.0)))
    losses = []
    for batch in (b, forged):
        algo = make_algorithm(name, SMALL, small_cfg(), seed=0)
        t = algo.prepare(batch)
        out = algo.losses(batch, torch.arange(batch.n_rows), t)
        losses.append(out["policy_loss"].item())
    assert losses[0] == losses[1]
    # and the drawn steps do carry it
    moved = dataclasses.replace(b, logp=torch.where(b.sampled, b.logp - 0.5, b.logp))
    algo = make_algorithm(name, SMALL, small_cfg(), seed=0)
    out = algo.losses(moved, torch.arange(moved.n_rows), algo.prepare(moved))
    assert out["policy_loss"].item() != losses[0]
