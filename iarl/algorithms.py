"""The table of algorithms: every per-algorithm fact in one torch-free place (docs/architecture.md, "Roles").

The learner's, the actor's and `iarl up`'s flag choices, the actor's rules (ask an expert? hold episodes to drop
collided ones?), the expert mode `iarl up` starts, and `make_algorithm` all read this table. Adding an
algorithm is one row here and its update class.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class AlgorithmSpec:
    name: str
    update: str  # "module:Class" of its Algorithm subclass (imported only by the learner: torch)
    expert_mode: str | None  # what the expert does for its actors: gated | always | never; None: no expert
    drops_collided: bool  # the paper's IARL rule: collided episodes are not trained on
    kwargs: dict = field(default_factory=dict)  # passed to the update class
    summary: str = ""

    @property
    def needs_expert(self) -> bool:
        return self.expert_mode is not None


TABLE: dict[str, AlgorithmSpec] = {
    spec.name: spec
    for spec in (
        AlgorithmSpec(
            "iarl", "iarl.algos.iarl:IARL", "gated", True, summary="IARL (Imitation): eq. IARL-PPO, alpha = 2"
        ),
        AlgorithmSpec(
            "iarl-noim",
            "iarl.algos.iarl:IARL",
            "gated",
            True,
            {"alpha": 0.0},
            "IARL (No Imitation): alpha = 0",
        ),
        AlgorithmSpec(
            "ppo", "iarl.algos.ppo:PPO", None, False, summary="RL: PPO with GAE, collisions as feedback"
        ),
        AlgorithmSpec(
            "sl",
            "iarl.algos.imitation:SL",
            "always",
            False,
            summary="behaviour cloning on frames pi_ref flies",
        ),
        AlgorithmSpec(
            "dagger",
            "iarl.algos.imitation:DAgger",
            "never",
            False,
            summary="DAgger: pi_theta flies, a_ref recorded, aggregate and refit",
        ),
    )
}
NAMES: tuple[str, ...] = tuple(TABLE)


def spec(name: str) -> AlgorithmSpec:
    try:
        return TABLE[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}: choose one of {', '.join(NAMES)}") from None
