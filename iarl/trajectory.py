"""The trajectory chunk: the unit an actor records and the learner trains on.

A chunk is self-contained (docs/architecture.md, "Wire"): it carries everything the learner needs without looking at any
other chunk, so a lost or duplicated chunk never corrupts another. Chunks split an episode every `SEQ_LEN`
steps from its start; the last chunk of an episode may be shorter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from iarl.config import ACTION_DIM, DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN, SimConfig

MAX_RAW_ACTION = 20.0

# --- physical bounds of a chunk's values ---------------------------------------------------------------------
# One chunk with a finite but absurd value (a reward of 3e38, a logp of -1e4) turned every learner tensor to
# NaN: finiteness is not enough, every value must lie where the environment and the policy can put it.

# The base reward max(5 + 20 v_d - 50 v^2, 0) (iarl.sim.env.base_reward) is largest with v_d = v, at
# v = 20 / (2 * 50) = 0.2 m/s: 5 + 20^2 / (4 * 50) = 7. It is never below 0.
BASE_REWARD_MAX = 5.0 + 20.0**2 / (4.0 * 50.0)
REWARD_MARGIN = 1.0  # float32 rounding and small changes to the reward's shape, far below any attack value
# The policy's Gaussian head: sigma has no hard limit in the model, so a range is assumed here. Below 1e-3
# (1e-4 rad of tilt) a policy is deterministic for any purpose; above MAX_RAW_ACTION every sample is clipped.
SIGMA_MIN, SIGMA_MAX = 1e-3, MAX_RAW_ACTION
# The squared Mahalanobis distance sum(z^2) of a sample is chi-square with ACTION_DIM = 2 degrees of freedom:
# P(sum z^2 > 200) = exp(-100). The clip at MAX_RAW_ACTION only moves a sample toward the mean (raises logp).
LOGP_Z2_MAX = 200.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
# logp = sum_i(-z_i^2 / 2 - log sigma_i - log(2 pi) / 2): largest at z = 0 with the smallest sigma, smallest
# at the largest z with the largest sigma
LOGP_MAX = ACTION_DIM * (-math.log(SIGMA_MIN) - _HALF_LOG_2PI)  # ~ 11.98
LOGP_MIN = -0.5 * LOGP_Z2_MAX - ACTION_DIM * (math.log(SIGMA_MAX) + _HALF_LOG_2PI)  # ~ -107.8
UNIT_TOL = 1e-5  # float32 rounding of values that are clipped to [0, 1] or [-1, 1] in float64


@dataclass(frozen=True)
class ChunkLimits:
    """The range of every value of a chunk (see the derivations above); `Chunk.check` enforces them.

    `state_c_max`: an LSTM cell state grows by less than 1 per step from the zero state of an episode start
    (c_t = f c_{t-1} + i tanh(.), with f, i in (0, 1)), so at a chunk start it is below the episode's length;
    the hidden state h = o tanh(c) lies in [-1, 1].
    """

    reward_min: float
    reward_max: float
    logp_min: float = LOGP_MIN
    logp_max: float = LOGP_MAX
    raw_action_max: float = MAX_RAW_ACTION  # a g = 0 action is the raw Gaussian sample, flown clipped
    a_ref_max: float = 1.0 + 1e-6  # the expert acts in the env's action box [-1, 1]
    state_h_max: float = 1.0 + UNIT_TOL
    state_c_max: float = 600.0 + 1.0

    @classmethod
    def from_config(cls, sim: SimConfig | None = None) -> ChunkLimits:
        """Bounds for a simulation config: r in [-collision_penalty, BASE_REWARD_MAX], widened by the
        intervention penalty b (a producer storing r_mix = r - b g stays inside) and REWARD_MARGIN."""
        sim = sim or SimConfig()
        lo = -(sim.collision_penalty + sim.intervention_penalty) - REWARD_MARGIN
        return cls(
            reward_min=lo,
            reward_max=BASE_REWARD_MAX + REWARD_MARGIN,
            state_c_max=float(sim.max_steps) + 1.0,
        )


DEFAULT_LIMITS = ChunkLimits.from_config()


class ChunkError(ValueError):
    """A chunk that fails `Chunk.check`. `reason` is a label of iarl.wire.codec.REASONS (bad_shape, bad_value,
    non_finite, out_of_range); it is a ValueError, as `check` has always raised."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


# name -> (dtype, shape with "T" for the chunk length, "K" for the context length, "S" for state rows x hidden)
STEP_ARRAYS: dict[str, tuple[str, tuple]] = {
    "depth": ("float32", ("T", DEPTH_H, DEPTH_W)),
    "features": ("float32", ("T", N_FEATURES)),
    # a_mix: the policy's raw Gaussian sample where g = 0 (flown clipped to [-1, 1]; logp is of the raw
    # sample), a_ref where g = 1
    "action": ("float32", ("T", ACTION_DIM)),
    "a_ref": ("float32", ("T", ACTION_DIM)),  # the expert's action (zeros where no expert ran)
    "g": ("uint8", ("T",)),  # 1 where the expert had control
    "reward": ("float32", ("T",)),  # env reward r, with the -25 collision end; r_mix = r - b g is derived
    "terminated": ("uint8", ("T",)),  # collision or goal
    "truncated": ("uint8", ("T",)),  # 600-step time limit
    "logp": ("float32", ("T",)),  # behaviour log-prob of `action` under pi_theta of `version`
    # 1 where `action` is pi_theta's draw at this very step; 0 where the drone flew on pi_theta's draw of an
    # earlier step (action repeat, AlgoConfig.action_repeat) or the expert flew (g = 1). The policy-gradient
    # terms run over these steps only: on the others the action was not chosen by pi_theta(.|s_t).
    "sampled": ("uint8", ("T",)),
}


@dataclass
class Chunk:
    actor: str
    episode: int
    seq: int  # per-actor sequence number, strictly increasing across episodes: duplicates are harmless
    version: int  # weights version that produced the behaviour log-probs
    scenario: int
    t0: int  # step index within the episode of the first step
    depth: np.ndarray
    features: np.ndarray
    action: np.ndarray
    a_ref: np.ndarray
    g: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    logp: np.ndarray
    next_depth: np.ndarray  # observation after the last step (bootstrap V(s_{T+1}))
    next_features: np.ndarray
    # chunk mode: LSTM (h_pi, c_pi, h_v, c_v) at chunk start, shape (4, hidden); window mode: shape (0, hidden)
    state: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    # window mode: up to SEQ_LEN - 1 frames before t0 of the same episode, so the first windows are whole
    context_depth: np.ndarray = field(default_factory=lambda: np.zeros((0, DEPTH_H, DEPTH_W), np.float32))
    context_features: np.ndarray = field(default_factory=lambda: np.zeros((0, N_FEATURES), np.float32))
    # see STEP_ARRAYS; None: every step the policy flew drew its own action (no action repeat)
    sampled: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.sampled is None:
            self.sampled = (np.asarray(self.g) == 0).astype(np.uint8)

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    @property
    def ends_episode(self) -> bool:
        return bool(self.terminated[-1] or self.truncated[-1])

    def check(self, hidden: int | None = None, limits: ChunkLimits | None = None) -> None:
        """Raise ChunkError (a ValueError) if shapes, dtypes or values are inconsistent or out of range.

        `limits`: the value ranges (default: those of the default SimConfig, `DEFAULT_LIMITS`).
        """
        lim = limits or DEFAULT_LIMITS
        t = len(self)
        if not 1 <= t <= SEQ_LEN:
            raise ChunkError("bad_shape", f"chunk length {t} outside 1..{SEQ_LEN}")
        for name, (dtype, shape) in STEP_ARRAYS.items():
            arr = getattr(self, name)
            want = tuple(t if d == "T" else d for d in shape)
            if arr.dtype != np.dtype(dtype) or arr.shape != want:
                raise ChunkError("bad_shape", f"{name}: got {arr.dtype}{arr.shape}, want {dtype}{want}")
        if self.next_depth.shape != (DEPTH_H, DEPTH_W) or self.next_features.shape != (N_FEATURES,):
            raise ChunkError("bad_shape", "next observation has the wrong shape")
        k = self.context_depth.shape[0]
        if (
            k > SEQ_LEN - 1
            or self.context_depth.shape[1:] != (DEPTH_H, DEPTH_W)
            or self.context_features.shape != (k, N_FEATURES)
        ):
            raise ChunkError("bad_shape", "window context has the wrong shape")
        if self.state.ndim != 2 or self.state.shape[0] not in (0, 4):
            raise ChunkError("bad_shape", "LSTM state must have 0 or 4 rows")
        if hidden is not None and self.state.shape[0] == 4 and self.state.shape[1] != hidden:
            raise ChunkError("bad_shape", f"LSTM state hidden size {self.state.shape[1]} != {hidden}")
        if np.any(self.terminated[:-1] | self.truncated[:-1]):
            raise ChunkError("bad_value", "an episode end may only be the chunk's last step")
        for name in _FLOAT_ARRAYS:
            if not np.all(np.isfinite(getattr(self, name))):
                raise ChunkError("non_finite", f"{name} has non-finite values")
        # ranges after finiteness: NaN compares false and would slip through a range test
        for name in ("g", "terminated", "truncated", "sampled"):
            if np.any(getattr(self, name) > 1):
                raise ChunkError("out_of_range", f"{name} must be 0 or 1")
        _within(self.reward, "reward", lim.reward_min, lim.reward_max)
        _within(self.logp, "logp", lim.logp_min, lim.logp_max)
        _within(self.action, "action", -lim.raw_action_max, lim.raw_action_max)
        _within(self.a_ref, "a_ref", -lim.a_ref_max, lim.a_ref_max)
        # where the expert flew (g = 1) the stored action is a_ref, inside the env's action box
        _within(self.action[self.g == 1], "action where g = 1", -lim.a_ref_max, lim.a_ref_max)
        for name in ("depth", "next_depth", "context_depth", "features", "next_features", "context_features"):
            _within(getattr(self, name), name, -UNIT_TOL, 1.0 + UNIT_TOL)  # clipped depth, two-hot bins
        if self.state.shape[0] == 4:  # rows (h_pi, c_pi, h_v, c_v)
            _within(self.state[0::2], "LSTM state h", -lim.state_h_max, lim.state_h_max)
            _within(self.state[1::2], "LSTM state c", -lim.state_c_max, lim.state_c_max)
        if np.any((self.sampled == 1) & (self.g == 1)):
            raise ChunkError(
                "bad_value", "a step the expert flew (g = 1) cannot be pi_theta's draw (sampled = 1)"
            )


_FLOAT_ARRAYS = (
    "depth",
    "features",
    "action",
    "a_ref",
    "reward",
    "logp",
    "next_depth",
    "next_features",
    "state",
    "context_depth",
    "context_features",
)


def _within(arr: np.ndarray, name: str, lo: float, hi: float) -> None:
    if arr.size and (arr.min() < lo or arr.max() > hi):
        raise ChunkError(
            "out_of_range",
            f"{name} in [{float(arr.min()):.6g}, {float(arr.max()):.6g}] is outside [{lo:.6g}, {hi:.6g}]",
        )
