"""Small nets and synthetic data for the tests of the algorithms, the nets and checkpoints: one definition of
each, so a test module says only what it varies. Fixtures live in conftest.py; these are plain helpers."""

from __future__ import annotations

import hashlib

import numpy as np

from iarl.algos.batch import Batch, synthetic_chunks
from iarl.config import SEQ_LEN, AlgoConfig, ModelConfig
from iarl.policy.model import PolicyRunner
from iarl.trajectory import Chunk

# a small net: an update of a few chunks takes milliseconds on one thread
SMALL = ModelConfig(conv_channels=(4, 4, 8, 8), lstm_hidden=16, frame_embed=16)


def small_cfg(mode: str = "chunk", **kw: object) -> AlgoConfig:
    """One epoch in minibatches of 4 sequences; `kw` overrides any field, `epochs` included."""
    return AlgoConfig(**{"seq_mode": mode, "epochs": 1, "minibatch": 4, **kw})


def small_chunks(n: int = 4, cfg: AlgoConfig | None = None, seed: int = 0) -> list[Chunk]:
    """`n` synthetic chunks for SMALL: 40-step episodes, so chunks of 25 and 15 steps (batches have padding),
    about 30 % of the steps intervened."""
    cfg = cfg or small_cfg()
    return synthetic_chunks(n, cfg, hidden=SMALL.lstm_hidden, episode_len=40, g_frac=0.3, seed=seed)


def small_batch(mode: str = "chunk", n: int = 6, seed: int = 0, mixed: bool = True) -> Batch:
    """A batch of `small_chunks`; with `mixed`, checked to hold intervened and policy steps both (the tests
    of the masks and of bad data need the two kinds)."""
    cfg = small_cfg(mode)
    b = Batch.from_chunks(small_chunks(n, cfg, seed), cfg)
    assert not mixed or 0 < int(b.g.sum()) < b.n_steps
    return b


def weights_digest(weights: dict[str, np.ndarray]) -> str:
    """sha256 over the sorted names, dtypes, shapes and bytes (C order) of a weights dict: two digests are
    equal exactly when the weights are, whatever the dict's order."""
    h = hashlib.sha256()
    for name in sorted(weights):
        arr = np.ascontiguousarray(weights[name])
        h.update(name.encode())
        h.update(b"\0" + arr.dtype.str.encode() + b"\0" + repr(tuple(arr.shape)).encode() + b"\0")
        h.update(arr.tobytes())
    return h.hexdigest()


def fly_chunks(
    runner: PolicyRunner,
    depth: np.ndarray,
    feats: np.ndarray,
    n: int,
    rng: np.random.Generator,
    expert_every: int = 0,
    reward: float = 0.0,
) -> tuple[list[Chunk], np.ndarray]:
    """Fly `n` steps of (depth, feats) with the runner from an episode's start, cutting a chunk every SEQ_LEN
    steps the way an actor does (the LSTM state or window context at each chunk's start, the observation
    after its last step); the last step terminates. With `expert_every` k the expert has control at every
    k-th step: the chunk stores a random a_ref as the action flown and log-prob 0 there, as an actor does.
    Every chunk passes `Chunk.check`. Returns the chunks and the policy's means, (n, 2)."""
    runner.reset()
    chunks, mus = [], []
    for t0 in range(0, n, SEQ_LEN):
        state, (ctx_d, ctx_f) = runner.chunk_start_state(), runner.context()
        t = min(SEQ_LEN, n - t0)
        if expert_every:
            g = (np.arange(t0, t0 + t) % expert_every == 0).astype(np.uint8)
            a_ref = rng.uniform(-1, 1, (t, 2)).astype(np.float32)
        else:
            g, a_ref = np.zeros(t, np.uint8), np.zeros((t, 2), np.float32)
        acts, logps = [], []
        for i in range(t):
            a, lp, mu = runner.step(depth[t0 + i], feats[t0 + i], rng)
            acts.append(a_ref[i] if g[i] else a)
            logps.append(0.0 if g[i] else lp)
            mus.append(mu)
        term = np.zeros(t, np.uint8)
        term[-1] = t0 + t == n
        chunk = Chunk(
            actor="a",
            episode=0,
            seq=t0 // SEQ_LEN,
            version=0,
            scenario=0,
            t0=t0,
            depth=depth[t0 : t0 + t],
            features=feats[t0 : t0 + t],
            action=np.stack(acts),
            a_ref=a_ref,
            g=g,
            reward=np.full(t, reward, np.float32),
            terminated=term,
            truncated=np.zeros(t, np.uint8),
            logp=np.asarray(logps, np.float32),
            next_depth=depth[t0 + t],
            next_features=feats[t0 + t],
            state=state,
            context_depth=ctx_d,
            context_features=ctx_f,
        )
        chunk.check(hidden=runner.hidden_size)
        chunks.append(chunk)
    return chunks, np.stack(mus)
