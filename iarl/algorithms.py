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
    # AlgoConfig fields this method sets over the preset's (a method that is another's plus an option)
    config: dict = field(default_factory=dict)
    # The paper's RL and IARL optimise sigma with theta; SL and DAgger fit the mean by squared error, so their
    # pi_theta is the regressor mu_theta and the untrained sigma of the shared Gaussian head is not theirs to
    # fly: their actors and tests fly the mean (policy_mode), the others sample (docs/architecture.md, "Roles").
    learns_sigma: bool = True

    @property
    def policy_mode(self) -> str:
        """How pi_theta is flown, in training and in the tests: "sample" its Gaussian, or its "mean"."""
        return "sample" if self.learns_sigma else "mean"

    @property
    def needs_expert(self) -> bool:
        return self.expert_mode is not None

    @property
    def expert_flies_training(self) -> bool:
        """The expert flies every training step (SL's data is pi_ref's own flights): its share of the training
        steps is 1 by construction and says nothing about how often the policy needs it."""
        return self.expert_mode == "always"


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
            "iarl-replay",
            "iarl.algos.iarl:IARL",
            "gated",
            True,
            summary="IARL (Imitation) with intervention replay, not the paper's: past take-overs stay in the "
            "imitation term (AlgoConfig.imitation_replay_frames)",
            config={"imitation_replay_frames": 50_000},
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
            learns_sigma=False,
        ),
        AlgorithmSpec(
            "dagger",
            "iarl.algos.imitation:DAgger",
            "never",
            False,
            summary="DAgger: pi_theta flies, a_ref recorded, aggregate and refit",
            learns_sigma=False,
        ),
    )
}
NAMES: tuple[str, ...] = tuple(TABLE)


def spec(name: str) -> AlgorithmSpec:
    try:
        return TABLE[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}: choose one of {', '.join(NAMES)}") from None


def expert_flies_training(algo: str) -> bool:
    """Whether `algo`'s training flights are all the expert's (False for an unknown algorithm)."""
    known = TABLE.get(algo)
    return known is not None and known.expert_flies_training


def policy_mode(choice: str, algo: str | None) -> str:
    """An --eval-policy choice: "sample" or "mean" as given; "auto" flies `algo` as its actors do (the mean for
    SL and DAgger, samples otherwise; an unknown or missing algorithm samples)."""
    if choice != "auto":
        return choice
    try:
        return spec(str(algo)).policy_mode
    except ValueError:
        return "sample"
