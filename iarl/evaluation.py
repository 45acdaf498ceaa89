"""The paper's evaluation protocol (section 5.1) on the 10 test scenes.

Normal Test: pi_theta alone, R_NT = sum r, collisions counted. Intervention Aided Test: the expert may take
over, R_IAT = sum r_mix and IR = sum g / sum 1. Every figure is averaged over the test scenes, as the paper
does. Both tests fly pi_theta as trained, sampling its Gaussian (the paper: in the Intervention Aided Test "the
reward and the behavior policy of the training and the testing are coherent"), from a seed per scene so a
version's score is reproducible; `deterministic=True` flies the mean action instead.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from iarl.expert.expert import Expert
from iarl.policy.model import PolicyRunner
from iarl.rollout import EpisodeStats, run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv


@dataclass
class EvalReport:
    version: int
    r_nt: float
    r_iat: float
    ir: float
    collision_rate_nt: float
    success_rate_nt: float
    collision_rate_iat: float
    n_scenes: int
    per_scene_nt: list[dict]
    per_scene_iat: list[dict]

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _row(s: EpisodeStats) -> dict:
    return {
        "scene": s.scenario,
        "reward": s.reward,
        "reward_mix": s.reward_mix,
        "steps": s.steps,
        "ir": s.intervention_rate,
        "collision": s.collision,
        "success": s.success,
    }


def evaluate(
    runner: PolicyRunner,
    version: int,
    env: NavigationEnv,
    expert: Expert,
    scenes: Sequence[scen.Scenario],
    seed: int = 0,
    should_stop: Callable[[], bool] | None = None,
    deterministic: bool = False,
    pause: Callable[[], object] | None = None,
) -> EvalReport | None:
    """Run both tests on `scenes`; None if `should_stop` interrupted it. `pause()` runs before every step (the
    evaluator waits there while the learner updates: iarl.flow.UpdateYield); the episode is simulated, so a
    pause changes nothing it computes."""
    before_step = (lambda _obs: pause()) if pause is not None else None
    nt: list[EpisodeStats] = []
    iat: list[EpisodeStats] = []
    for scene in scenes:
        for rows, fn in ((nt, None), (iat, expert.act)):
            if should_stop is not None and should_stop():
                return None
            rng = np.random.default_rng([seed, scene.index])
            if fn is not None:
                expert.reset(scene.index)
            episode = run_episode(
                env,
                runner,
                fn,
                rng,
                scene=scene,
                deterministic=deterministic,
                should_stop=should_stop,
                before_step=before_step,
            )
            if should_stop is not None and should_stop():
                return None  # interrupted mid-episode: no partial report
            rows.append(episode)
    return EvalReport(
        version=version,
        r_nt=float(np.mean([s.reward for s in nt])),
        r_iat=float(np.mean([s.reward_mix for s in iat])),
        ir=float(np.mean([s.intervention_rate for s in iat])),
        collision_rate_nt=float(np.mean([s.collision for s in nt])),
        success_rate_nt=float(np.mean([s.success for s in nt])),
        collision_rate_iat=float(np.mean([s.collision for s in iat])),
        n_scenes=len(scenes),
        per_scene_nt=[_row(s) for s in nt],
        per_scene_iat=[_row(s) for s in iat],
    )
