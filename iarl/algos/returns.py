"""Advantages (GAE) and value targets (supplement eq. ValueEstimate), pure numpy.

Everything works on a flat stream of steps made of contiguous *segments*: runs of steps of one episode
with nothing missing in between. A segment ends (`ends[t] = 1`) where

* the episode terminated (collision or goal): no bootstrap, V(s_{T+1}) = 0;
* the episode was truncated by the time limit: bootstrap with V(next obs);
* the received data stops mid-episode (a chunk boundary with the next chunk not in the batch): bootstrap
  with V(next obs).

`next_values[t]` is V(s_{t+1}), the value of the observation after step t. Inside a segment that is
values[t+1]; at a segment end it is the value of the stored next observation. It is read only where it
matters (never after a terminated step).
"""

from __future__ import annotations

import numpy as np


def _prep(*arrays: np.ndarray) -> list[list[float]]:
    n = len(arrays[0])
    if any(len(a) != n for a in arrays):
        raise ValueError("all per-step arrays must have the same length")
    # python floats: a scalar loop over lists is ~10x faster than over numpy elements
    return [np.asarray(a, np.float64).tolist() for a in arrays]


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    ends: np.ndarray,
    gamma: float = 0.96,
    lam: float = 0.98,
) -> np.ndarray:
    """Generalised advantage estimation (Schulman et al. 2016) over a flat stream of segments.

        delta_t = r_t + gamma * (1 - terminated_t) * V(s_{t+1}) - V(s_t)
        A_t     = delta_t + gamma * lam * (1 - end_t) * A_{t+1}

    Returns float32 advantages, one per step.
    """
    r, v, nv, term, end = _prep(rewards, values, next_values, terminated, ends)
    adv = [0.0] * len(r)
    running = 0.0
    for t in range(len(r) - 1, -1, -1):
        if end[t] or term[t]:
            running = 0.0
        boot = 0.0 if term[t] else nv[t]
        running = r[t] + gamma * boot - v[t] + gamma * lam * running
        adv[t] = running
    return np.asarray(adv, np.float32)


def nstep_returns(
    rewards: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    ends: np.ndarray,
    gamma: float = 0.96,
) -> np.ndarray:
    """Value targets of supplement eq. ValueEstimate, for every step of every segment:

        V_hat_t = sum_{tau=t..T} gamma^(tau-t) r_tau + gamma^(T-t+1) V(s_{T+1})

    where T is the last step of t's segment and the bootstrap term is dropped if the episode terminated
    at T. Computed backwards as V_hat_t = r_t + gamma * (V_hat_{t+1}, or at T the bootstrap).
    """
    r, nv, term, end = _prep(rewards, next_values, terminated, ends)
    out = [0.0] * len(r)
    running = 0.0
    for t in range(len(r) - 1, -1, -1):
        if end[t] or term[t]:
            running = 0.0 if term[t] else nv[t]
        running = r[t] + gamma * running
        out[t] = running
    return np.asarray(out, np.float32)


def segment_returns(
    rewards: np.ndarray,
    values: np.ndarray,
    last_value: float,
    terminated: np.ndarray,
    truncated: np.ndarray,
    gamma: float = 0.96,
    lam: float = 0.98,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE advantages and n-step targets for ONE contiguous segment of one episode.

    `last_value` is V(s_{T+1}) of the observation after the last step; it is used unless the segment's
    last step terminated (truncated, or simply cut off, both bootstrap). Episode-end flags may only be
    set on the last step. Returns (advantages, targets).
    """
    rewards = np.asarray(rewards, np.float64)
    n = len(rewards)
    terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
    if n == 0:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    if terminated[:-1].any() or truncated[:-1].any():
        raise ValueError("an episode end may only be the segment's last step")
    values = np.asarray(values, np.float64)
    next_values = np.append(values[1:], float(last_value))
    ends = np.zeros(n, bool)
    ends[-1] = True
    adv = gae(rewards, values, next_values, terminated, ends, gamma, lam)
    return adv, nstep_returns(rewards, next_values, terminated, ends, gamma)
