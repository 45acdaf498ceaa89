"""PPO with the adaptive KL penalty (Schulman et al. 2017): IARL's machinery with no expert.

Every valid step is on-policy (g is treated as all zero even if set), so the surrogate and the KL cover
all steps and there is no imitation term; collisions are the only feedback.
"""

from __future__ import annotations

from iarl.algos.iarl import IARL
from iarl.config import AlgoConfig, ModelConfig


class PPO(IARL):
    name = "ppo"
    uses_expert = False

    def __init__(self, model_cfg: ModelConfig, algo_cfg: AlgoConfig, seed: int = 0) -> None:
        super().__init__(model_cfg, algo_cfg, alpha=0.0, seed=seed)
