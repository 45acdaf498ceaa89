"""The algorithms: masks of eq. IARL-PPO, the PPO ratio, checkpoints, and one update of each."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from algo_util import SMALL, fly_chunks, small_batch, small_cfg, weights_digest

from iarl.algos import (
    ALGORITHMS,
    IARL,
    CheckpointError,
    adapt_beta,
    load_checkpoint,
    make_algorithm,
    save_checkpoint,
)
from iarl.algos.batch import Batch, synthetic_chunks
from iarl.algos.imitation import DAgger
from iarl.algos.value_norm import ValueNormalizer
from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN
from iarl.policy.model import PolicyRunner
from iarl.trajectory import Chunk

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _policy_grads(algo: IARL, b: Batch, t, term: str) -> list[torch.Tensor]:
    out = algo.losses(b, torch.arange(b.n_rows), t)
    params = list(algo.policy.parameters())
    grads = torch.autograd.grad(out[term], params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True)]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def _first(mask: torch.Tensor) -> int:
    return int(mask.nonzero()[0, 0])


@pytest.mark.parametrize("mode", ["chunk", "window"])
def test_surrogate_gradient_ignores_intervened_steps(mode: str) -> None:
    algo = IARL(SMALL, small_cfg(mode))
    b = small_batch(mode)
    t = algo.prepare(b)
    ref = _policy_grads(algo, b, t, "surrogate")
    k = _first(b.g)  # an intervened step: its advantage, action and stored logp must not matter
    action, logp, adv = b.action.clone(), b.logp.clone(), t.adv.clone()
    action[k] += 3.0
    logp[k] = -1e30  # would overflow exp() if it reached the ratio
    adv[k] = 1e6
    b2 = dataclasses.replace(b, action=action, logp=logp)
    t2 = dataclasses.replace(t, adv=adv)
    got = _policy_grads(algo, b2, t2, "surrogate")
    assert _same(ref, got)
    assert all(torch.isfinite(g).all() for g in got)
    # the surrogate's value is the mean over g = 0 steps of A * ratio
    out = algo.losses(b2, torch.arange(b.n_rows), t2)
    on = ~b.g[out["step"]]
    want = -(t2.adv[out["step"]] * out["ratio"])[on].mean()
    assert out["surrogate"].item() == pytest.approx(want.item(), rel=1e-5)
    # ... while the same change on a g = 0 step does change the gradient (the test can fail)
    j = _first(~b.g)
    adv_j = t.adv.clone()
    adv_j[j] += 5.0
    assert not _same(ref, _policy_grads(algo, b, dataclasses.replace(t, adv=adv_j), "surrogate"))
    # and so do the KL term's: only g = 0 steps enter it
    kl_ref = _policy_grads(algo, b, t, "kl_mb")
    old_mu = t.old_mu.clone()
    old_mu[k] += 0.5
    assert _same(kl_ref, _policy_grads(algo, b, dataclasses.replace(t, old_mu=old_mu), "kl_mb"))
    old_mu[j] += 0.5
    assert not _same(kl_ref, _policy_grads(algo, b, dataclasses.replace(t, old_mu=old_mu), "kl_mb"))


@pytest.mark.parametrize("loss_mean", ["all_steps", "per_term"])
def test_imitation_gradient_comes_from_intervened_steps_only(loss_mean: str) -> None:
    algo = IARL(SMALL, dataclasses.replace(small_cfg(), loss_mean=loss_mean))
    b = small_batch()
    t = algo.prepare(b)
    ref = _policy_grads(algo, b, t, "imitation_loss")
    j, k = _first(~b.g), _first(b.g)
    a_ref = b.a_ref.clone()
    a_ref[j] = -a_ref[j] + 0.5
    assert _same(ref, _policy_grads(algo, dataclasses.replace(b, a_ref=a_ref), t, "imitation_loss"))
    a_ref[k] = -a_ref[k] + 0.5
    assert not _same(ref, _policy_grads(algo, dataclasses.replace(b, a_ref=a_ref), t, "imitation_loss"))
    # and its value is the mean over g = 1 steps of ||mu - a_ref||^2
    with torch.no_grad():
        out = algo.losses(b, torch.arange(b.n_rows), t)
        inp, step = b.inputs(torch.arange(b.n_rows))
        mu, _ = algo.policy(inp)
        g = b.g[step]
        want = (mu - b.a_ref[step])[g].pow(2).sum(-1).mean()
    assert out["imitation_loss"].item() == pytest.approx(want.item(), rel=1e-5)
    # the three terms of eq. IARL-PPO: one shared normaliser (all valid steps), or each term's own steps
    n1 = float(g.sum())
    n0, n = float(step.shape[0]) - n1, float(step.shape[0])
    on_terms = out["surrogate"] + algo.beta * out["kl_mb"]
    if loss_mean == "all_steps":
        want_loss = (n0 * on_terms + algo.alpha * n1 * out["imitation_loss"]) / n
    else:
        want_loss = on_terms + algo.alpha * out["imitation_loss"]
    assert out["policy_loss"].item() == pytest.approx(want_loss.item(), rel=1e-5)


def test_value_loss_uses_every_valid_step() -> None:
    algo = IARL(SMALL, small_cfg())
    b = small_batch()
    t = algo.prepare(b)
    out = algo.losses(b, torch.arange(b.n_rows), t)
    with torch.no_grad():
        inp, step = b.inputs(torch.arange(b.n_rows))
        v = algo.value(inp)
    assert step.shape[0] == b.n_steps  # every valid step, g = 0 and g = 1
    # the critic fits the normalised targets
    want_norm = algo.value_norm.normalize(t.target)
    assert torch.allclose(t.target_norm, want_norm)
    assert out["value_loss"].item() == pytest.approx((v - t.target_norm[step]).pow(2).mean().item(), rel=1e-5)
    k = _first(b.g)  # an intervened step still trains the value
    target = t.target_norm.clone()
    target[k] += 10.0
    out2 = algo.losses(b, torch.arange(b.n_rows), dataclasses.replace(t, target_norm=target))
    pos = int((step == k).nonzero()[0, 0])
    e = (v[pos] - t.target_norm[k]).item()
    want = ((e - 10.0) ** 2 - e**2) / b.n_steps
    assert out2["value_loss"].item() - out["value_loss"].item() == pytest.approx(want, rel=1e-3)
    # the value loss has no path into the policy's parameters
    grads = torch.autograd.grad(out["value_loss"], list(algo.policy.parameters()), allow_unused=True)
    assert all(g is None for g in grads)


@pytest.mark.parametrize("mode", ["chunk", "window"])
def test_padding_contributes_nothing(mode: str) -> None:
    algo = IARL(SMALL, small_cfg(mode))
    b = small_batch(mode)
    assert int(b.lengths.min()) < SEQ_LEN  # there are padded rows
    t = algo.prepare(b)
    pad = ~b.slot_frame  # no context or step frame there (padding and the next-obs slot)
    depth, feats = b.depth.clone(), b.features.clone()
    depth[pad] = torch.rand_like(depth[pad])
    feats[pad] = torch.rand_like(feats[pad])
    b2 = dataclasses.replace(b, depth=depth, features=feats)
    for term in ("policy_loss", "value_loss"):
        out, out2 = algo.losses(b, torch.arange(b.n_rows), t), algo.losses(b2, torch.arange(b.n_rows), t)
        assert torch.equal(out[term], out2[term])
    assert _same(_policy_grads(algo, b, t, "policy_loss"), _policy_grads(algo, b2, t, "policy_loss"))
    # flat step arrays hold valid steps only
    assert b.n_steps == int(b.lengths.sum()) == int((b.slot_step >= 0).sum())


def _flown_chunks(algo: IARL, mode: str, n: int = 30) -> list[Chunk]:
    """Fly with a runner holding the algorithm's weights; every 4th step the expert has control."""
    runner = PolicyRunner(SMALL, mode, weights=algo.export_weights())
    rng = np.random.default_rng(0)
    depth = rng.random((n + 1, DEPTH_H, DEPTH_W), dtype=np.float32)
    feats = rng.random((n + 1, N_FEATURES), dtype=np.float32)
    return fly_chunks(runner, depth, feats, n, rng, expert_every=4, reward=0.1)[0]


@pytest.mark.parametrize("mode", ["chunk", "window"])
def test_ratio_is_one_against_logp_recorded_by_the_same_policy(mode: str) -> None:
    algo = IARL(SMALL, small_cfg(mode))
    with torch.no_grad():
        algo.policy.log_std.fill_(-0.5)  # sigma 0.61: the actions' log-probs are far from constant
    b = Batch.from_chunks(_flown_chunks(algo, mode), small_cfg(mode))
    t = algo.prepare(b)
    out = algo.losses(b, torch.arange(b.n_rows), t)
    ratio, g = out["ratio"].detach(), b.g[out["step"]]
    np.testing.assert_allclose(ratio[~g].numpy(), 1.0, atol=1e-4)
    assert torch.equal(ratio[g], torch.ones_like(ratio[g]))  # masked steps: exp(0)
    # after a change of weights the ratio moves away from 1 (the test can fail)
    with torch.no_grad():
        algo.policy.mean_head.bias.add_(0.3)
    ratio2 = algo.losses(b, torch.arange(b.n_rows), t)["ratio"].detach()
    assert (ratio2[~g] - 1).abs().max() > 1e-2


def test_checkpoint_resumes_exactly(tmp_path) -> None:
    cfg = small_cfg()
    b = small_batch(n=6)
    a = make_algorithm("iarl", SMALL, cfg, seed=1)
    a.update(b)
    a.beta = 0.125  # something not at its initial value
    path = tmp_path / "ck" / "learner.pt"
    save_checkpoint(path, a, {"weights_version": 7, "run": "test"})
    assert [p.name for p in path.parent.iterdir()] == ["learner.pt"]  # no temp file left behind
    ck = load_checkpoint(path)
    assert ck["extra"] == {"weights_version": 7, "run": "test"} and ck["algo"] == "iarl"
    c = make_algorithm("iarl", SMALL, cfg, seed=2)
    assert weights_digest(c.export_weights()) != weights_digest(a.export_weights())
    c.load_state_dict(ck["state"])
    assert weights_digest(c.export_weights()) == weights_digest(a.export_weights())
    assert c.beta == 0.125 and c.iterations == a.iterations and c.frames == a.frames
    for k in ("policy", "value"):
        sa, sc = a.optimizers()[k].state_dict(), c.optimizers()[k].state_dict()
        assert sa["param_groups"] == sc["param_groups"]
        for i, st in sa["state"].items():
            assert all(torch.equal(st[n], sc["state"][i][n]) for n in st)
    # both continue identically (same minibatch order, same optimizer moments, same beta)
    sa, sc = a.update(b), c.update(b)
    for k in ("policy_loss", "value_loss", "kl", "beta"):
        assert sa[k] == sc[k]
    assert weights_digest(c.export_weights()) == weights_digest(a.export_weights())
    # a checkpoint for another algorithm is refused
    with pytest.raises(ValueError):
        make_algorithm("ppo", SMALL, cfg).load_state_dict(ck["state"])


class _Evil:
    def __reduce__(self):
        return (print, ("unpickled!",))


def test_load_checkpoint_never_unpickles_objects(tmp_path, capsys) -> None:
    path = tmp_path / "evil.pt"
    torch.save({"format": 1, "state": _Evil()}, path)  # a bare torch.save, as format 1 checkpoints were
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(path)
    assert "unpickled!" not in capsys.readouterr().out


@pytest.mark.parametrize("name", ALGORITHMS)
def test_each_algorithm_runs_one_update(name: str) -> None:
    cfg = small_cfg(dagger_aggregate_frames=10, sl_epochs=2)
    algo = make_algorithm(name, SMALL, cfg)
    w0 = weights_digest(algo.export_weights())
    stats = algo.update(small_batch())
    assert stats["trained"] == 1.0
    assert all(isinstance(v, float) and math.isfinite(v) for v in stats.values()), stats
    for key in ("policy_loss", "imitation_loss", "sigma", "samples_per_s", "frames"):
        assert key in stats
    if name in ("iarl", "iarl-noim", "ppo"):
        for key in ("value_loss", "kl", "beta"):
            assert key in stats
        assert stats["beta"] == adapt_beta(stats["beta_used"], stats["kl"], cfg.d_targ)
    assert weights_digest(algo.export_weights()) != w0
    assert algo.policy is algo.model.policy


def test_variants_masks() -> None:
    b = small_batch()
    noim = make_algorithm("iarl-noim", SMALL, small_cfg())
    assert noim.alpha == 0.0 and noim.name == "iarl-noim"
    ppo = make_algorithm("ppo", SMALL, small_cfg())
    t = ppo.prepare(b)
    # no expert: g is never 1 in PPO's data, and every step that drew its action is on-policy
    assert torch.equal(t.on, b.sampled) and bool(t.on.any())
    assert ppo.losses(b, torch.arange(b.n_rows), t)["imitation_loss"].item() == 0.0
    iarl = make_algorithm("iarl", SMALL, small_cfg())
    assert torch.equal(iarl.prepare(b).on, ~b.g)
    # under action repeat only the step that drew an action carries a ratio, for PPO and IARL alike
    held = dataclasses.replace(b, sampled=b.sampled & (torch.arange(b.n_steps) % 4 == 0))
    assert torch.equal(ppo.prepare(held).on, held.sampled)
    assert torch.equal(iarl.prepare(held).on, held.sampled & ~held.g)
    with pytest.raises(ValueError):
        make_algorithm("a3c", SMALL, small_cfg())
    with pytest.raises(ValueError, match="batch is for"):
        iarl.update(small_batch("window"))  # a window-mode batch for a chunk-mode learner


def test_sl_lowers_mse_on_a_fixed_target() -> None:
    cfg = small_cfg(lr_policy=3e-3, sl_epochs=25)
    chunks = synthetic_chunks(12, cfg, hidden=SMALL.lstm_hidden, episode_len=50, seed=5)
    rng = np.random.default_rng(1)
    w = rng.normal(0, 1, (120, 2)).astype(np.float32)
    for c in chunks:  # the label is a fixed function of the frame's features
        c.a_ref = np.tanh(c.features @ w - np.mean(c.features @ w)).astype(np.float32) * 0.8
    b = Batch.from_chunks(chunks, cfg)
    algo = make_algorithm("sl", SMALL, cfg)
    before = algo.mse(b)
    stats = algo.update(b)
    after = algo.mse(b)
    assert after < 0.5 * before, (before, after)
    assert stats["imitation_loss"] < stats["imitation_loss_first_epoch"]


def test_dagger_aggregates_and_trains_on_schedule() -> None:
    cfg = small_cfg(dagger_aggregate_frames=100)
    algo = DAgger(SMALL, cfg, max_frames=150)
    b1, b2 = small_batch(n=2, seed=1, mixed=False), small_batch(n=2, seed=2, mixed=False)  # 40 frames each
    w0 = weights_digest(algo.export_weights())
    s = algo.update(b1)
    assert s["trained"] == 0.0 and s["dataset_frames"] == 40.0
    assert weights_digest(algo.export_weights()) == w0
    algo.update(b2)
    s = algo.update(small_batch(n=2, seed=3, mixed=False))
    assert (
        s["trained"] == 1.0 and s["dataset_frames"] == 120.0 and weights_digest(algo.export_weights()) != w0
    )
    assert algo.parts[0].depth.dtype == torch.float16
    for i in range(3):
        s = algo.update(small_batch(n=2, seed=10 + i, mixed=False))
    assert algo.dataset_frames <= 150  # bounded, oldest dropped
    assert s["trained"] == 1.0  # 120 new frames since the last training


def test_dagger_state_roundtrip(tmp_path) -> None:
    cfg = small_cfg(dagger_aggregate_frames=1000)
    a = make_algorithm("dagger", SMALL, cfg)
    a.update(small_batch(n=2, mixed=False))
    save_checkpoint(tmp_path / "d.pt", a)
    c = make_algorithm("dagger", SMALL, cfg)
    c.load_state_dict(load_checkpoint(tmp_path / "d.pt")["state"])
    assert c.dataset_frames == a.dataset_frames == 40 and c.new_frames == a.new_frames
    assert torch.equal(c.parts[0].depth, a.parts[0].depth)


@pytest.mark.parametrize("mode", ["chunk", "window"])
@torch.no_grad()
def test_batch_select_and_concat_keep_rows_intact(mode: str) -> None:
    algo = IARL(SMALL, small_cfg(mode))
    b = small_batch(mode, n=6)
    rows = torch.tensor([1, 2, 4])
    inp, step = b.inputs(rows)
    want = algo.policy(inp)[0]
    sel = b.select(rows)
    assert sel.n_rows == 3 and sel.n_steps == step.shape[0]
    assert sel.link_next.tolist() == [bool(b.link_next[1]), False, False]  # 2 -> 4 is no longer adjacent
    inp2, step2 = sel.inputs(torch.arange(3))
    assert step2.tolist() == list(range(sel.n_steps))
    torch.testing.assert_close(algo.policy(inp2)[0], want, atol=1e-6, rtol=0)
    for name in ("action", "a_ref", "g", "r_mix", "logp", "terminated"):
        assert torch.equal(getattr(sel, name), getattr(b, name)[step])
    both = Batch.concat([sel, b.with_depth_dtype(torch.float16)])
    assert both.n_rows == 9 and both.n_steps == sel.n_steps + b.n_steps and not bool(both.link_next[2])
    inp3, _ = both.inputs(torch.arange(3))
    torch.testing.assert_close(algo.policy(inp3)[0], want, atol=1e-6, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("mode", ["chunk", "window"])
def test_update_on_cuda(mode: str) -> None:
    algo = make_algorithm("iarl", SMALL, dataclasses.replace(small_cfg(mode), device="cuda"))
    stats = algo.update(small_batch(mode))
    assert all(math.isfinite(v) for v in stats.values())


def test_value_normalizer_tracks_targets_and_preserves_the_critic_output() -> None:
    torch.manual_seed(0)
    norm = ValueNormalizer()
    head = torch.nn.Linear(8, 1)
    x = torch.randn(50, 8)
    first = torch.randn(300) * 40.0 + 60.0
    norm.update(first, head=head)  # the first batch sets the scale and leaves the untrained head alone
    assert norm.mean == pytest.approx(float(first.mean()), rel=1e-5)
    seen = [first]
    for scale, shift in ((10.0, 150.0), (25.0, 90.0)):
        before = norm.denormalize(head(x)).detach()
        targets = torch.randn(300) * scale + shift
        seen.append(targets)
        norm.update(targets, head=head)
        after = norm.denormalize(head(x)).detach()
        assert torch.allclose(before, after, atol=1e-3), "V(s) in return units must not move"
    everything = torch.cat(seen)
    assert norm.mean == pytest.approx(float(everything.mean()), rel=1e-5)
    assert norm.std == pytest.approx(float(everything.std(unbiased=False)), rel=1e-4)
    restored = ValueNormalizer()
    restored.load_state_dict(norm.state_dict())
    assert (restored.mean, restored.std, restored.count) == (norm.mean, norm.std, norm.count)
