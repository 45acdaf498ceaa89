"""`iarl ablate`: one algorithm trained in a single process, for before/after comparisons of a change.

The same pieces as the cluster (NavigationEnv, the gated Expert, PolicyRunner, ChunkRecorder, Batch and the
algorithm's update), without Zenoh: collect an iteration of whole episodes with the current weights (policy
lag 0), update, repeat. IARL drops collided episodes as the actor does. What it is for: judging a change to
the algorithm on *training* statistics (the intervention rate of the frames flown, collisions while
training, sigma, KL), at a fraction of a cluster run's cost, so nothing is tuned on the test scenes. It is
not the system under study: `iarl up` and `iarl study` are (docs/architecture.md, "Studies").

Each iteration writes one JSON line: frames, the behaviour IR of every frame flown (collided episodes
included), the intervention fraction of the trained frames, episodes and collisions, and the update's stats.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from iarl.config import PRESETS, AlgoConfig, config_overrides, preset


def algo_overrides(pairs: list[str], cfg_class: type = AlgoConfig, flag: str = "--set") -> dict:
    """`--set alpha=10 --set loss_mean=per_term` -> {"alpha": 10, "loss_mean": "per_term"}, checked against
    the config's fields (AlgoConfig, or ExpertConfig for --expert) so a typo is one clear error, not a
    silent no-op."""
    try:
        return config_overrides(pairs, cfg_class, flag)
    except ValueError as e:
        raise SystemExit(f"iarl ablate: {e}") from None


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl ablate", description=__doc__)
    p.add_argument("--algo", default="iarl", help="algorithm (default: iarl)")
    p.add_argument("--preset", choices=PRESETS, default="quick", help="default: quick")
    p.add_argument("--total-frames", type=int, default=60_000, help="default: 60,000")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="AlgoConfig override")
    p.add_argument(
        "--expert", action="append", default=[], metavar="FIELD=VALUE", help="ExpertConfig override"
    )
    p.add_argument(
        "--sim",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="SimConfig override (the env and the reward: intervention_penalty is b in r_mix = r - b g)",
    )
    p.add_argument("--gate", help="gate model file (default: the cached default G)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    p.add_argument("--out", help="JSON-lines file, one line per iteration")
    p.add_argument(
        "--checkpoint",
        help="also write the weights here after every iteration (a learner checkpoint, for `iarl eval`)",
    )
    p.add_argument(
        "--summarize",
        nargs="+",
        metavar="FILE",
        help="instead of training: a table of earlier runs' lines, per window of --window frames",
    )
    p.add_argument(
        "--window", type=int, default=10_000, help="frames per row of --summarize (default: 10,000)"
    )
    return p


def summarize(paths: list[str], window: int) -> str:
    """Markdown table: per window of frames trained, each run's behaviour IR (frame-weighted), collisions
    per episode while training, its sigma and beta at the window's end, and the mean imitation loss of the
    incoming take-overs (before the update that trains on them; "-" in runs that did not record it)."""
    runs = {
        Path(p).stem: [json.loads(line) for line in Path(p).read_text().splitlines() if line] for p in paths
    }
    last = max((r[-1]["frames"] for r in runs.values() if r), default=0)
    head = (
        "| frames trained | "
        + " | ".join(f"{n}: IR, collisions, sigma, beta, imitation in" for n in runs)
        + " |"
    )
    lines = [head, "|---|" + "---|" * len(runs)]
    for lo in range(0, int(last), window):
        cells = []
        for rows in runs.values():
            sel = [r for r in rows if lo < r["frames"] <= lo + window]
            if not sel:
                cells.append("")
                continue
            ir = sum(r["behaviour_ir"] * r["flown"] for r in sel) / max(1, sum(r["flown"] for r in sel))
            coll = sum(r["collisions"] for r in sel) / max(1, sum(r["episodes"] for r in sel))
            incoming = [r["imitation_loss_incoming"] for r in sel if r.get("imitation_loss_incoming")]
            imit = f"{sum(incoming) / len(incoming):.2f}" if incoming else "-"
            sigma, beta = sel[-1].get("sigma", 0), sel[-1].get("beta", 0)
            cells.append(f"{ir:.3f}, {coll:.0%}, {sigma:.2f}, {beta:g}, {imit}")
        lines.append(f"| {lo:,}-{lo + window:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.summarize:
        print(summarize(args.summarize, args.window))
        return 0
    if not args.out:
        raise SystemExit("iarl ablate: --out FILE is needed to train (or --summarize FILE... to read runs)")
    import torch

    from iarl.algorithms import spec
    from iarl.algos import Batch, make_algorithm
    from iarl.algos.checkpoint import save_checkpoint
    from iarl.config import ModelConfig
    from iarl.expert.expert import Expert
    from iarl.expert.gate import GateModel
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.policy.model import PolicyRunner
    from iarl.rollout import ChunkRecorder, run_episode
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv

    torch.set_num_threads(args.threads)
    run_cfg = preset(args.preset)
    algo_cfg = dataclasses.replace(run_cfg.algo, algo=args.algo, **algo_overrides(args.set))
    entry = spec(args.algo)
    algo = make_algorithm(args.algo, ModelConfig(), algo_cfg, seed=args.seed)
    runner = PolicyRunner(ModelConfig(), algo_cfg.seq_mode)
    runner.load_weights(algo.export_weights())
    scenes = scen.split(scen.generate())[0]
    from iarl.config import ExpertConfig, SimConfig

    sim_cfg = dataclasses.replace(run_cfg.sim, **algo_overrides(args.sim, SimConfig, "--sim"))
    env = NavigationEnv(cfg=sim_cfg, scenes=scenes)

    ecfg = dataclasses.replace(ExpertConfig(), **algo_overrides(args.expert, ExpertConfig, "--expert"))
    gate = GateModel(args.gate or ensure_default_gate(log=lambda m: print(m, file=sys.stderr)))
    expert = Expert(ecfg=ecfg, gate=gate, mode=entry.expert_mode or "never", seed=args.seed)
    rng = np.random.default_rng([args.seed, 1])
    drop_collided = entry.drops_collided and algo_cfg.drop_collided_iarl_episodes
    uses_expert = entry.expert_mode not in (None, "never")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("")
    frames, version, episode, seq, t_start = 0, 0, 0, 0, time.monotonic()
    while frames < args.total_frames:
        kept: list = []
        flown = interventions = episodes = collisions = successes = 0
        t0 = time.monotonic()
        while flown < algo_cfg.iteration_frames:
            held: list = []
            recorder = ChunkRecorder("local", episode, version, -1, held.append, seq_start=seq)
            scene = scenes[int(rng.integers(len(scenes)))]
            recorder.scenario = scene.index
            stats = run_episode(
                env,
                runner,
                expert.act if uses_expert else None,
                rng,
                scene,
                recorder=recorder,
                action_repeat=algo_cfg.action_repeat,
            )
            seq += recorder.chunks
            episode += 1
            episodes += 1
            flown += stats.steps
            interventions += stats.interventions
            collisions += stats.collision
            successes += stats.success
            if not (drop_collided and stats.collision):
                kept.extend(held)
        collect_s = time.monotonic() - t0
        batch = Batch.from_chunks(kept, algo_cfg, sim_cfg.intervention_penalty)
        stats = algo.update(batch) if kept else {"trained": 0.0}
        if stats.get("trained", True):
            version += 1
            runner.load_weights(algo.export_weights())
        frames += sum(len(c.reward) for c in kept)
        row = {k: float(v) for k, v in stats.items() if isinstance(v, int | float)} | {
            "version": version,
            "frames": frames,
            "flown": flown,
            "behaviour_ir": interventions / max(1, flown),
            "episodes": episodes,
            "collisions": collisions,
            "successes": successes,
            "collect_s": collect_s,
        }
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if args.checkpoint:
            save_checkpoint(args.checkpoint, algo, {"version": version, "frames": frames})
        elapsed = time.monotonic() - t_start
        rate = frames / elapsed if elapsed > 0 else 0.0
        eta = (args.total_frames - frames) / rate if rate > 0 else float("nan")
        print(
            f"iarl ablate: v{version} {frames}/{args.total_frames} frames, IR {row['behaviour_ir']:.3f}, "
            f"collisions {collisions}/{episodes}, sigma {row.get('sigma', 0):.3f}, {rate:.0f} frames/s, "
            f"ETA {eta / 60:.0f} min",
            file=sys.stderr,
            flush=True,
        )
    env.close()
    return 0
