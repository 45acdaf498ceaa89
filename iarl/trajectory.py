"""The trajectory chunk: the unit an actor records and the learner trains on.

A chunk is self-contained (DESIGN section 6): it carries everything the learner needs without looking at any
other chunk, so a lost or duplicated chunk never corrupts another. Chunks split an episode every `SEQ_LEN`
steps from its start; the last chunk of an episode may be shorter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from iarl.config import ACTION_DIM, DEPTH_H, DEPTH_W, N_FEATURES, SEQ_LEN

MAX_RAW_ACTION = 20.0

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

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    @property
    def ends_episode(self) -> bool:
        return bool(self.terminated[-1] or self.truncated[-1])

    def check(self, hidden: int | None = None) -> None:
        """Raise ValueError if shapes, dtypes or values are inconsistent."""
        t = len(self)
        if not 1 <= t <= SEQ_LEN:
            raise ValueError(f"chunk length {t} outside 1..{SEQ_LEN}")
        for name, (dtype, shape) in STEP_ARRAYS.items():
            arr = getattr(self, name)
            want = tuple(t if d == "T" else d for d in shape)
            if arr.dtype != np.dtype(dtype) or arr.shape != want:
                raise ValueError(f"{name}: got {arr.dtype}{arr.shape}, want {dtype}{want}")
        if self.next_depth.shape != (DEPTH_H, DEPTH_W) or self.next_features.shape != (N_FEATURES,):
            raise ValueError("next observation has the wrong shape")
        k = self.context_depth.shape[0]
        if (
            k > SEQ_LEN - 1
            or self.context_depth.shape[1:] != (DEPTH_H, DEPTH_W)
            or self.context_features.shape != (k, N_FEATURES)
        ):
            raise ValueError("window context has the wrong shape")
        if self.state.ndim != 2 or self.state.shape[0] not in (0, 4):
            raise ValueError("LSTM state must have 0 or 4 rows")
        if hidden is not None and self.state.shape[0] == 4 and self.state.shape[1] != hidden:
            raise ValueError(f"LSTM state hidden size {self.state.shape[1]} != {hidden}")
        if np.any(self.terminated[:-1] | self.truncated[:-1]):
            raise ValueError("an episode end may only be the chunk's last step")
        for name in (
            "depth",
            "features",
            "action",
            "a_ref",
            "reward",
            "logp",
            "next_depth",
            "next_features",
            "state",
        ):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} has non-finite values")
        if np.any(np.abs(self.a_ref) > 1.0 + 1e-6):
            raise ValueError("a_ref must lie in [-1, 1]")
        if np.any(np.abs(self.action) > MAX_RAW_ACTION):
            raise ValueError(f"raw actions beyond +-{MAX_RAW_ACTION} are not a Gaussian sample of ours")
        if np.any(self.g > 1):
            raise ValueError("g must be 0 or 1")
