"""`gymnasium.make("iarl/Navigation-v0", ...)`: the navigation task for code written against Gymnasium.

Registered when `iarl.sim` is imported (`import iarl.sim`, or any `iarl.sim.*` module), or by naming the module
in the id: `gymnasium.make("iarl.sim:iarl/Navigation-v0")`. Registering stores only the entry point's name,
so neither PyBullet nor the scenes are touched until an env is made.

Options are keyword arguments of `make`, as Gymnasium's own envs take theirs (`make("CartPole-v1",
sutton_barto_reward=True)`): any SimConfig field by name (`collision_penalty=50`, `max_steps=300`,
`goal_feature="route"`), or a whole `sim=` (a SimConfig or a mapping of its fields) that flat fields then
override; `split` picks the scenes (`train`: 0..79, the scenes iarl's actors fly, the default; `validation`:
80..89; `test`: the paper's 90..99), `scenes` names scene indices instead; `render=False` skips the depth
camera (zero-cost images of the far plane). The env ends its own episodes at `max_steps` (truncated), so the
spec has no TimeLimit of its own: one fixed there would cut a longer `max_steps` short.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

from iarl.config import SimConfig

ENV_ID = "iarl/Navigation-v0"
ENTRY_POINT = "iarl.sim.gym_registration:make_navigation_env"
SIM_FIELDS = tuple(f.name for f in dataclasses.fields(SimConfig))


def sim_from_options(sim: SimConfig | Mapping[str, Any] | None = None, **fields: Any) -> SimConfig:
    """The SimConfig of `make`'s options: `sim` as the base, flat SimConfig fields over it. An unknown field
    is a TypeError naming it (as a constructor's unknown keyword is), not a silent no-op."""
    if sim is None:
        base = SimConfig()
    elif isinstance(sim, SimConfig):
        base = sim
    elif isinstance(sim, Mapping):
        base = _replace(SimConfig(), dict(sim), "sim=")
    else:
        raise TypeError(f"sim= must be a SimConfig or a mapping of its fields, not {type(sim).__name__}")
    return _replace(base, fields, "")


def _replace(base: SimConfig, changes: dict[str, Any], where: str) -> SimConfig:
    unknown = sorted(set(changes) - set(SIM_FIELDS))
    if unknown:
        raise TypeError(
            f"{ENV_ID}: unknown option {where}{unknown[0]!r}; options are SimConfig fields "
            f"({', '.join(SIM_FIELDS)}) and sim, split, scenes, render"
        )
    # a list given for a tuple field (start=[5, -1]) keeps the frozen config hashable and comparable
    changes = {k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()}
    return dataclasses.replace(base, **changes)


def make_navigation_env(
    sim: SimConfig | Mapping[str, Any] | None = None,
    split: str = "train",
    scenes: Iterable[int] | None = None,
    render: bool = True,
    render_mode: str | None = None,
    **fields: Any,
):
    """The NavigationEnv of `make`'s options (module docstring). Returns an `iarl.sim.env.NavigationEnv`."""
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv  # PyBullet: only once an env is made

    if render_mode is not None:  # make() passes it only when asked; the env draws nothing of its own
        raise ValueError(f"{ENV_ID} has no render modes (got render_mode={render_mode!r})")
    cfg = sim_from_options(sim, **fields)
    every = scen.generate()
    if scenes is not None:
        wanted = [int(i) for i in scenes]
        bad = [i for i in wanted if not 0 <= i < len(every)]
        if bad or not wanted:
            raise ValueError(f"scenes= must be scene indices in 0..{len(every) - 1}, got {list(scenes)}")
        chosen = tuple(every[i] for i in wanted)
    else:
        chosen = scen.subset(every, split)
    return NavigationEnv(cfg=cfg, scenes=chosen, render=render)


def register() -> None:
    """Put ENV_ID in Gymnasium's registry (again is harmless: the same spec, no override warning)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)
