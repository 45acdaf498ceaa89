"""The nets: shapes, the two sequence modes, actor/learner agreement, weights on the wire."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from algo_util import fly_chunks, weights_digest

from iarl.algos.batch import Batch
from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN, AlgoConfig, ModelConfig
from iarl.policy.model import (
    ActorCritic,
    PolicyRunner,
    conv_out_hw,
    gaussian_kl,
    gaussian_logp,
)

ATOL = 1e-5


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _frames(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    depth = rng.random((n, DEPTH_H, DEPTH_W), dtype=np.float32)
    feats = rng.random((n, N_FEATURES), dtype=np.float32)
    return depth, feats


def _spread_heads(model: ActorCritic, seed: int = 1) -> None:
    """The policy head starts near zero; make it large so comparing means is not trivially true."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        w = model.policy.mean_head.weight
        w.copy_(torch.randn(w.shape, generator=g) * 0.5)
        model.policy.log_std.copy_(torch.tensor([-0.3, 0.2]))


def test_shapes_and_init() -> None:
    cfg = ModelConfig()
    assert conv_out_hw() == (2, 3)  # 30x45 survives four ceil-mode pools
    model = ActorCritic(cfg, sigma2_init=1.8)
    emb = model.policy.encoder(torch.rand(5, DEPTH_H, DEPTH_W), torch.rand(5, N_FEATURES))
    assert emb.shape == (5, cfg.frame_embed) and bool((emb >= 0).all())
    assert torch.allclose(torch.exp(2 * model.policy.log_std), torch.tensor([1.8, 1.8]))
    assert model.policy.lstm.hidden_size == cfg.lstm_hidden
    # separate parameters
    assert not set(map(id, model.policy.parameters())) & set(map(id, model.value.parameters()))


def test_gaussian_helpers_match_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    x, mu0, mu1 = (torch.randn(7, 2, generator=g) for _ in range(3))
    ls0, ls1 = torch.tensor([0.1, -0.4]), torch.tensor([0.3, 0.2])
    d0 = torch.distributions.Normal(mu0, ls0.exp())
    d1 = torch.distributions.Normal(mu1, ls1.exp())
    assert torch.allclose(gaussian_logp(x, mu0, ls0), d0.log_prob(x).sum(-1), atol=1e-6)
    assert torch.allclose(
        gaussian_kl(mu0, ls0, mu1, ls1), torch.distributions.kl_divergence(d0, d1).sum(-1), atol=1e-6
    )


@torch.no_grad()
def test_window_mode_equals_windows_from_scratch() -> None:
    model = ActorCritic(ModelConfig())
    _spread_heads(model)
    n = 40
    depth, feats = _frames(n + 1)
    runner = PolicyRunner(ModelConfig(), "window", weights=model.export_weights())
    chunks, _ = fly_chunks(runner, depth, feats, n, np.random.default_rng(0))
    assert [c.context_depth.shape[0] for c in chunks] == [0, SEQ_LEN - 1]
    b = Batch.from_chunks(chunks, AlgoConfig(seq_mode="window"))
    inp, step = b.inputs(torch.arange(b.n_rows), with_next=True)
    hid_pi, hid_v = model.policy.hidden(inp), model.value.hidden(inp)
    # the frame each output ends at: its step (flat index = episode step here), or for a row's
    # next-observation output the step after that row's last
    ends: list[int] = []
    for s in step.tolist():
        ends.append(s if s >= 0 else ends[-1] + 1)
    assert ends.count(SEQ_LEN) == 2 and ends[-1] == n
    for net, hid in ((model.policy, hid_pi), (model.value, hid_v)):
        for m, t in enumerate(ends):
            lo = max(0, t - (SEQ_LEN - 1))
            emb = net.encoder(torch.from_numpy(depth[lo : t + 1]), torch.from_numpy(feats[lo : t + 1]))
            out, _ = net.lstm(emb.unsqueeze(0))  # zero state, only the window's own frames
            torch.testing.assert_close(hid[m], out[0, -1], atol=ATOL, rtol=0)
    # the read-out really differs from the (wrong) left-padded-with-zeros version for a short window
    emb = model.policy.encoder(torch.from_numpy(depth[:3]), torch.from_numpy(feats[:3]))
    padded = torch.cat([torch.zeros(SEQ_LEN - 3, emb.shape[1]), emb]).unsqueeze(0)
    assert (model.policy.lstm(padded)[0][0, -1] - hid_pi[2]).abs().max() > 1e-3


@pytest.mark.parametrize("mode", ["window", "chunk"])
@torch.no_grad()
def test_runner_matches_learner(mode: str) -> None:
    torch.manual_seed(7)  # the init must not depend on which tests ran before
    model = ActorCritic(ModelConfig())
    _spread_heads(model, seed=2)
    n = 60  # three chunks: 25, 25, 10
    depth, feats = _frames(n + 1, seed=4)
    runner = PolicyRunner(ModelConfig(), mode, weights=model.export_weights())
    chunks, runner_mu = fly_chunks(runner, depth, feats, n, np.random.default_rng(5))
    assert np.allclose(runner.sigma, np.exp([-0.3, 0.2]))
    b = Batch.from_chunks(chunks, AlgoConfig(seq_mode=mode))
    assert b.n_rows == 3 and b.n_steps == n
    inp, step = b.inputs(torch.arange(b.n_rows))
    assert step.tolist() == list(range(n))
    mu, log_std = model.policy(inp)
    np.testing.assert_allclose(mu.numpy(), runner_mu, atol=ATOL, rtol=0)
    logp = gaussian_logp(b.action, mu, log_std)
    np.testing.assert_allclose(logp.numpy(), b.logp.numpy(), atol=1e-4, rtol=0)
    # so with the same weights the PPO ratio against the stored behaviour log-prob is 1
    np.testing.assert_allclose(torch.exp(logp - b.logp).numpy(), 1.0, atol=1e-4)
    assert float(mu.abs().mean()) > 0.05  # the comparison above was not between two near-zero means
    # both nets' learner outputs equal a from-scratch pass over the whole episode: one LSTM from zero
    # (chunk mode) or a zero-state LSTM per 25-frame window (window mode)
    for net, got in ((model.policy, model.policy.hidden(inp)), (model.value, model.value.hidden(inp))):
        emb = net.encoder(torch.from_numpy(depth[:n]), torch.from_numpy(feats[:n]))
        if mode == "chunk":
            want = net.lstm(emb.unsqueeze(0))[0][0]
        else:
            want = torch.stack(
                [net.lstm(emb[max(0, t - SEQ_LEN + 1) : t + 1].unsqueeze(0))[0][0, -1] for t in range(n)]
            )
        torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
    if mode == "chunk":
        # the stored states are the learner's LSTM states at the chunk boundaries, for both nets
        for net, rows in ((model.policy, (0, 1)), (model.value, (2, 3))):
            state = torch.from_numpy(chunks[0].state)
            h, c = state[rows[0]].view(1, 1, -1), state[rows[1]].view(1, 1, -1)
            emb = net.encoder(torch.from_numpy(chunks[0].depth), torch.from_numpy(chunks[0].features))
            _, (h1, c1) = net.lstm(emb.unsqueeze(0), (h, c))
            nxt = torch.from_numpy(chunks[1].state)
            torch.testing.assert_close(h1.view(-1), nxt[rows[0]], atol=ATOL, rtol=0)
            torch.testing.assert_close(c1.view(-1), nxt[rows[1]], atol=ATOL, rtol=0)
    else:
        assert chunks[0].state.shape[0] == 0


def test_runner_deterministic_and_generators() -> None:
    depth, feats = _frames(2)
    runner = PolicyRunner(ModelConfig(), "chunk")
    a, lp, mu = runner.step(depth[0], feats[0], deterministic=True)
    np.testing.assert_array_equal(a, mu)
    assert a.dtype == np.float32 and a.shape == (2,) and isinstance(lp, float)
    runner.reset()
    a1, _, _ = runner.step(depth[0], feats[0], torch.Generator().manual_seed(3))
    runner.reset()
    a2, _, _ = runner.step(depth[0], feats[0], torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(a1, a2)
    assert not np.allclose(a1, mu)


def test_weights_roundtrip_hash_and_rejects() -> None:
    a, b = ActorCritic(ModelConfig()), ActorCritic(ModelConfig())
    wa = a.export_weights()
    assert all(isinstance(v, np.ndarray) and v.flags.c_contiguous for v in wa.values())
    assert weights_digest(wa) != weights_digest(b.export_weights())
    b.load_weights(wa)
    assert weights_digest(b.export_weights()) == weights_digest(wa)
    assert weights_digest(dict(reversed(list(wa.items())))) == weights_digest(wa)  # order-free
    changed = dict(wa)
    changed["policy.log_std"] = wa["policy.log_std"] + 1e-3
    assert weights_digest(changed) != weights_digest(wa)

    bad = dict(wa)
    bad["policy.mean_head.weight"] = np.zeros((3, ModelConfig().lstm_hidden), np.float32)
    with pytest.raises(ValueError, match="shape"):
        b.load_weights(bad)
    missing = {k: v for k, v in wa.items() if k != "value.head.bias"}
    with pytest.raises(ValueError, match="missing"):
        b.load_weights(missing)
    with pytest.raises(ValueError):
        b.load_weights(wa | {"extra": np.zeros(1, np.float32)})
    # a rejected load changes nothing
    assert weights_digest(b.export_weights()) == weights_digest(wa)


@torch.no_grad()
def test_window_runner_reembeds_history_on_new_weights() -> None:
    depth, feats = _frames(12, seed=7)
    old, new = ActorCritic(ModelConfig()), ActorCritic(ModelConfig())
    _spread_heads(new, seed=3)
    runner = PolicyRunner(ModelConfig(), "window", weights=old.export_weights())
    for i in range(10):
        runner.step(depth[i], feats[i], deterministic=True)
    runner.load_weights(new.export_weights())
    fresh = PolicyRunner(ModelConfig(), "window", weights=new.export_weights())
    for i in range(10):
        fresh.step(depth[i], feats[i], deterministic=True)
    np.testing.assert_allclose(
        runner.step(depth[10], feats[10], deterministic=True)[2],
        fresh.step(depth[10], feats[10], deterministic=True)[2],
        atol=ATOL,
    )


def test_context_and_state_shapes() -> None:
    depth, feats = _frames(30)
    w = PolicyRunner(ModelConfig(), "window")
    assert w.chunk_start_state().shape == (0, ModelConfig().lstm_hidden)
    for i in range(30):
        w.step(depth[i], feats[i], np.random.default_rng(i))
    d, f = w.context()
    assert d.shape == (SEQ_LEN - 1, DEPTH_H, DEPTH_W) and f.shape == (SEQ_LEN - 1, N_FEATURES)
    np.testing.assert_array_equal(d[-1], depth[29])
    c = PolicyRunner(ModelConfig(), "chunk")
    assert c.chunk_start_state().shape == (4, ModelConfig().lstm_hidden)
    assert c.context()[0].shape == (0, DEPTH_H, DEPTH_W)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_runner_on_cuda() -> None:
    depth, feats = _frames(3)
    runner = PolicyRunner(ModelConfig(), "chunk", device="cuda")
    a, lp, mu = runner.step(depth[0], feats[0], np.random.default_rng(0))
    assert np.isfinite(lp) and np.all(np.isfinite(a))


def test_one_thread_flies_on_one_torch_thread_and_restores_the_callers_setting() -> None:
    """Batch-1 flights run on one intra-op thread; the caller's thread count comes back, after an error too."""
    import torch

    from iarl.policy.model import one_thread

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with one_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError), one_thread():
            raise RuntimeError("a flight that fails")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
