"""Value-target normalisation with output preservation (PopArt, van Hasselt et al. 2016, without the
adaptive step of the paper's "Art" part).

Why: returns here are about 50 to 170 (r is 5 to 7 per step, gamma = 0.96), and a critic that starts at 0
and moves about 1e-3 per Adam step needs thousands of steps before its values mean anything; until then the
advantages are returns minus noise. The critic instead predicts targets scaled by running statistics of
every target seen, and when the statistics move, the value head's last layer is rescaled so V(s) in return
units stays exactly what it was.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class ValueNormalizer:
    """Running mean and variance of value targets (Chan et al.'s parallel update over whole batches)."""

    def __init__(self, min_std: float = 1e-2) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 0.0
        self.min_std = min_std

    @property
    def std(self) -> float:
        return max(math.sqrt(self.var), self.min_std)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean

    def update(self, targets: torch.Tensor, head: nn.Linear | None = None) -> None:
        """Fold a batch of targets into the statistics; rescale `head` so its denormalised output is kept
        (from the second batch on)."""
        n = int(targets.numel())
        if n == 0:
            return
        b_mean, b_var = float(targets.mean()), float(targets.var(unbiased=False))
        old_mean, old_std = self.mean, self.std
        first = self.count == 0
        if first:
            self.mean, self.var = b_mean, b_var
        else:
            total = self.count + n
            delta = b_mean - self.mean
            self.mean += delta * n / total
            self.var = (self.var * self.count + b_var * n + delta * delta * self.count * n / total) / total
        self.count += n
        # an untrained critic's output means nothing: the first batch only sets the scale, so the critic
        # starts at the targets' mean instead of being held at 0
        if head is not None and not first:
            with torch.no_grad():  # old_std * (w x + b) + old_mean == new_std * (w' x + b') + new_mean
                head.weight.mul_(old_std / self.std)
                head.bias.mul_(old_std).add_(old_mean - self.mean).div_(self.std)

    def state_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.mean, self.var, self.count = float(state["mean"]), float(state["var"]), float(state["count"])
