"""Policy and value networks (paper section 4.2) and the actor-side runner.

Both nets share one structure with separate parameters. Per frame: the 30 x 45 depth image through four
3x3 conv + ReLU + 2x2 max-pool layers (ceil mode: 30x45 -> 15x23 -> 8x12 -> 4x6 -> 2x3), flattened,
concatenated with the 120 binned features and projected to `frame_embed` with ReLU; then an LSTM; then the
head. The policy head is tanh(linear) for the mean plus one learned log-sigma per action dim; the value
head is a scalar.

Two sequence modes (docs/architecture.md, "Wire": chunk and window modes):

* ``window`` (the paper): the output at step t is the LSTM run from a zero state over frames
  max(0, t-24)..t of the same episode. The learner embeds every frame once per minibatch and builds the
  windows by indexing into that table. Windows are left-aligned (real frames first, padding after) and the
  output is read at each window's last real frame, so a short window at an episode start equals an LSTM
  run from zero on just those frames (padding comes after the read-out and cannot affect it).
* ``chunk`` (recurrent PPO): a stateful LSTM over the stored chunk, starting from the (h, c) the actor
  saved at chunk start.

The learner-side entry point is `SeqNet.hidden(SeqInputs)`; the actor side is `PolicyRunner`.
"""

from __future__ import annotations

import contextlib
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from iarl.config import ACTION_DIM, DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN, SEQ_MODES, ModelConfig
from iarl.trajectory import MAX_RAW_ACTION

CONV_BLOCK = 64  # frames per pass of the conv stack on a CPU (FrameEncoder.forward)
LOG_2PI = math.log(2.0 * math.pi)


def check_seq_mode(mode: str) -> str:
    if mode not in SEQ_MODES:
        raise ValueError(f"unknown seq_mode {mode!r}: choose one of {SEQ_MODES}")
    return mode


def conv_out_hw(h: int = DEPTH_H, w: int = DEPTH_W, layers: int = 4) -> tuple[int, int]:
    for _ in range(layers):  # 3x3 'same' conv keeps the size; ceil-mode 2x2 pool halves it rounding up
        h, w = (h + 1) // 2, (w + 1) // 2
    return h, w


# --- Gaussian helpers (diagonal, summed over action dims) ---------------------------------------------


def gaussian_logp(x: Tensor, mu: Tensor, log_std: Tensor) -> Tensor:
    """log N(x | mu, diag(exp(log_std)^2)), summed over the last dim."""
    z = (x - mu) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * LOG_2PI).sum(-1)


def gaussian_kl(mu0: Tensor, log_std0: Tensor, mu1: Tensor, log_std1: Tensor) -> Tensor:
    """KL(N(mu0, s0) || N(mu1, s1)) for diagonal Gaussians, summed over the last dim."""
    var0, var1 = torch.exp(2.0 * log_std0), torch.exp(2.0 * log_std1)
    return (log_std1 - log_std0 + (var0 + (mu0 - mu1).pow(2)) / (2.0 * var1) - 0.5).sum(-1)


# --- learner-side inputs ----------------------------------------------------------------------------


@dataclass
class SeqInputs:
    """What the nets need to produce outputs for a set of B sequences laid out in P slots each.

    Frames live in slots of a (B, P) layout (flat slot = b * P + p); only the R real frames are given and
    embedded. Outputs are requested at M slots (`out_pos`): the output at slot p is the net's output after
    seeing the frame in slot p. Both nets (policy, value) take the same SeqInputs.
    """

    mode: str
    depth: Tensor  # (R, H, W) float (float16 storage is converted per use)
    features: Tensor  # (R, F)
    frame_pos: Tensor  # (R,) long, flat slot of each frame
    n_seq: int  # B
    n_pos: int  # P
    out_pos: Tensor  # (M,) long, flat slot of each requested output
    state: Tensor | None = None  # chunk mode: (B, 4, hidden), rows h_pi, c_pi, h_v, c_v at slot 0
    win_idx: Tensor | None = None  # window mode: (M, W) rows of the (B*P + 1)-row embedding table
    win_last: Tensor | None = None  # window mode: (M,) position of each window's last real frame


def window_index(
    out_pos: Tensor, first_pos: Tensor, n_seq: int, n_pos: int, window: int
) -> tuple[Tensor, Tensor]:
    """Left-aligned windows ending at each requested slot.

    The window for slot p of sequence b starts at max(first_pos[b], p - window + 1) (its episode's first
    frame in the layout, or 24 frames back) and holds its real frames first; the remaining entries point at
    the zero row B*P of the embedding table. Returns (win_idx (M, window), win_last (M,)).
    """
    b = torch.div(out_pos, n_pos, rounding_mode="floor")
    p = out_pos - b * n_pos
    start = torch.maximum(first_pos[b], p - (window - 1))
    k = torch.arange(window, device=out_pos.device)
    pos = start[:, None] + k[None, :]
    win_idx = torch.where(pos <= p[:, None], b[:, None] * n_pos + pos, torch.full_like(pos, n_seq * n_pos))
    return win_idx, p - start


# --- networks -----------------------------------------------------------------------------------------


class FrameEncoder(nn.Module):
    """Four conv + pool layers on depth, concatenated with the binned features, projected with ReLU."""

    def __init__(self, cfg: ModelConfig, n_features: int = N_FEATURES) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 1
        for c_out in cfg.conv_channels:
            # pool before ReLU: identical (ReLU is monotone, so max(relu(x)) = relu(max(x))) on 4x fewer values
            layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.MaxPool2d(2, ceil_mode=True), nn.ReLU()]
            c_in = c_out
        self.conv = nn.Sequential(*layers)
        h, w = conv_out_hw(layers=len(cfg.conv_channels))
        self.proj = nn.Linear(c_in * h * w + n_features, cfg.frame_embed)
        # channels_last makes the CPU (oneDNN) and cuDNN convolutions markedly faster at these sizes
        self.conv.to(memory_format=torch.channels_last)

    def forward(self, depth: Tensor, features: Tensor) -> Tensor:
        """depth (N, H, W), features (N, F) -> (N, frame_embed)."""
        x = depth.float().unsqueeze(1).contiguous(memory_format=torch.channels_last)
        if x.shape[0] > CONV_BLOCK and x.device.type == "cpu":
            # frame by frame the same convolutions, in blocks: a block's first-layer activations (16 x 30 x 45
            # floats a frame) stay in the CPU's cache from the conv to the pool and back through both in the
            # backward pass, where a whole minibatch's (69 MB at 800 frames) go to memory and back several times
            # (`iarl bench learner`: docs/benchmarks.md, "Learner against the machine")
            x = torch.cat([self.conv(block).flatten(1) for block in x.split(CONV_BLOCK)])
        else:
            x = self.conv(x).flatten(1)  # logical (C, H, W) order whatever the memory format
        return torch.relu(self.proj(torch.cat([x, features.float()], dim=1)))


class SeqNet(nn.Module):
    """Frame encoder + LSTM; subclasses add the head. `state_rows` picks this net's rows of Chunk.state."""

    state_rows: tuple[int, int] = (0, 1)

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = FrameEncoder(cfg)
        self.lstm = nn.LSTM(cfg.frame_embed, cfg.lstm_hidden, batch_first=True)

    def hidden(self, inp: SeqInputs) -> Tensor:
        """LSTM outputs (M, hidden) at inp.out_pos."""
        emb = self.encoder(inp.depth, inp.features)
        bp = inp.n_seq * inp.n_pos
        # embedding table with one extra zero row (the window padding target); frames embedded once
        table = emb.new_zeros(bp + 1, emb.shape[1]).index_copy(0, inp.frame_pos, emb)
        if inp.mode == "chunk":
            if inp.state is None:
                raise ValueError("chunk mode needs the chunk-start LSTM state")
            h0 = inp.state[:, self.state_rows[0]].unsqueeze(0).contiguous()
            c0 = inp.state[:, self.state_rows[1]].unsqueeze(0).contiguous()
            out, _ = self.lstm(table[:bp].view(inp.n_seq, inp.n_pos, -1), (h0, c0))
            return out.reshape(bp, -1).index_select(0, inp.out_pos)
        if inp.win_idx is None or inp.win_last is None:
            raise ValueError("window mode needs the window index")
        m, w = inp.win_idx.shape
        # index_select, not table[win_idx]: its backward (index_add) is deterministic on CPU
        windows = table.index_select(0, inp.win_idx.reshape(-1)).view(m, w, -1)
        out, _ = self.lstm(windows)  # (M, W, H) from a zero state
        last = torch.arange(m, device=out.device) * w + inp.win_last
        return out.reshape(m * w, -1).index_select(0, last)


class PolicyNet(SeqNet):
    state_rows = (0, 1)

    def __init__(self, cfg: ModelConfig, sigma2_init: float = 1.8) -> None:
        super().__init__(cfg)
        self.mean_head = nn.Linear(cfg.lstm_hidden, ACTION_DIM)
        # a small last layer starts the mean near 0 so exploration is set by sigma alone at first
        nn.init.uniform_(self.mean_head.weight, -3e-3, 3e-3)
        nn.init.zeros_(self.mean_head.bias)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), 0.5 * math.log(sigma2_init)))

    def mean(self, hidden: Tensor) -> Tensor:
        return torch.tanh(self.mean_head(hidden))

    def forward(self, inp: SeqInputs) -> tuple[Tensor, Tensor]:
        """-> mu (M, 2), log_std (2,)."""
        return self.mean(self.hidden(inp)), self.log_std


class ValueNet(SeqNet):
    state_rows = (2, 3)

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.head = nn.Linear(cfg.lstm_hidden, 1)

    def value(self, hidden: Tensor) -> Tensor:
        return self.head(hidden).squeeze(-1)

    def forward(self, inp: SeqInputs) -> Tensor:
        """-> V (M,)."""
        return self.value(self.hidden(inp))


class ActorCritic(nn.Module):
    """The policy and value nets together: the unit of weights the learner publishes and actors load."""

    def __init__(self, cfg: ModelConfig | None = None, sigma2_init: float = 1.8) -> None:
        super().__init__()
        self.cfg = cfg or ModelConfig()
        self.policy = PolicyNet(self.cfg, sigma2_init)
        self.value = ValueNet(self.cfg)

    def export_weights(self) -> dict[str, np.ndarray]:
        """Plain float32 C-ordered numpy arrays by parameter name (no pickle needed on the wire)."""
        return {k: np.ascontiguousarray(v.detach().cpu().numpy()) for k, v in self.state_dict().items()}

    def load_weights(self, weights: dict[str, np.ndarray]) -> None:
        """Copy a weights dict in; raise ValueError (and change nothing) unless names and shapes match."""
        own = self.state_dict()
        missing, extra = sorted(set(own) - set(weights)), sorted(set(weights) - set(own))
        if missing or extra:
            raise ValueError(f"weights do not match the model: missing {missing[:5]}, unexpected {extra[:5]}")
        arrays = {}
        for name, param in own.items():
            arr = np.asarray(weights[name])
            if tuple(arr.shape) != tuple(param.shape):
                raise ValueError(f"{name}: shape {tuple(arr.shape)} != model's {tuple(param.shape)}")
            if arr.dtype.kind != "f" or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: need finite floating-point values, got {arr.dtype}")
            arrays[name] = arr
        with torch.no_grad():
            for name, param in own.items():  # state_dict tensors share storage with the parameters
                param.copy_(torch.from_numpy(np.array(arrays[name], dtype=np.float32)))


# --- actor side ---------------------------------------------------------------------------------------


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Torch on one thread while a PolicyRunner flies (batch-1 inference): a second intra-op thread only waits at
    every op's barrier, and on a machine whose cores are busy (a study training beside the flight) those waits
    made a 10-scene test take several times as long. The caller's setting is restored."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class PolicyRunner:
    """Batch-size-1 inference for actors, matching what the learner computes in the same seq mode.

    Per episode: `reset()`, then for every step: at a chunk start, `chunk_start_state()` (chunk mode) and
    `context()` (window mode) give what to store in the Chunk; then `step(depth, features, rng)`.
    """

    def __init__(
        self,
        model_cfg: ModelConfig | None = None,
        seq_mode: str = "chunk",
        device: str = "cpu",
        weights: dict[str, np.ndarray] | None = None,
        window: int = SEQ_LEN,
        onednn: bool = False,
    ) -> None:
        # oneDNN's convolutions pay a set-up cost per call that batch-1 inputs never win back: without it an
        # actor's step costs about 0.8x (`iarl bench sim` times both); the learner's batches keep it.
        self.onednn = onednn
        self.mode = check_seq_mode(seq_mode)
        self.device = torch.device(device)
        self.window = window
        self.model = ActorCritic(model_cfg).to(self.device).eval()
        self.hidden_size = self.model.cfg.lstm_hidden
        self.reset()
        if weights is not None:
            self.load_weights(weights)

    def load_weights(self, weights: dict[str, np.ndarray]) -> None:
        """New weights; swap them at a chunk boundary so one chunk has one behaviour version.

        Window mode re-embeds the cached frames, so the next windows are exactly the new policy's. Chunk
        mode keeps the LSTM state (computed by the old weights), as stored-state recurrent PPO does.
        """
        self.model.load_weights(weights)
        if self.mode == "window" and self._ctx_depth:
            with torch.inference_mode():
                d = torch.from_numpy(np.stack(self._ctx_depth)).to(self.device)
                f = torch.from_numpy(np.stack(self._ctx_feat)).to(self.device)
                self._emb_ring = deque(self.model.policy.encoder(d, f).split(1), maxlen=self.window - 1)

    def export_weights(self) -> dict[str, np.ndarray]:
        return self.model.export_weights()

    @property
    def sigma(self) -> np.ndarray:
        return torch.exp(self.model.policy.log_std.detach()).cpu().numpy().astype(np.float32)

    def reset(self) -> None:
        """Start of an episode: zero LSTM states, empty window history."""
        z = torch.zeros(1, 1, self.hidden_size, device=self.device)
        self._pi_state = (z, z.clone())
        self._v_state = (z.clone(), z.clone())
        self._emb_ring: deque[Tensor] = deque(maxlen=self.window - 1)  # past policy embeddings
        self._ctx_depth: deque[np.ndarray] = deque(maxlen=self.window - 1)
        self._ctx_feat: deque[np.ndarray] = deque(maxlen=self.window - 1)

    def chunk_start_state(self) -> np.ndarray:
        """(4, hidden) rows h_pi, c_pi, h_v, c_v before the next step (chunk mode); (0, hidden) in window mode."""
        if self.mode != "chunk":
            return np.zeros((0, self.hidden_size), np.float32)
        rows = [*self._pi_state, *self._v_state]
        return torch.cat([r.reshape(1, -1) for r in rows]).cpu().numpy().astype(np.float32)

    def context(self) -> tuple[np.ndarray, np.ndarray]:
        """Window mode: the up to 24 frames of this episode before the next step (depth, features)."""
        if self.mode != "window" or not self._ctx_depth:
            return np.zeros((0, DEPTH_H, DEPTH_W), np.float32), np.zeros((0, N_FEATURES), np.float32)
        return np.stack(self._ctx_depth), np.stack(self._ctx_feat)

    @torch.inference_mode()
    def step(
        self,
        depth: np.ndarray,
        features: np.ndarray,
        rng: np.random.Generator | torch.Generator | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """One decision. Returns (raw action float32[2], its log-prob, mean float32[2]).

        The raw Gaussian sample is returned; the actor clips it to [-1, 1] to fly. `deterministic` returns
        the mean (and its log-prob).
        """
        with torch.backends.mkldnn.flags(enabled=self.onednn):
            return self._step(depth, features, rng, deterministic)

    def _step(
        self,
        depth: np.ndarray,
        features: np.ndarray,
        rng: np.random.Generator | torch.Generator | None,
        deterministic: bool,
    ) -> tuple[np.ndarray, float, np.ndarray]:
        depth = np.asarray(depth, np.float32)
        features = np.asarray(features, np.float32)
        d = torch.from_numpy(depth).to(self.device).view(1, DEPTH_H, DEPTH_W)
        f = torch.from_numpy(features).to(self.device).view(1, N_FEATURES)
        pol = self.model.policy
        emb = pol.encoder(d, f)  # (1, E)
        if self.mode == "chunk":
            out, self._pi_state = pol.lstm(emb.unsqueeze(1), self._pi_state)
            val = self.model.value  # carried so (h_v, c_v) can be stored at the next chunk start
            _, self._v_state = val.lstm(val.encoder(d, f).unsqueeze(1), self._v_state)
            h = out[:, -1]
        else:
            seq = torch.cat([*self._emb_ring, emb]).unsqueeze(0)  # (1, L<=25, E), zero initial state
            out, _ = pol.lstm(seq)
            h = out[:, -1]
            self._emb_ring.append(emb)
            self._ctx_depth.append(depth.copy())
            self._ctx_feat.append(features.copy())
        mu = pol.mean(h)[0].double().cpu().numpy()
        log_std = pol.log_std.double().cpu().numpy()
        eps = None if deterministic else draw_eps(rng)
        action, logp, mu32 = sample_gaussian(mu, log_std, eps)
        return action, float(logp), mu32


class BatchPolicyRunner:
    """Inference for K drones of one actor (`iarl actor --envs K`, chunk mode): one batched forward of both
    nets per step for the drones that fly it, each drone with its own LSTM states and episode.

    The value net is run too, only to carry (h_v, c_v) to each chunk's start, as `PolicyRunner` does. The
    convolutions run with oneDNN from 4 drones on, where its set-up cost per call is won back (batch 1 runs
    faster without it: `PolicyRunner`). `slot(i)` is drone i's view with the `PolicyRunner` methods a
    `ChunkRecorder` reads (`chunk_start_state`, `context`).
    """

    ONEDNN_FROM = 4  # drones per forward from which oneDNN's convolutions are faster (iarl bench sim --envs)

    def __init__(
        self,
        n: int,
        model_cfg: ModelConfig | None = None,
        weights: dict[str, np.ndarray] | None = None,
        onednn: bool | None = None,
    ) -> None:
        if n < 1:
            raise ValueError(f"a batch runner flies at least one drone, not {n}")
        self.n = n
        self.mode = "chunk"
        self.onednn = n >= self.ONEDNN_FROM if onednn is None else onednn
        self.model = ActorCritic(model_cfg).eval()
        self.hidden_size = self.model.cfg.lstm_hidden
        # rows h_pi, c_pi, h_v, c_v per drone: the layout of Chunk.state
        self._state = torch.zeros(4, n, self.hidden_size)
        if weights is not None:
            self.load_weights(weights)

    def load_weights(self, weights: dict[str, np.ndarray]) -> None:
        """New weights for every drone; their LSTM states are kept, as stored-state recurrent PPO does."""
        self.model.load_weights(weights)

    def export_weights(self) -> dict[str, np.ndarray]:
        return self.model.export_weights()

    def reset(self, i: int) -> None:
        """Drone i starts an episode: zero LSTM states."""
        self._state[:, i] = 0.0

    def slot(self, i: int) -> _Slot:
        return _Slot(self, i)

    def chunk_start_state(self, i: int) -> np.ndarray:
        return self._state[:, i].numpy().astype(np.float32, copy=True)

    @torch.inference_mode()
    def step(
        self,
        slots: np.ndarray,
        depth: np.ndarray,
        features: np.ndarray,
        eps: np.ndarray,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One decision for the drones `slots` (int array of M distinct slot indices): depth (M, H, W),
        features (M, F), eps (M, 2) standard-normal draws (each drone's own generator). Returns raw actions
        float32 (M, 2), their log-probs float64 (M,), means float32 (M, 2), computed as `PolicyRunner.step`
        computes them for one drone."""
        idx = torch.as_tensor(np.asarray(slots, np.int64))
        d = torch.from_numpy(np.ascontiguousarray(depth, np.float32)).view(-1, DEPTH_H, DEPTH_W)
        f = torch.from_numpy(np.ascontiguousarray(features, np.float32)).view(-1, N_FEATURES)
        state = self._state.index_select(1, idx)
        pol, val = self.model.policy, self.model.value
        with torch.backends.mkldnn.flags(enabled=self.onednn):
            out, (h_pi, c_pi) = pol.lstm(pol.encoder(d, f).unsqueeze(1), (state[0:1], state[1:2]))
            _, (h_v, c_v) = val.lstm(val.encoder(d, f).unsqueeze(1), (state[2:3], state[3:4]))
        self._state.index_copy_(1, idx, torch.cat([h_pi, c_pi, h_v, c_v]))
        mu = pol.mean(out[:, -1]).double().numpy()
        log_std = pol.log_std.double().numpy()
        return sample_gaussian(mu, log_std, None if deterministic else np.asarray(eps, np.float64))


class _Slot:
    """Drone i of a BatchPolicyRunner as a ChunkRecorder sees a runner."""

    def __init__(self, runner: BatchPolicyRunner, i: int) -> None:
        self.runner, self.i = runner, i

    def chunk_start_state(self) -> np.ndarray:
        return self.runner.chunk_start_state(self.i)

    def context(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((0, DEPTH_H, DEPTH_W), np.float32), np.zeros((0, N_FEATURES), np.float32)


def draw_eps(rng: np.random.Generator | torch.Generator | None) -> np.ndarray:
    """One step's standard-normal draw for pi_theta's sample, from the flight's generator (a fresh one if None):
    the one way every runner draws, so a flight is the same whichever runner flies it."""
    if isinstance(rng, torch.Generator):
        return torch.randn(ACTION_DIM, generator=rng, dtype=torch.float64).numpy()
    return (rng if rng is not None else np.random.default_rng()).standard_normal(ACTION_DIM)


def sample_gaussian(
    mu: np.ndarray, log_std: np.ndarray, eps: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pi_theta's draw mu + sigma * eps (the mean when `eps` is None), clipped where only an absurd sigma
    reaches, and the log-prob of the stored (clipped) value so the learner's ratios stay exact. mu (..., 2)
    float64. Returns (action float32, logp float64 (...,), mu float32)."""
    if eps is None:
        action = mu.astype(np.float32)
    else:
        action = np.clip(mu + np.exp(log_std) * eps, -MAX_RAW_ACTION, MAX_RAW_ACTION).astype(np.float32)
    z = (action.astype(np.float64) - mu) * np.exp(-log_std)
    logp = np.sum(-0.5 * z * z - log_std - 0.5 * LOG_2PI, axis=-1)
    return action, logp, mu.astype(np.float32)
