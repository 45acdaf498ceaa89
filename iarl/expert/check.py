"""`iarl expert check`: how good the simulated expert is, measured as the paper reports it.

1. pi_ref alone on every scene: success rate, collisions, mean episode reward and steps.
2. The imperfect driver alone, then the same driver with the gated expert (G + pi_ref) allowed to take over:
   the fraction of the driver's collisions the expert avoids (the paper's expert avoided about 95%) and the
   intervention rate.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from iarl.config import ExpertConfig, ScenarioConfig, SimConfig

FLYERS = ("reference", "driver", "driver+expert")


def _fly(args: tuple) -> dict:
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.expert.pilot import ImperfectDriver
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    flyer, index, gate_path, sim, ecfg, scfg = args
    scene = scen.generate(scfg, sim, ecfg)[index]
    env = NavigationEnv(sim, [scene], scfg, render=False)
    gate = GateModel(gate_path) if flyer == "driver+expert" else None
    expert = Expert(sim, ecfg, scfg, gate=gate, mode="gated" if gate else "never", seed=index)
    driver = ImperfectDriver(np.random.default_rng([11, index]), sim)
    env.reset(seed=index, options={"scene": scene})
    expert.reset(index)
    total, steps, interventions, info = 0.0, 0, 0, {}
    while True:
        priv = env.privileged()
        d = expert.act(priv)
        if flyer == "reference":
            action, g = d.a_ref, 1
        elif flyer == "driver":
            action, g = driver.act(priv.state, d.a_ref), 0
        else:
            g = d.g
            action = d.a_ref if g else driver.act(priv.state, d.a_ref)
        _, r, terminated, truncated, info = env.step(action)
        total += r
        steps += 1
        interventions += g if flyer != "reference" else 0
        if terminated or truncated:
            break
    env.close()
    return {
        "flyer": flyer,
        "scene": index,
        "reward": total,
        "steps": steps,
        "collision": bool(info["collision"]),
        "success": bool(info["success"]),
        "interventions": interventions,
    }


def run(
    gate_path: Path,
    n_scenes: int = 100,
    sim: SimConfig | None = None,
    ecfg: ExpertConfig | None = None,
    scfg: ScenarioConfig | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    sim, ecfg, scfg = sim or SimConfig(), ecfg or ExpertConfig(), scfg or ScenarioConfig()
    from iarl.sim import scenarios as scen

    scen.generate(scfg, sim, ecfg)  # cached before forking
    jobs = [(f, i, str(gate_path), sim, ecfg, scfg) for f in FLYERS for i in range(n_scenes)]
    results: list[dict] = []
    with mp.get_context("fork").Pool(workers or min(2, os.cpu_count() or 1)) as pool:
        for res in pool.imap_unordered(_fly, jobs):
            results.append(res)
            if progress:
                progress(len(results), len(jobs))
    by = {f: sorted((r for r in results if r["flyer"] == f), key=lambda r: r["scene"]) for f in FLYERS}
    ref, drv, mix = by["reference"], by["driver"], by["driver+expert"]
    driver_collisions = sum(r["collision"] for r in drv)
    gated_collisions = sum(r["collision"] for r in mix)
    return {
        "scenes": n_scenes,
        "reference": {
            "success_rate": float(np.mean([r["success"] for r in ref])),
            "successes": int(sum(r["success"] for r in ref)),
            "collisions": int(sum(r["collision"] for r in ref)),
            "mean_reward": float(np.mean([r["reward"] for r in ref])),
            "mean_steps": float(np.mean([r["steps"] for r in ref])),
            "failed_scenes": [r["scene"] for r in ref if not r["success"]],
        },
        "driver_alone": {
            "collisions": int(driver_collisions),
            "success_rate": float(np.mean([r["success"] for r in drv])),
        },
        "driver_with_expert": {
            "collisions": int(gated_collisions),
            "success_rate": float(np.mean([r["success"] for r in mix])),
            "intervention_rate": float(
                sum(r["interventions"] for r in mix) / max(1, sum(r["steps"] for r in mix))
            ),
            "collisions_avoided": float(1.0 - gated_collisions / driver_collisions)
            if driver_collisions
            else float("nan"),
        },
    }


def _fly_reference_through_gate(args: tuple) -> tuple[float, int, int, bool]:
    """pi_ref planned with another preferred gap, judged by the default expert's G (g = 1 flies its a_ref)."""
    import dataclasses

    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    gap, index, gate_path, sim, ecfg, scfg = args
    scene = scen.generate(scfg, sim, ecfg)[index]
    env = NavigationEnv(sim, [scene], scfg, render=False)
    judge = Expert(sim, ecfg, scfg, gate=GateModel(gate_path), mode="gated", seed=index)
    flyer = Expert(sim, dataclasses.replace(ecfg, preferred_gap=gap), scfg, mode="never", seed=index)
    env.reset(seed=index, options={"scene": scene})
    judge.reset(index)
    flyer.reset(index)
    steps = interventions = 0
    while True:
        priv = env.privileged()
        d = judge.act(priv)
        _, _r, terminated, truncated, info = env.step(d.a_ref if d.g else flyer.act(priv).a_ref)
        steps += 1
        interventions += d.g
        if terminated or truncated:
            break
    env.close()
    return gap, interventions, steps, bool(info["collision"])


def clearance_sweep(
    gate_path: Path,
    gaps: tuple[float, ...] = (0.9, 0.6, 0.4),
    scenes: list[int] | None = None,
    sim: SimConfig | None = None,
    ecfg: ExpertConfig | None = None,
    scfg: ScenarioConfig | None = None,
    workers: int | None = None,
) -> dict[float, dict]:
    """IR through G of competent pilots that keep less clearance: pi_ref planned with each `preferred_gap`.

    What it answers: how much of a learned policy's intervention rate G charges for the line it flies rather
    than for danger (docs/results.md, "What holds IR")."""
    sim, ecfg, scfg = sim or SimConfig(), ecfg or ExpertConfig(), scfg or ScenarioConfig()
    from iarl.sim import scenarios as scen

    scen.generate(scfg, sim, ecfg)  # cached before forking
    scenes = list(range(scfg.n_train, scfg.n_scenes)) if scenes is None else scenes
    jobs = [(g, i, str(gate_path), sim, ecfg, scfg) for g in gaps for i in scenes]
    workers = workers or min(2, os.cpu_count() or 1)
    if workers == 1:  # in this process: forking a process that holds other threads' locks can hang the child
        res = [_fly_reference_through_gate(job) for job in jobs]
    else:
        with mp.get_context("fork").Pool(workers) as pool:
            res = pool.map(_fly_reference_through_gate, jobs)
    out = {}
    for g in gaps:
        rows = [r for r in res if r[0] == g]
        out[g] = {
            "ir": sum(r[1] for r in rows) / max(1, sum(r[2] for r in rows)),
            "collisions": sum(r[3] for r in rows),
            "episodes": len(rows),
        }
    return out


if __name__ == "__main__":
    # python -m iarl.expert.check [train|test]: the clearance sweep on every 6th training scene or the test scenes
    import sys

    from iarl.expert.gate_fit import ensure_default_gate

    which = sys.argv[1] if len(sys.argv) > 1 else "test"
    picked = list(range(0, 90, 6)) if which == "train" else None
    for gap, row in clearance_sweep(ensure_default_gate(), scenes=picked).items():
        print(f"preferred gap {gap} m: IR {row['ir']:.4f}, collisions {row['collisions']}/{row['episodes']}")
