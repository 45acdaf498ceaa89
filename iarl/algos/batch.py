"""One training batch type for every algorithm, built from received Chunks.

Layout. Each chunk is one *row* of P frame slots:

    slot:   0 ........ ctx-1 | ctx ....... ctx+T-1 | ctx+T    | ... P-1
            window context   | the chunk's T steps | next obs | (padding)

with ctx = W - 1 = 24 in window mode (context right-aligned so slot ctx-1 is the frame just before the
chunk) and ctx = 0 in chunk mode; P = ctx + SEQ_LEN + 1. Per-step data (actions, rewards, ...) is stored
flat: only the valid steps, rows in order, steps in order; `flat_index` maps (row, step) -> flat index
(-1 for padding), so padding never enters a loss.

Rows are sorted by (actor, episode, t0). Consecutive chunks of one episode (t0 of the next = t0 + T of the
previous, and the previous did not end the episode) are *linked*: GAE and the value targets run across the
boundary, and only the last row of a linked run bootstraps from its stored next observation. Duplicates
(same actor and seq) are dropped.

Window mode: a step's window reaches back at most 24 frames and never past the earliest frame the chunk
carries (its context, or the chunk itself when the context is empty); an actor that attaches the
min(24, t0) frames before t0, as `PolicyRunner.context()` gives them, gets the paper's windows exactly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch import Tensor

from iarl.config import ACTION_DIM, DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN, AlgoConfig
from iarl.policy.model import SeqInputs, check_seq_mode, window_index
from iarl.trajectory import Chunk

FLAT_FIELDS = ("action", "a_ref", "g", "reward", "r_mix", "logp", "terminated", "truncated", "sampled", "row")


@dataclass
class Batch:
    mode: str  # chunk | window
    window: int  # W, frames per window (window mode)
    ctx: int  # slots before step 0
    intervention_penalty: float  # b in r_mix = r - b g
    # rows (N) x slots (P)
    depth: Tensor  # (N, P, H, W) float32 (or float16 storage)
    features: Tensor  # (N, P, F)
    slot_frame: Tensor  # (N, P) bool: a context or step frame is stored in the slot
    slot_next: Tensor  # (N, P) bool: the slot holds the row's next observation
    slot_step: Tensor  # (N, P) long: flat step index of the step at the slot, -1 elsewhere
    first_pos: Tensor  # (N,) long: slot of the earliest frame of the episode present (window start bound)
    lengths: Tensor  # (N,) long: steps in the row
    state: Tensor  # (N, 4, hidden) chunk mode; (N, 0, 0) window mode
    link_next: Tensor  # (N,) bool: row i+1 continues row i (same episode, no gap)
    version: Tensor  # (N,) long: weights version that produced the behaviour log-probs
    # flat valid steps (n)
    action: Tensor  # (n, 2) a_mix (raw sample where g = 0)
    a_ref: Tensor  # (n, 2)
    g: Tensor  # (n,) bool
    reward: Tensor  # (n,)
    r_mix: Tensor  # (n,) reward - b g
    logp: Tensor  # (n,) behaviour log-prob of `action`
    terminated: Tensor  # (n,) bool
    truncated: Tensor  # (n,) bool
    sampled: Tensor  # (n,) bool: `action` is pi_theta's draw at this step (Chunk.sampled)
    row: Tensor  # (n,) long: the row of each step

    # --- construction ---------------------------------------------------------------------------------

    @classmethod
    def from_chunks(
        cls,
        chunks: Sequence[Chunk],
        algo_cfg: AlgoConfig,
        intervention_penalty: float = 5.0,
        depth_dtype: torch.dtype = torch.float32,
    ) -> Batch:
        """Sort, de-duplicate (same actor and seq), link and pad chunks into one batch."""
        mode = check_seq_mode(algo_cfg.seq_mode)
        window = int(algo_cfg.seq_len)
        if not 1 <= window <= SEQ_LEN:
            raise ValueError(f"seq_len {window} outside 1..{SEQ_LEN}")
        uniq: dict[tuple[str, int], Chunk] = {}
        for c in chunks:
            uniq.setdefault((c.actor, c.seq), c)
        rows = sorted(uniq.values(), key=lambda c: (c.actor, c.episode, c.t0, c.seq))
        if not rows:
            raise ValueError("a batch needs at least one chunk")
        n_rows = len(rows)
        ctx = window - 1 if mode == "window" else 0
        n_pos = ctx + SEQ_LEN + 1
        hidden = rows[0].state.shape[1] if mode == "chunk" else 0

        depth = np.zeros((n_rows, n_pos, DEPTH_H, DEPTH_W), np.float32)
        feats = np.zeros((n_rows, n_pos, N_FEATURES), np.float32)
        slot_frame = np.zeros((n_rows, n_pos), bool)
        slot_next = np.zeros((n_rows, n_pos), bool)
        slot_step = np.full((n_rows, n_pos), -1, np.int64)
        first_pos = np.zeros(n_rows, np.int64)
        lengths = np.zeros(n_rows, np.int64)
        state = np.zeros((n_rows, 4 if mode == "chunk" else 0, hidden), np.float32)
        link = np.zeros(n_rows, bool)
        version = np.zeros(n_rows, np.int64)
        flat: dict[str, list[np.ndarray]] = {k: [] for k in FLAT_FIELDS if k != "r_mix"}
        n_flat = 0
        for i, c in enumerate(rows):
            t = len(c)
            if not 1 <= t <= SEQ_LEN:
                raise ValueError(f"chunk length {t} outside 1..{SEQ_LEN}")
            lengths[i], version[i] = t, c.version
            if mode == "chunk":
                if c.state.shape != (4, hidden):
                    raise ValueError(f"chunk mode needs a (4, {hidden}) start state, got {c.state.shape}")
                state[i] = c.state
            else:
                # context beyond the window is useless; a shorter one (episode start) bounds the window
                k = min(c.context_depth.shape[0], ctx)
                if k:
                    depth[i, ctx - k : ctx] = c.context_depth[-k:]
                    feats[i, ctx - k : ctx] = c.context_features[-k:]
                    slot_frame[i, ctx - k : ctx] = True
                first_pos[i] = ctx - k
            depth[i, ctx : ctx + t] = c.depth
            feats[i, ctx : ctx + t] = c.features
            slot_frame[i, ctx : ctx + t] = True
            slot_step[i, ctx : ctx + t] = np.arange(n_flat, n_flat + t)
            depth[i, ctx + t] = c.next_depth
            feats[i, ctx + t] = c.next_features
            slot_next[i, ctx + t] = True
            n_flat += t
            for k in flat:
                flat[k].append(np.full(t, i, np.int64) if k == "row" else getattr(c, k))
            if i + 1 < n_rows:
                nxt = rows[i + 1]
                link[i] = (
                    nxt.actor == c.actor
                    and nxt.episode == c.episode
                    and nxt.t0 == c.t0 + t
                    and not c.ends_episode
                )
        cat = {k: np.concatenate(v) for k, v in flat.items()}
        g = cat["g"].astype(bool)
        reward = cat["reward"].astype(np.float32)
        return cls(
            mode=mode,
            window=window,
            ctx=ctx,
            intervention_penalty=float(intervention_penalty),
            depth=torch.from_numpy(depth).to(depth_dtype),
            features=torch.from_numpy(feats),
            slot_frame=torch.from_numpy(slot_frame),
            slot_next=torch.from_numpy(slot_next),
            slot_step=torch.from_numpy(slot_step),
            first_pos=torch.from_numpy(first_pos),
            lengths=torch.from_numpy(lengths),
            state=torch.from_numpy(state),
            link_next=torch.from_numpy(link),
            version=torch.from_numpy(version),
            action=torch.from_numpy(cat["action"].astype(np.float32)),
            a_ref=torch.from_numpy(cat["a_ref"].astype(np.float32)),
            g=torch.from_numpy(g),
            reward=torch.from_numpy(reward),
            # eq. IARL-Reward: an intervention is a failure
            r_mix=torch.from_numpy(reward - np.float32(intervention_penalty) * g.astype(np.float32)),
            logp=torch.from_numpy(cat["logp"].astype(np.float32)),
            terminated=torch.from_numpy(cat["terminated"].astype(bool)),
            truncated=torch.from_numpy(cat["truncated"].astype(bool)),
            sampled=torch.from_numpy(cat["sampled"].astype(bool)),
            row=torch.from_numpy(cat["row"]),
        )

    # --- sizes and derived step arrays ----------------------------------------------------------------

    @property
    def n_rows(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.row.shape[0])

    @property
    def n_pos(self) -> int:
        return int(self.slot_step.shape[1])

    @property
    def device(self) -> torch.device:
        return self.depth.device

    def segment_ends(self) -> Tensor:
        """(n,) bool: the last step of a segment (its row is not continued by the next row)."""
        last = torch.zeros(self.n_steps, dtype=torch.bool, device=self.row.device)
        last[torch.cumsum(self.lengths, 0) - 1] = True
        return last & ~self.link_next[self.row]

    # --- network inputs -------------------------------------------------------------------------------

    def inputs(self, rows: Tensor, with_next: bool = False) -> tuple[SeqInputs, Tensor]:
        """Network inputs for `rows` (long tensor on the batch's device).

        Outputs come for every valid step of the rows, rows in the given order (plus, with `with_next`,
        one after each row's next observation, right after its steps). Returns (inputs, step_of_output)
        where step_of_output[m] is the flat step index of output m, or -1 for a next-observation output.
        """
        n_pos = (
            self.n_pos if with_next else self.n_pos - 1
        )  # no frame or output lives in the last slot otherwise
        n_seq = int(rows.shape[0])
        step = self.slot_step[rows, :n_pos]
        frames = self.slot_frame[rows, :n_pos]
        wanted = step >= 0
        if with_next:
            nxt = self.slot_next[rows, :n_pos]
            frames, wanted = frames | nxt, wanted | nxt
        frame_pos = frames.reshape(-1).nonzero().squeeze(1)
        # frames are gathered straight from the (N * P) store: one copy, only real frames
        b = torch.div(frame_pos, n_pos, rounding_mode="floor")
        src = rows[b] * self.n_pos + (frame_pos - b * n_pos)
        depth = self.depth.view(-1, DEPTH_H, DEPTH_W).index_select(0, src)
        feats = self.features.view(-1, N_FEATURES).index_select(0, src)
        out_pos = wanted.reshape(-1).nonzero().squeeze(1)
        step_of_out = step.reshape(-1).index_select(0, out_pos)
        inp = SeqInputs(self.mode, depth, feats, frame_pos, n_seq, n_pos, out_pos)
        if self.mode == "chunk":
            inp.state = self.state.index_select(0, rows)
        else:
            inp.win_idx, inp.win_last = window_index(out_pos, self.first_pos[rows], n_seq, n_pos, self.window)
        return inp, step_of_out

    # --- moving, selecting, storing -------------------------------------------------------------------

    def _tensors(self) -> dict[str, Tensor]:
        return {
            f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), Tensor)
        }

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        return replace(
            self, **{k: v.to(device, non_blocking=non_blocking) for k, v in self._tensors().items()}
        )

    def with_depth_dtype(self, dtype: torch.dtype) -> Batch:
        """e.g. float16 storage for a replay set; the encoder converts per minibatch."""
        return replace(self, depth=self.depth.to(dtype), features=self.features.to(dtype))

    def select(self, rows: Tensor) -> Batch:
        """The given rows (ascending), re-indexed; links survive only between rows that stay adjacent."""
        rows = rows.to(self.lengths.device).long()
        keep = self.slot_step[rows]
        old_steps = keep[keep >= 0]  # row-major: steps stay in row order
        new_steps = torch.full_like(keep, -1)
        new_steps[keep >= 0] = torch.arange(old_steps.shape[0], device=keep.device)
        link = self.link_next[rows].clone()
        if rows.shape[0]:
            link[:-1] &= rows[1:] == rows[:-1] + 1
            link[-1] = False
        remap = torch.full((self.n_rows,), -1, dtype=torch.long, device=rows.device)
        remap[rows] = torch.arange(rows.shape[0], device=rows.device)
        per_row = {k: getattr(self, k)[rows] for k in ("depth", "features", "slot_frame", "slot_next")}
        per_row |= {k: getattr(self, k)[rows] for k in ("first_pos", "lengths", "state", "version")}
        flat = {k: getattr(self, k)[old_steps] for k in FLAT_FIELDS}
        flat["row"] = remap[flat["row"]]
        return replace(self, slot_step=new_steps, link_next=link, **per_row, **flat)

    def without_oldest_frames(self, excess: int) -> Batch:
        """The batch less the fewest leading (oldest) rows that hold at least `excess` frames."""
        first = int(torch.searchsorted(torch.cumsum(self.lengths, 0), excess)) + 1
        return self.select(torch.arange(first, self.n_rows))

    @staticmethod
    def concat(batches: Sequence[Batch]) -> Batch:
        """Rows of several batches of the same layout (links never cross batches)."""
        if not batches:
            raise ValueError("nothing to concatenate")
        first = batches[0]
        for b in batches[1:]:
            if (b.mode, b.window, b.ctx, b.n_pos) != (first.mode, first.window, first.ctx, first.n_pos):
                raise ValueError("batches have different layouts")
        out: dict[str, Tensor] = {}
        row_off, step_off = 0, 0
        parts: dict[str, list[Tensor]] = {k: [] for k in first._tensors()}
        for b in batches:
            for k, v in b._tensors().items():
                if k == "slot_step":
                    v = torch.where(v >= 0, v + step_off, v)
                elif k == "row":
                    v = v + row_off
                elif k == "link_next":
                    v = v.clone()
                    v[-1] = False
                parts[k].append(v)
            row_off, step_off = row_off + b.n_rows, step_off + b.n_steps
        for k, v in parts.items():
            out[k] = torch.cat(v)
        return replace(first, **out)

    def state_dict(self) -> dict:
        """Tensors and plain values only (loads with torch.load(weights_only=True))."""
        meta = {"mode": self.mode, "window": self.window, "ctx": self.ctx, "b": self.intervention_penalty}
        return {"meta": meta, "tensors": {k: v.cpu() for k, v in self._tensors().items()}}

    @classmethod
    def from_state_dict(cls, state: dict) -> Batch:
        m = state["meta"]
        tensors = dict(state["tensors"])
        # a replay saved before action repeat existed: every step the policy flew was its own draw
        tensors.setdefault("sampled", ~tensors["g"])
        return cls(mode=m["mode"], window=m["window"], ctx=m["ctx"], intervention_penalty=m["b"], **tensors)


def synthetic_chunks(
    n_chunks: int,
    algo_cfg: AlgoConfig,
    hidden: int = 128,
    episode_len: int = 200,
    actors: int = 2,
    g_frac: float = 0.2,
    seed: int = 0,
) -> list[Chunk]:
    """Random chunks with realistic shapes and bookkeeping (for benches and tests).

    Episodes of `episode_len` steps cut into SEQ_LEN-step chunks, spread over `actors`; the last step of an
    episode terminates (collision, -25) every other episode and is truncated otherwise; interventions come
    in short bursts covering about `g_frac` of the steps.
    """
    rng = np.random.default_rng(seed)
    window = algo_cfg.seq_len
    out: list[Chunk] = []
    seq = {a: 0 for a in range(actors)}
    episode = 0
    while len(out) < n_chunks:
        actor = episode % actors
        ep_depth = rng.random((episode_len + 1, DEPTH_H, DEPTH_W), dtype=np.float32)
        ep_feat = np.zeros((episode_len + 1, N_FEATURES), np.float32)
        ep_feat[np.arange(episode_len + 1)[:, None], rng.integers(0, N_FEATURES, (episode_len + 1, 6))] = 1.0
        g = (rng.random(episode_len) < g_frac / 5).astype(np.uint8)
        g = np.convolve(g, np.ones(5), mode="same").clip(0, 1).astype(np.uint8)  # bursts, like a pilot
        for t0 in range(0, episode_len, SEQ_LEN):
            if len(out) >= n_chunks:
                break
            t = min(SEQ_LEN, episode_len - t0)
            sl = slice(t0, t0 + t)
            a_ref = rng.uniform(-1, 1, (t, ACTION_DIM)).astype(np.float32)
            action = np.where(g[sl, None] == 1, a_ref, rng.normal(0, 1.3, (t, ACTION_DIM))).astype(np.float32)
            reward = rng.normal(0.05, 0.1, t).astype(np.float32)
            term = np.zeros(t, np.uint8)
            trunc = np.zeros(t, np.uint8)
            if t0 + t == episode_len:
                if episode % 2 == 0:
                    term[-1], reward[-1] = 1, -25.0
                else:
                    trunc[-1] = 1
            k = min(t0, window - 1) if algo_cfg.seq_mode == "window" else 0
            state = (
                rng.normal(0, 0.1, (4, hidden)).astype(np.float32) * (t0 > 0)
                if algo_cfg.seq_mode == "chunk"
                else np.zeros((0, hidden), np.float32)
            )
            out.append(
                Chunk(
                    actor=f"actor-{actor}",
                    episode=episode,
                    seq=seq[actor],
                    version=0,
                    scenario=episode % 90,
                    t0=t0,
                    depth=ep_depth[sl].copy(),
                    features=ep_feat[sl].copy(),
                    action=action,
                    a_ref=a_ref,
                    g=g[sl].copy(),
                    reward=reward,
                    terminated=term,
                    truncated=trunc,
                    logp=rng.normal(-3.0, 0.5, t).astype(np.float32),
                    next_depth=ep_depth[t0 + t].copy(),
                    next_features=ep_feat[t0 + t].copy(),
                    state=state,
                    context_depth=ep_depth[t0 - k : t0].copy(),
                    context_features=ep_feat[t0 - k : t0].copy(),
                )
            )
            seq[actor] += 1
        episode += 1
    return out


def rows_in_minibatches(n_rows: int, size: int, generator: torch.Generator | None = None) -> list[Tensor]:
    """A random partition of row indices into minibatches of `size` (the last one may be smaller)."""
    perm = torch.randperm(n_rows, generator=generator) if generator is not None else torch.arange(n_rows)
    return list(perm.split(max(1, size)))


def n_minibatches(n_rows: int, size: int) -> int:
    return math.ceil(n_rows / max(1, size))
