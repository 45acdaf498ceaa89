"""GAE and n-step value targets against numbers worked out by hand (gamma 0.96, lambda 0.98)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from iarl.algos import adapt_beta
from iarl.algos.batch import Batch, synthetic_chunks
from iarl.algos.iarl import compute_targets
from iarl.algos.returns import gae, nstep_returns, segment_returns
from iarl.config import AlgoConfig

G, L = 0.96, 0.98
GL = G * L  # 0.9408


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_terminated_episode_no_bootstrap() -> None:
    # 3 steps ending in a collision: r = (1, 2, -25), V = (0.5, 1.0, 2.0); V(s_3) must be ignored
    adv, target = segment_returns([1.0, 2.0, -25.0], [0.5, 1.0, 2.0], 99.0, [0, 0, 1], [0, 0, 0], G, L)
    # deltas: d2 = -25 - 2 = -27; d1 = 2 + 0.96*2 - 1 = 2.92; d0 = 1 + 0.96*1 - 0.5 = 1.46
    a2 = -27.0
    a1 = 2.92 + GL * a2  # -22.4816
    a0 = 1.46 + GL * a1  # -19.69069...
    np.testing.assert_allclose(adv, [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(adv, [-19.69068928, -22.4816, -27.0], rtol=1e-6)
    # V_hat: -25; 2 + 0.96*(-25) = -22; 1 + 0.96*(-22) = -20.12
    np.testing.assert_allclose(target, [-20.12, -22.0, -25.0], rtol=1e-6)


def test_truncated_episode_bootstraps() -> None:
    # 3 steps cut by the time limit: r = 1 each, V = 0.5 each, V(s_3) = 10
    adv, target = segment_returns([1.0, 1.0, 1.0], [0.5, 0.5, 0.5], 10.0, [0, 0, 0], [0, 0, 1], G, L)
    # deltas: d2 = 1 + 9.6 - 0.5 = 10.1; d1 = d0 = 1 + 0.48 - 0.5 = 0.98
    a2 = 10.1
    a1 = 0.98 + GL * a2  # 10.48208
    a0 = 0.98 + GL * a1  # 10.84154...
    np.testing.assert_allclose(adv, [a0, a1, a2], rtol=1e-6)
    # V_hat_t = sum gamma^k r + gamma^(T-t+1) V(s_{T+1}): 10.6, 11.176, 11.72896
    np.testing.assert_allclose(target, [1 + G + G**2 + G**3 * 10, 1 + G + G**2 * 10, 1 + G * 10], rtol=1e-6)
    np.testing.assert_allclose(target, [11.72896, 11.176, 10.6], rtol=1e-6)


def test_four_step_target_matches_the_supplement_sum() -> None:
    r = np.array([0.3, -1.0, 0.7, 2.0])
    v_next = 4.0
    _, target = segment_returns(r, np.zeros(4), v_next, [0] * 4, [0] * 4, G, L)
    for t in range(4):
        want = sum(G ** (tau - t) * r[tau] for tau in range(t, 4)) + G ** (4 - t) * v_next
        assert target[t] == pytest.approx(want, rel=1e-6)


def test_flat_stream_restarts_at_segment_ends() -> None:
    # two segments back to back: [1, 1] truncated (V next 2) then [3] terminated
    r = np.array([1.0, 1.0, 3.0])
    v = np.array([0.0, 0.0, 0.0])
    nv = np.array([0.0, 2.0, 50.0])  # 50 is after a terminated step and must never be read
    term = np.array([0, 0, 1])
    ends = np.array([0, 1, 1])
    np.testing.assert_allclose(nstep_returns(r, nv, term, ends, G), [1 + G * (1 + G * 2), 1 + G * 2, 3.0])
    a1 = 1 + G * 2
    np.testing.assert_allclose(gae(r, v, nv, term, ends, G, L), [1 + GL * a1, a1, 3.0], rtol=1e-6)


def test_mid_segment_episode_end_is_rejected() -> None:
    with pytest.raises(ValueError):
        segment_returns([1.0, 1.0], [0.0, 0.0], 0.0, [1, 0], [0, 0])


def _episode_chunks(lengths: list[int], end: str) -> list:
    """One episode of chunks of the given lengths (chunk mode), last step terminated or truncated."""
    cfg = AlgoConfig(seq_mode="chunk")
    total = sum(lengths)
    base = synthetic_chunks(1, cfg, hidden=8, episode_len=total, actors=1, seed=3)[0]
    rng = np.random.default_rng(0)
    out, t0 = [], 0
    for i, n in enumerate(lengths):
        term = np.zeros(n, np.uint8)
        trunc = np.zeros(n, np.uint8)
        if t0 + n == total:
            (term if end == "terminated" else trunc)[-1] = 1
        out.append(
            dataclasses.replace(
                base,
                seq=i,
                t0=t0,
                depth=rng.random((n, 30, 45), dtype=np.float32),
                features=np.zeros((n, 120), np.float32),
                action=np.zeros((n, 2), np.float32),
                a_ref=np.zeros((n, 2), np.float32),
                g=np.zeros(n, np.uint8),
                reward=np.arange(t0, t0 + n, dtype=np.float32) + 1.0,
                terminated=term,
                truncated=trunc,
                logp=np.zeros(n, np.float32),
                state=np.zeros((4, 8), np.float32),
            )
        )
        t0 += n
    return out


@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_gae_runs_across_a_chunk_boundary(end: str) -> None:
    cfg = AlgoConfig(seq_mode="chunk")
    chunks = _episode_chunks([2, 2], end)
    dup = dataclasses.replace(chunks[0])  # a re-sent copy
    b = Batch.from_chunks([chunks[1], dup, chunks[0]], cfg)  # order and duplicates do not matter
    assert b.n_rows == 2 and bool(b.link_next[0]) and b.segment_ends().tolist() == [False, False, False, True]
    values = torch.tensor([0.1, 0.2, 0.3, 0.4])
    boot = torch.tensor([7.0, 5.0])  # V(next obs) per row; only row 1's may be used (and not if terminated)
    adv, target = compute_targets(b, values, boot, G, L)
    want_adv, want_target = segment_returns(
        [1, 2, 3, 4], [0.1, 0.2, 0.3, 0.4], 5.0, [0, 0, 0, end == "terminated"], [0, 0, 0, end == "truncated"]
    )
    np.testing.assert_allclose(adv.numpy(), want_adv, rtol=1e-6)
    np.testing.assert_allclose(target.numpy(), want_target, rtol=1e-6)
    last = 4.0 + (0.0 if end == "terminated" else G * 5.0)  # by hand
    assert target[3].item() == pytest.approx(last, rel=1e-6)
    assert target[0].item() == pytest.approx(1 + G * 2 + G**2 * 3 + G**3 * last, rel=1e-6)


def test_missing_chunk_cuts_the_segment_and_bootstraps() -> None:
    cfg = AlgoConfig(seq_mode="chunk")
    c0, c1, c2 = _episode_chunks([2, 2, 2], "terminated")
    b = Batch.from_chunks([c0, c2], cfg)  # c1 lost: c0 is cut mid-episode, c2 stands alone
    assert not bool(b.link_next[0])
    values = torch.tensor([0.0, 0.0, 0.0, 0.0])
    boot = torch.tensor([10.0, 99.0])
    _, target = compute_targets(b, values, boot, G, L)
    # row 0: r = (1, 2), bootstrap 10: 1 + 0.96*(2 + 0.96*10) = 12.136; row 1: r = (5, 6), terminated
    np.testing.assert_allclose(target.numpy(), [12.136, 2 + G * 10, 5 + G * 6, 6.0], rtol=1e-6)


def test_beta_rule() -> None:
    d = 0.003
    assert adapt_beta(1.0, 0.0019, d) == 0.5  # below d / 1.5 = 0.002
    assert adapt_beta(1.0, 0.0046, d) == 2.0  # above 1.5 d = 0.0045
    assert adapt_beta(1.0, 0.003, d) == 1.0
    assert adapt_beta(1.0, 0.0021, d) == 1.0
    assert adapt_beta(1.0, 0.0044, d) == 1.0
    assert adapt_beta(0.25, 1.0, d) == 0.5
