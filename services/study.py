"""`iarl study NAME`: the paper's comparison as real cluster runs, one (algorithm, seed) pair after another.

Each pair is an `iarl up` run (the same services, the same flow control) in `results/NAME/<algo>-s<seed>/`,
keeping `config.json`, `eval.jsonl`, `versions.jsonl`, the checkpoint and the logs. A pair that reached its
budget gets `done.json` and `final_weights.npz` (float16, about 1 MB) and is skipped from then on; an
interrupted pair resumes from its checkpoint (the learner continues the version count, the evaluator appends),
so a study spans as many sittings as it needs. Pairs run seed-major (every method of seed 0, then seed 1, ...),
so a first full table exists as early as possible. One line shows pairs done, the current pair's progress and
an ETA for the whole study. `iarl report results/NAME` turns it into the paper's table and figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

from iarl.algorithms import NAMES
from iarl.report import PAPER_ORDER
from services.common import ServiceError, recorded_args, run_service

# the paper's columns by default; methods that are not the paper's (iarl-replay) run when named
ALGOS = tuple(sorted(NAMES, key=lambda n: PAPER_ORDER.index(n) if n in PAPER_ORDER else len(PAPER_ORDER)))


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl study", description=__doc__)
    p.add_argument("name", help="study name: results go to <results-dir>/<name>/")
    p.add_argument(
        "--algos",
        default=",".join(PAPER_ORDER),
        help=f"comma-separated, of {','.join(ALGOS)} (default: the paper's {','.join(PAPER_ORDER)})",
    )
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default: 0,1,2)")
    p.add_argument("--preset", choices=("smoke", "quick", "paper"), default="quick", help="default: quick")
    p.add_argument("--total-frames", type=int, help="frames per pair (default: the preset's)")
    p.add_argument("--iteration-frames", type=int, help="frames per iteration (default: the preset's)")
    p.add_argument("--actors", type=int, default=2, help="actors per pair (default: 2)")
    p.add_argument("--seq-mode", choices=("chunk", "window"), default="chunk", help="default: chunk")
    p.add_argument("--results-dir", default="results", help="parent of the study folder (default: results)")
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default: 7447)")
    p.add_argument("--eval-scenes", type=int, default=10, help="test scenes per evaluation (default: 10)")
    p.add_argument(
        "--eval-every", type=int, help="evaluate every k-th version (default: every 10,000 frames)"
    )
    p.add_argument(
        "--eval-nice",
        type=int,
        default=0,
        help="the evaluator's niceness (default: 0). A study needs every 10,000-frame test, and the evaluator is "
        "one thread: at an equal share it keeps both cores busy while training runs, where at +10 it would "
        "skip tests or leave a backlog for one core at the end",
    )
    p.add_argument("--max-pairs", type=int, default=0, help="stop after this many pairs (0 = all)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    return p


def pair_order(algos: list[str], seeds: list[int]) -> list[tuple[str, int]]:
    """Seed-major: every method once before any method twice."""
    return [(a, s) for s in seeds for a in algos]


def pair_frames(pair_dir: Path) -> int:
    """Frames trained so far by a pair (the learner's versions.jsonl), 0 if it never trained."""
    path = pair_dir / "versions.jsonl"
    frames = 0
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                frames = max(frames, int(json.loads(line)["frames"]))
            except (ValueError, KeyError, TypeError):
                continue
    return frames


def set_aside_orphans(pair_dir: Path) -> list[Path]:
    """A pair with results but no checkpoint (a fresh clone: checkpoints stay out of git unless committed by
    hand) cannot resume; its lines would mix with a fresh learner's. Rename them `*.orphaned.jsonl` so the
    pair starts again cleanly and the old lines stay readable (the report reads only `eval.jsonl`)."""
    if (pair_dir / "checkpoints" / "latest.pt").is_file():
        return []
    moved = []
    for name in ("eval.jsonl", "versions.jsonl"):
        path = pair_dir / name
        if path.is_file() and path.stat().st_size:
            target = path.with_suffix(".orphaned.jsonl")
            path.replace(target)
            moved.append(target)
    return moved


def export_final_weights(pair_dir: Path, algo: str, seed: int) -> Path:
    """The checkpoint's policy and value weights as a float16 npz (no pickle), small enough to commit."""
    import numpy as np

    from iarl.algos import load_checkpoint, make_algorithm
    from iarl.config import AlgoConfig, ModelConfig

    ckpt = load_checkpoint(pair_dir / "checkpoints" / "latest.pt")
    learner = make_algorithm(algo, ModelConfig(), AlgoConfig(algo=algo), seed=seed)
    learner.load_state_dict(ckpt["state"])
    out = pair_dir / "final_weights.npz"
    np.savez_compressed(out, **{k: v.astype(np.float16) for k, v in learner.export_weights().items()})
    return out


def main(args: argparse.Namespace) -> int:
    return run_service("study", lambda stop: _study(args, stop))


def _study(args: argparse.Namespace, stop: threading.Event) -> int:
    from iarl.config import preset
    from services import up

    algos, seeds = _csv(args.algos), [int(s) for s in _csv(args.seeds)]
    bad = [a for a in algos if a not in ALGOS]
    if bad or not algos:
        raise ServiceError(
            f"unknown algorithm(s) {', '.join(bad) or '(none)'}: choose from {', '.join(ALGOS)}"
        )
    if not seeds:
        raise ServiceError("--seeds names no seed: pass e.g. --seeds 0,1")
    total = args.total_frames or preset(args.preset).total_frames
    root = Path(args.results_dir) / args.name
    root.mkdir(parents=True, exist_ok=True)
    pairs = pair_order(algos, seeds)
    study_cfg = recorded_args(args)
    (root / "study.json").write_text(
        json.dumps(study_cfg | {"pairs": [f"{a}-s{s}" for a, s in pairs]}, indent=2)
    )

    started = time.monotonic()
    trained_here = {"frames": 0}  # frames trained in this sitting, for the whole study's ETA
    ran = 0
    for index, (algo, seed) in enumerate(pairs):
        if stop.is_set() or (args.max_pairs and ran >= args.max_pairs):
            break
        name = f"{algo}-s{seed}"
        pair_dir = root / name
        if (pair_dir / "done.json").is_file():
            continue
        orphans = set_aside_orphans(pair_dir)
        if orphans:
            print(
                f"iarl study: {name} has results but no checkpoint to resume from; starting it again "
                f"(old lines kept as {', '.join(p.name for p in orphans)})",
                file=sys.stderr,
            )
        done_before = sum((root / f"{a}-s{s}" / "done.json").is_file() for a, s in pairs)
        frames_before = pair_frames(pair_dir)
        remaining_pairs = [(a, s) for a, s in pairs if not (root / f"{a}-s{s}" / "done.json").is_file()]

        def prefix(
            frames: int,
            _rate: float,
            name=name,
            done_before=done_before,
            remaining=remaining_pairs,
            fb=frames_before,
        ) -> str:
            elapsed = time.monotonic() - started
            here = trained_here["frames"] + max(0, frames - fb)
            left = len(remaining) * total - sum(pair_frames(root / f"{a}-s{s}") for a, s in remaining)
            rate = here / elapsed if elapsed > 0 and here > 0 else 0.0
            eta = f"{left / rate / 3600:.1f} h" if rate > 0 else "?"
            return f"study {args.name}: {done_before}/{len(pairs)} pairs done, {name} | study ETA {eta}"

        up_args = up.build_parser().parse_args(
            ["--preset", args.preset, "--algo", algo, "--seed", str(seed), "--actors", str(args.actors)]
            + [
                "--seq-mode",
                args.seq_mode,
                "--total-frames",
                str(total),
                "--eval-scenes",
                str(args.eval_scenes),
                "--eval-nice",
                str(args.eval_nice),
            ]
            + ["--run", name, "--runs-dir", str(root), "--port", str(args.port)]
            + (["--eval-every", str(args.eval_every)] if args.eval_every else [])
            + (["--iteration-frames", str(args.iteration_frames)] if args.iteration_frames else [])
            + (["--quiet"] if args.quiet else [])
        )
        up_args.status_prefix = prefix
        print(
            f"iarl study {args.name}: pair {index + 1}/{len(pairs)} {name}"
            + (f", resuming at {frames_before} frames" if frames_before else ""),
            file=sys.stderr,
        )
        t0 = time.monotonic()
        rc = up._up(up_args, stop)
        ran += 1
        frames = pair_frames(pair_dir)
        trained_here["frames"] += max(0, frames - frames_before)
        if rc != 0 or frames < total:
            if stop.is_set():
                print(
                    f"iarl study: stopped in {name} at {frames} frames; run the same command to resume",
                    file=sys.stderr,
                )
                return 130
            raise ServiceError(
                f"pair {name} ended at {frames} of {total} frames (exit {rc}); see {pair_dir}/logs"
            )
        export_final_weights(pair_dir, algo, seed)
        (pair_dir / "done.json").write_text(
            json.dumps(
                {"algo": algo, "seed": seed, "frames": frames, "wall_s_last_sitting": time.monotonic() - t0}
            )
        )
    done = sum((root / f"{a}-s{s}" / "done.json").is_file() for a, s in pairs)
    print(f"iarl study {args.name}: {done}/{len(pairs)} pairs done; `iarl report {root}` writes the report")
    return 0
