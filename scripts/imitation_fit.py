"""Can one IARL update fit the intervened steps of its own batch within the KL budget? (docs/results.md)

    python scripts/imitation_fit.py results/main/iarl-s0/checkpoints/latest.pt [FRAMES]

Flies FRAMES (default 4,000) on the training scenes with the checkpoint's policy through the gated expert (as
`iarl ablate` does, collided episodes dropped), then runs the checkpoint's update on that one batch under a few
minibatch / learning-rate / epoch settings, each from the same checkpoint, and prints one JSON line per setting:
the imitation loss over the batch's intervened steps (g = 1) and the mean KL over its g = 0 steps, both on the
whole batch after chosen epochs. Run it alone: on 2 cores it slows a training run beside it several times.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np
import torch

from iarl.algos import Batch, make_algorithm
from iarl.algos.batch import rows_in_minibatches
from iarl.algos.checkpoint import load_checkpoint
from iarl.config import ExpertConfig, ModelConfig, preset
from iarl.expert.expert import Expert
from iarl.expert.gate import GateModel
from iarl.expert.gate_fit import ensure_default_gate
from iarl.policy.model import PolicyRunner
from iarl.rollout import ChunkRecorder, run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv

# (name, AlgoConfig changes against the quick preset)
SETTINGS = (
    ("quick: mb 8 seq, lr 3e-4, 10 ep", {}),
    ("mb 1 seq (~25 samples, paper ~32), lr 1e-4, 10 ep", {"minibatch": 1, "lr_policy": 1e-4}),
    ("mb 8 seq, lr 3e-4, 40 ep", {"epochs": 40}),
)
REPORT_AFTER = (1, 2, 5, 10, 20, 40)  # epochs


def collect(algo, frames: int, seed: int = 7) -> tuple[list, int, int]:
    """Whole episodes on the training scenes with algo's policy through the gated expert; collided ones dropped."""
    runner = PolicyRunner(ModelConfig(), algo.algo_cfg.seq_mode)
    runner.load_weights(algo.export_weights())
    scenes = scen.split(scen.generate())[0]
    env = NavigationEnv(scenes=scenes)
    expert = Expert(ecfg=ExpertConfig(), gate=GateModel(ensure_default_gate()), mode="gated", seed=seed)
    rng = np.random.default_rng([seed, 1])
    kept: list = []
    flown = interventions = seq = episode = 0
    while flown < frames:
        held: list = []
        recorder = ChunkRecorder("local", episode, 1, -1, held.append, seq_start=seq)
        scene = scenes[int(rng.integers(len(scenes)))]
        recorder.scenario = scene.index
        stats = run_episode(env, runner, expert.act, rng, scene, recorder=recorder)
        seq += recorder.chunks
        episode += 1
        flown += stats.steps
        interventions += stats.interventions
        if not stats.collision:
            kept.extend(held)
    env.close()
    return kept, flown, interventions


def whole_batch(algo, b, t) -> tuple[float, float]:
    """(imitation loss over g = 1 steps, mean KL over g = 0 steps) of the whole batch, no gradient."""
    with torch.no_grad():
        out = algo.losses(b, torch.arange(b.n_rows), t)
    return float(out["imitation_loss"]), float(out["kl_mb"])


def main() -> None:
    torch.set_num_threads(1)
    run_cfg = preset("quick")
    ckpt = load_checkpoint(sys.argv[1])
    frames = int(sys.argv[2]) if len(sys.argv) > 2 else 4000

    def from_checkpoint(changes: dict):
        algo = make_algorithm("iarl", ModelConfig(), dataclasses.replace(run_cfg.algo, **changes), seed=0)
        algo.load_state_dict(ckpt["state"])
        return algo

    t0 = time.monotonic()
    kept, flown, interventions = collect(from_checkpoint({}), frames)
    print(
        f"collected {flown} frames, IR {interventions / flown:.3f}, {time.monotonic() - t0:.0f} s",
        file=sys.stderr,
    )
    batch = Batch.from_chunks(kept, run_cfg.algo, run_cfg.sim.intervention_penalty)
    for name, changes in SETTINGS:
        algo = from_checkpoint(changes)
        cfg = algo.algo_cfg
        b = batch.to(algo.device)
        t = algo.prepare(b)
        start = whole_batch(algo, b, t)
        after = []
        t1 = time.monotonic()
        for epoch in range(1, cfg.epochs + 1):
            for rows in rows_in_minibatches(b.n_rows, cfg.minibatch, algo.generator):
                out = algo.losses(b, rows, t)
                algo.opt_pi.zero_grad(set_to_none=True)
                algo.opt_v.zero_grad(set_to_none=True)
                (out["policy_loss"] + out["value_loss"]).backward()
                algo.opt_pi.step()
                algo.opt_v.step()
            if epoch in REPORT_AFTER or epoch == cfg.epochs:
                after.append((epoch, *whole_batch(algo, b, t)))
        row = {"setting": name, "beta": algo.beta, "seconds": round(time.monotonic() - t1, 1)}
        print(json.dumps(row | {"start_imitation_kl": start, "after_epoch_imitation_kl": after}), flush=True)


if __name__ == "__main__":
    main()
