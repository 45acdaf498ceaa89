"""Intervention replay (AlgoConfig.imitation_replay_frames): which rows are kept, how replayed steps enter the
imitation term of eq. IARL-PPO, the checkpoint, and that past take-overs stay fitted."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from algo_util import SMALL, small_batch, small_cfg

from iarl.algos import IARL, load_checkpoint, make_algorithm, save_checkpoint
from iarl.algos.batch import Batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def rows_with_g(b: Batch) -> torch.Tensor:
    has = torch.zeros(b.n_rows, dtype=torch.bool)
    has[b.row[b.g]] = True
    return has.nonzero().squeeze(1)


def without_interventions(b: Batch) -> Batch:
    return dataclasses.replace(b, g=torch.zeros_like(b.g), r_mix=b.reward.clone())


def test_the_replay_keeps_the_rows_with_take_overs_and_drops_the_oldest_beyond_its_limit() -> None:
    first, second = small_batch(n=6, seed=0), small_batch(n=6, seed=1)
    kept_first = first.select(rows_with_g(first))
    kept_second = second.select(rows_with_g(second))
    assert 0 < kept_first.n_rows < first.n_rows or kept_first.n_steps < first.n_steps

    algo = IARL(SMALL, small_cfg(imitation_replay_frames=10_000))
    algo.update(first)
    assert algo.replay is not None and algo.replay_frames == kept_first.n_steps
    assert algo.replay.depth.dtype == torch.float16
    assert torch.equal(algo.replay.depth, kept_first.depth.half())
    assert torch.equal(algo.replay.a_ref, kept_first.a_ref) and torch.equal(algo.replay.g, kept_first.g)
    algo.update(second)
    assert algo.replay_frames == kept_first.n_steps + kept_second.n_steps

    # a limit of the second batch's frames: the first batch's rows go, the second's stay whole
    small = IARL(SMALL, small_cfg(imitation_replay_frames=kept_second.n_steps))
    small.update(first)
    small.update(second)
    assert small.replay_frames == kept_second.n_steps
    assert torch.equal(small.replay.a_ref, kept_second.a_ref)

    # a batch without a take-over adds nothing; off (the paper) and plain PPO keep nothing
    small.update(without_interventions(first))
    assert small.replay_frames == kept_second.n_steps
    off = IARL(SMALL, small_cfg())
    off.update(first)
    assert off.replay is None
    ppo = make_algorithm("ppo", SMALL, small_cfg(imitation_replay_frames=10_000))
    ppo.update(first)
    assert ppo.replay is None


@pytest.mark.parametrize("loss_mean", ["all_steps", "per_term"])
def test_replayed_take_overs_join_the_imitation_sum_and_nothing_else(loss_mean: str) -> None:
    algo = IARL(SMALL, small_cfg(imitation_replay_frames=10_000, loss_mean=loss_mean))
    algo.update(small_batch(n=6, seed=3))
    replay = algo.replay.with_depth_dtype(torch.float32)
    b = small_batch(n=6, seed=4)
    t = algo.prepare(b)
    rows, picked = torch.arange(b.n_rows), torch.arange(replay.n_rows)
    with torch.no_grad():
        plain = algo.losses(b, rows, t)
        mixed = algo.losses(b, rows, t, (replay, picked))
        inp, step = b.inputs(rows)
        mu, _ = algo.policy(inp)
        own = (mu - b.a_ref[step])[b.g[step]].pow(2).sum(-1)
        r_inp, r_step = replay.inputs(picked)
        r_mu, _ = algo.policy(r_inp)
        replayed = (r_mu - replay.a_ref[r_step])[replay.g[r_step]].pow(2).sum(-1)
    assert mixed["replayed_steps"].item() == replayed.shape[0] > 0
    want = torch.cat([own, replayed]).mean()
    assert mixed["imitation_loss"].item() == pytest.approx(want.item(), rel=1e-5)
    # the surrogate, the KL and the critic are the minibatch's own
    for k in ("surrogate", "kl_mb", "value_loss"):
        assert torch.equal(mixed[k], plain[k]), k
    on_terms = plain["surrogate"] + algo.beta * plain["kl_mb"]
    if loss_mean == "all_steps":  # a replayed step weighs alpha / (the minibatch's steps), as its own do
        n = float(step.shape[0])
        n0 = n - own.shape[0]
        want_loss = (n0 * on_terms + algo.alpha * (own.sum() + replayed.sum())) / n
    else:
        want_loss = on_terms + algo.alpha * want
    assert mixed["policy_loss"].item() == pytest.approx(want_loss.item(), rel=1e-5)

    # a replayed step flown by the policy (g = 0) has no say: its a_ref moves nothing
    on_step = int((~replay.g).nonzero()[0, 0])
    moved = replay.a_ref.clone()
    moved[on_step] += 0.7
    with torch.no_grad():
        again = algo.losses(b, rows, t, (dataclasses.replace(replay, a_ref=moved), picked))
    assert torch.equal(again["policy_loss"], mixed["policy_loss"])


def test_a_checkpoint_keeps_the_replay_and_both_copies_continue_alike(tmp_path) -> None:
    cfg = small_cfg(imitation_replay_frames=10_000)
    a = make_algorithm("iarl", SMALL, cfg, seed=1)
    a.update(small_batch(n=6, seed=5))
    save_checkpoint(tmp_path / "learner.pt", a)
    c = make_algorithm("iarl", SMALL, cfg, seed=2)
    c.load_state_dict(load_checkpoint(tmp_path / "learner.pt")["state"])
    assert c.replay_frames == a.replay_frames > 0
    assert torch.equal(c.replay.depth, a.replay.depth) and torch.equal(c.replay.state, a.replay.state)
    b = small_batch(n=6, seed=6)
    sa, sc = a.update(b), c.update(b)
    assert sa["policy_loss"] == sc["policy_loss"] and sa["replayed_steps"] == sc["replayed_steps"] > 0


def test_with_the_replay_past_take_overs_stay_fitted_after_batches_without_any() -> None:
    """The lever's reason: the paper's imitation term fits a take-over only in the iteration that saw it, so a
    run of batches without take-overs undoes it; the replay keeps fitting it."""
    taken_over = small_batch(n=6, seed=7)
    later = [without_interventions(small_batch(n=6, seed=8 + i)) for i in range(6)]

    def past_error(replay_frames: int) -> float:
        cfg = small_cfg(imitation_replay_frames=replay_frames, epochs=4, alpha=10.0, lr_policy=3e-3)
        algo = IARL(SMALL, cfg, seed=0)
        algo.update(taken_over)
        for b in later:
            algo.update(b)
        with torch.no_grad():
            inp, step = taken_over.inputs(torch.arange(taken_over.n_rows))
            mu, _ = algo.policy(inp)
            return float((mu - taken_over.a_ref[step])[taken_over.g[step]].pow(2).sum(-1).mean())

    with_replay, without = past_error(10_000), past_error(0)
    print(f"imitation error on the past take-overs: {with_replay:.3f} with the replay, {without:.3f} without")
    assert with_replay < 0.8 * without


def test_an_update_reports_how_the_weights_before_it_fit_its_take_overs() -> None:
    algo = IARL(SMALL, small_cfg())
    b = small_batch(n=6, seed=9)
    with torch.no_grad():
        inp, step = b.inputs(torch.arange(b.n_rows))
        mu, _ = algo.policy(inp)
        want = float((mu - b.a_ref[step])[b.g[step]].pow(2).sum(-1).mean())
    stats = algo.update(b)
    assert stats["imitation_loss_incoming"] == pytest.approx(want, rel=1e-5)
    assert stats["imitation_loss_incoming"] != pytest.approx(stats["imitation_loss"], rel=1e-3)  # not the fit


def test_the_iarl_replay_method_is_iarl_with_the_replay_on() -> None:
    algo = make_algorithm("iarl-replay", SMALL, small_cfg())
    assert isinstance(algo, IARL) and algo.name == "iarl-replay" and algo.uses_expert
    assert algo.algo_cfg.imitation_replay_frames == 50_000 and algo.alpha == small_cfg().alpha
    algo.update(small_batch(n=6, seed=10))
    assert algo.replay_frames > 0
    assert make_algorithm("iarl", SMALL, small_cfg()).algo_cfg.imitation_replay_frames == 0  # the paper's
