"""The paper's evaluation protocol (section 5.1) on the 10 test scenes.

Normal Test: pi_theta alone, R_NT = sum r, collisions counted. Intervention Aided Test: the expert may take
over, R_IAT = sum r_mix and IR = sum g / sum 1. Every figure is averaged over the test scenes, as the paper
does. Both tests fly pi_theta as trained, sampling its Gaussian (the paper: in the Intervention Aided Test "the
reward and the behavior policy of the training and the testing are coherent"), from a seed per scene so a
version's score is reproducible; `deterministic=True` flies the mean action instead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from iarl.config import SimConfig
from iarl.expert.expert import Expert
from iarl.policy.model import PolicyRunner, one_thread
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


# --- a final test of many episodes -----------------------------------------------------------------------------

Z95 = 1.959964  # two-sided 95% quantile of the standard normal


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (it stays inside [0, 1] and is not empty at 0 or n)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def distinct_normal_tests(reports: Sequence[EvalReport]) -> list[EvalReport]:
    """The evaluations of a policy flown by its mean, its copied Normal Tests left out: without an expert's
    draws a scene's Normal-Test episode is the same under every seed, so only the first evaluation keeps its
    Normal Test (an evaluation with no Normal-Test rows adds nothing to `pooled_summary`'s Normal-Test figures)."""
    return [rep if i == 0 else replace(rep, per_scene_nt=[]) for i, rep in enumerate(reports)]


def pooled_summary(reports: Sequence[EvalReport], nt_deterministic: bool = False) -> dict:
    """Both tests of several evaluations of one weights version (e.g. seeds 0-4), pooled per test scene.

    Each figure is the mean over scenes of the scene's mean over its episodes, as a single evaluation's is.
    Normal-Test collisions come with a 95% Wilson interval over all the episodes (treating them as one binomial
    sample is conservative: stratifying by scene only narrows it). IR comes with a 95% normal interval from
    the stratified standard error, sqrt(sum_s var_s / k_s) / S, i.e. the noise of the episodes on this fixed
    set of scenes, not the spread between scenes; it is None (no interval) unless every scene has two episodes.

    `nt_deterministic`: the policy flies its mean; its copied Normal Tests are left out
    (`distinct_normal_tests`), so copies do not narrow the interval."""
    if not reports:
        raise ValueError("nothing to pool")
    per_evaluation = {
        "ir": [float(rep.ir) for rep in reports],
        "nt_collision": [float(rep.collision_rate_nt) for rep in reports],
    }
    if nt_deterministic:
        reports = distinct_normal_tests(reports)
    by_scene_nt: dict[int, list[dict]] = {}
    by_scene_iat: dict[int, list[dict]] = {}
    for rep in reports:
        for row in rep.per_scene_nt:
            by_scene_nt.setdefault(int(row["scene"]), []).append(row)
        for row in rep.per_scene_iat:
            by_scene_iat.setdefault(int(row["scene"]), []).append(row)

    def scene_mean(by_scene: dict[int, list[dict]], key: str) -> float:
        return float(np.mean([np.mean([float(r[key]) for r in rows]) for rows in by_scene.values()]))

    n_nt = sum(len(rows) for rows in by_scene_nt.values())
    collided = sum(bool(r["collision"]) for rows in by_scene_nt.values() for r in rows)
    lo, hi = wilson_interval(collided, n_nt)
    if not by_scene_nt or not by_scene_iat:
        raise ValueError("the evaluations hold no scene")
    ir = scene_mean(by_scene_iat, "ir")
    se = None
    if all(len(rows) > 1 for rows in by_scene_iat.values()):
        var = sum(
            float(np.var([r["ir"] for r in rows], ddof=1)) / len(rows) for rows in by_scene_iat.values()
        )
        se = math.sqrt(var) / len(by_scene_iat)
    ir_lo, ir_hi = (max(0.0, ir - Z95 * se), min(1.0, ir + Z95 * se)) if se is not None else (None, None)
    return {
        "evaluations": len(reports),
        "scenes": len(by_scene_nt),
        "episodes_per_test": n_nt,
        "episodes_iat": sum(len(rows) for rows in by_scene_iat.values()),
        "nt_collision": {"rate": scene_mean(by_scene_nt, "collision"), "lo": lo, "hi": hi, "episodes": n_nt},
        "ir": {"mean": ir, "se": se, "lo": ir_lo, "hi": ir_hi},
        # the seed-to-seed spread of one version: each evaluation's own figures, as a live test reports them
        "per_evaluation": per_evaluation,
        "iat_collision": scene_mean(by_scene_iat, "collision"),
        "nt_success": scene_mean(by_scene_nt, "success"),
        "r_nt": scene_mean(by_scene_nt, "reward"),
        "r_iat": scene_mean(by_scene_iat, "reward_mix"),
    }


def evaluate_seeds(
    runner: PolicyRunner,
    version: int,
    seeds: Sequence[int],
    gate_path: str,
    n_scenes: int = 10,
    deterministic: bool = False,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[int, EvalReport], None] | None = None,
    sim: SimConfig | None = None,
    split: str = "test",
) -> list[EvalReport] | None:
    """Both tests on the first `n_scenes` scenes of `split` (test or validation), once per seed (the seed of G's draws and of the policy's
    samples, as a live evaluation with `--seed` uses it); None if `should_stop` interrupted it."""
    from iarl.expert.gate import GateModel

    scenes = scen.subset(scen.generate(), split)[:n_scenes]
    env = NavigationEnv(cfg=sim, scenes=scenes)
    gate = GateModel(gate_path)
    reports: list[EvalReport] = []
    try:
        with one_thread():  # batch-1 inference
            for seed in seeds:
                expert = Expert(gate=gate, mode="gated", seed=int(seed))
                rep = evaluate(
                    runner,
                    version,
                    env,
                    expert,
                    scenes,
                    seed=int(seed),
                    deterministic=deterministic,
                    should_stop=should_stop,
                )
                if rep is None:
                    return None
                reports.append(rep)
                if progress is not None:
                    progress(int(seed), rep)
    finally:
        env.close()
    return reports
