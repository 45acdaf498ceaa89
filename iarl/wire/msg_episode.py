"""The `episode` schema: how one training episode of one actor ended, put by the actor when the episode ends
(docs/architecture.md, "Wire").

Chunks cannot say this: an IARL actor drops the episodes that ended in a collision before it publishes them (the
paper trains on none), so the learner sees only the survivors. This message is sent for every episode, kept or
dropped, and is what the learner's `episodes.jsonl` (and the report's "collisions while training") counts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from iarl.wire.fields import WireError, get_float, get_int, get_name, pack, unpack
from iarl.wire.keys import NAME_RE
from iarl.wire.msg_eval import MAX_SCENES

EPISODE_MAX_STEPS = 10**7
_EPISODE_MAX_REWARD = 1e9
_INTS = ("episode", "version", "scenario", "steps", "interventions", "collision", "success", "kept")


@dataclass(frozen=True)
class EpisodeEnd:
    actor: str
    episode: int  # the actor's episode id (the chunks' `episode`)
    version: int  # weights version flying when it ended
    scenario: int  # scene index, as in its chunks (a real drone's chunks say which flight it was)
    steps: int  # steps flown
    interventions: int  # steps the expert flew (g = 1)
    collision: bool  # ended by a collision
    success: bool  # reached the goal
    kept: bool  # its chunks were published (False: dropped, as IARL drops a collided episode)
    reward: float  # sum of r over its steps

    @property
    def intervention_rate(self) -> float:
        return self.interventions / max(1, self.steps)

    def as_row(self) -> dict[str, Any]:
        """A JSON-ready dict of every field (one line of `episodes.jsonl`)."""
        return {
            "actor": self.actor,
            **{name: int(getattr(self, name)) for name in _INTS},
            "reward": float(self.reward),
        }


def encode_episode(e: EpisodeEnd) -> bytes:
    """An `episode` v1 message; raises ValueError for a value every receiver would refuse."""
    if NAME_RE.fullmatch(e.actor) is None:
        raise ValueError(f"actor name {e.actor!r} is not valid")
    if not 0 <= e.interventions <= e.steps <= EPISODE_MAX_STEPS:
        raise ValueError(
            f"need 0 <= interventions <= steps <= {EPISODE_MAX_STEPS}: {e.interventions}, {e.steps}"
        )
    fields: dict[str, Any] = {"actor": e.actor, "reward": float(e.reward)}
    fields |= {name: int(getattr(e, name)) for name in _INTS}
    return pack("episode", fields)


def decode_episode(data: Any, expect_actor: str | None = None) -> EpisodeEnd:
    """Decode and check an `episode` message. `expect_actor`: the actor the key names; another is `bad_value`."""
    msg = unpack(data, "episode")
    actor = get_name(msg, "actor")
    if expect_actor is not None and actor != expect_actor:
        raise WireError("bad_value", f"episode of actor {actor!r} arrived on the key of {expect_actor!r}")
    steps = get_int(msg, "steps", 0, EPISODE_MAX_STEPS)
    return EpisodeEnd(
        actor=actor,
        episode=get_int(msg, "episode"),
        version=get_int(msg, "version"),
        scenario=get_int(msg, "scenario", -1, MAX_SCENES),
        steps=steps,
        interventions=get_int(msg, "interventions", 0, steps),
        collision=bool(get_int(msg, "collision", 0, 1)),
        success=bool(get_int(msg, "success", 0, 1)),
        kept=bool(get_int(msg, "kept", 0, 1)),
        reward=get_float(msg, "reward", -_EPISODE_MAX_REWARD, _EPISODE_MAX_REWARD),
    )
