"""Collecting G's data and fitting it: an imperfect driver flies with the simulated pilot in the loop
(`iarl.expert.pilot`), G's features are recorded with the pilot's labels, and XGBoost (`binary:logistic`) is
trained on them and saved in its own JSON format. The default gate is cached under a key of every config that
shapes its data.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iarl.config import ExpertConfig, ScenarioConfig, SimConfig, cache_dir
from iarl.expert.gate import gate_features
from iarl.expert.pilot import ImperfectDriver
from iarl.sim import scenarios as scen


@dataclass
class GateData:
    x: np.ndarray  # (N, n_features)
    y: np.ndarray  # (N,) 0/1 labels
    episode: np.ndarray  # (N,) episode id, to split held-out data by episode


def _worker_signals() -> None:
    """Pool initializer: a worker forked from a service inherits its Python SIGTERM handler, which only sets
    a stop flag; then Pool.terminate() (leaving the pool early, once enough frames are in) could never end
    the worker and the collection hung. Workers die on SIGTERM and leave Ctrl-C to the parent."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _collect_episodes(args: tuple) -> tuple[list, list, list]:
    from iarl.expert.expert import Expert  # local: the worker builds its own world

    worker, episodes, sim, ecfg, scfg = args
    from iarl.sim.env import NavigationEnv

    scenes = scen.split(scen.generate(scfg, sim, ecfg), scfg)[0]
    env = NavigationEnv(sim, scenes, scfg, render=False)
    expert = Expert(sim, ecfg, scfg, gate=None, mode="rule")
    onset_only = ecfg.gate_labels == "onset"
    xs, ys, eps = [], [], []
    for episode, frames in episodes:
        rng = np.random.default_rng([7, episode])
        driver = ImperfectDriver(rng, sim)
        scene = scenes[episode % len(scenes)]
        env.reset(seed=episode, options={"scene": scene})
        expert.reset(scene.index)
        was_in_control = False
        for _ in range(frames):
            priv = env.privileged()
            decision = expert.act(priv)
            if not (onset_only and was_in_control):
                xs.append(gate_features(priv.state, expert.geometry, ecfg.n_nearest))
                ys.append(decision.g)
                eps.append(episode)
            was_in_control = bool(decision.g)
            action = decision.a_ref if decision.g else driver.act(priv.state, decision.a_ref)
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    env.close()
    return xs, ys, eps


def collect(
    frames: int,
    sim: SimConfig | None = None,
    ecfg: ExpertConfig | None = None,
    scfg: ScenarioConfig | None = None,
    workers: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> GateData:
    """Fly the imperfect driver with the safety pilot in the loop over the training scenes; deterministic.

    With `gate_labels = "onset"` a row is a frame the drone flew itself, labelled 1 where the pilot seized
    control at it; the frames of the pilot's holds are flown but not recorded (`frames` counts rows)."""
    sim, ecfg, scfg = sim or SimConfig(), ecfg or ExpertConfig(), scfg or ScenarioConfig()
    workers = workers or min(2, os.cpu_count() or 1)
    per_episode = 300  # frames from each episode at most, so many scenes contribute
    plan = [(e, per_episode) for e in range(math.ceil(frames / per_episode) * 2)]
    scen.generate(scfg, sim, ecfg)  # once here, so forked workers inherit the cached scenes
    chunks = [plan[i : i + 4] for i in range(0, len(plan), 4)]
    xs: list = []
    ys: list = []
    eps: list = []
    jobs = [(w, c, sim, ecfg, scfg) for w, c in enumerate(chunks)]
    with contextlib.ExitStack() as stack:
        if (
            workers == 1
        ):  # in this process: forking a process that holds other threads' locks can hang the child
            results = (_collect_episodes(job) for job in jobs)
        else:
            pool = stack.enter_context(mp.get_context("fork").Pool(workers, initializer=_worker_signals))
            # imap keeps results in episode order, so the data set is the same for any worker count
            results = pool.imap(_collect_episodes, jobs)
        for bx, by, be in results:
            xs += bx
            ys += by
            eps += be
            if progress:
                progress(min(len(ys), frames))
            if len(ys) >= frames:
                break
    return GateData(
        np.array(xs[:frames], np.float32), np.array(ys[:frames], np.float32), np.array(eps[:frames])
    )


def _auc(y: np.ndarray, p: np.ndarray) -> float:
    from scipy.stats import rankdata

    pos = y > 0.5
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(p)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def fit(data: GateData, out: Path, rounds: int = 300, seed: int = 0) -> dict:
    """Train G on all but the last 20% of episodes; report held-out log-loss and AUC; save as JSON."""
    import xgboost as xgb

    cut = np.quantile(np.unique(data.episode), 0.8)
    train, held = data.episode <= cut, data.episode > cut
    dtrain = xgb.DMatrix(data.x[train], label=data.y[train])
    dheld = xgb.DMatrix(data.x[held], label=data.y[held])
    params = {
        "objective": "binary:logistic",  # cross-entropy, as the paper's GBDT
        "eval_metric": ["logloss", "auc"],
        "max_depth": 6,
        "eta": 0.1,
        "subsample": 0.8,
        "min_child_weight": 2,
        "nthread": min(2, os.cpu_count() or 1),
        "seed": seed,
    }
    booster = xgb.train(
        params, dtrain, rounds, evals=[(dheld, "held")], early_stopping_rounds=30, verbose_eval=False
    )
    p = booster.predict(dheld, iteration_range=(0, booster.best_iteration + 1))
    y = data.y[held]
    eps = 1e-7
    logloss = float(-np.mean(y * np.log(p + eps) + (1 - y) * np.log(1 - p + eps)))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.json")
    booster[: booster.best_iteration + 1].save_model(str(tmp))  # the model the metrics above describe
    os.replace(tmp, out)
    return {
        "frames": int(len(data.y)),
        "train_frames": int(train.sum()),
        "heldout_frames": int(held.sum()),
        "positive_rate": float(data.y.mean()),
        "heldout_logloss": logloss,
        "heldout_auc": _auc(y, p),
        "rounds": int(booster.best_iteration + 1),
        "path": str(out),
    }


GATE_VERSION = 2  # bump when collection or fitting changes: a cached gate of another version is not used


def default_gate_path() -> Path:
    """The cached default gate, keyed by every config that shapes its data (the pilot, the expert's planner
    that the imperfect driver half-follows, the drone, the scenes), so a changed config never reuses a
    gate fitted for another."""
    import hashlib

    key = repr((SimConfig(), ExpertConfig(), ScenarioConfig(), GATE_VERSION))
    return cache_dir() / f"gate-{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"


def ensure_default_gate(frames: int | None = None, log: Callable[[str], None] = print) -> Path:
    """The default gate model, fitted on first use (about a minute on 2 cores) and cached."""
    path = default_gate_path()
    if path.is_file():
        return path
    frames = frames or ExpertConfig().gate_frames
    log(f"iarl: no gate model at {path}; fitting one on {frames} frames (once, then cached)")
    stats = fit(collect(frames), path)
    log(
        f"iarl: gate model saved: held-out log-loss {stats['heldout_logloss']:.3f}, AUC {stats['heldout_auc']:.3f}"
    )
    return path
