"""`iarl study NAME`: the paper's comparison as real cluster runs, one (algorithm, seed) pair after another.

Each pair is an `iarl up` run (the same services, the same flow control) in `results/NAME/<algo>-s<seed>/`,
keeping `config.json`, `eval.jsonl`, `versions.jsonl`, `episodes.jsonl`, the checkpoint and the logs. A pair
that reached its budget gets `done.json` and `final_weights.npz` (float16, about 1 MB) and is skipped from then on; an
interrupted pair resumes from its checkpoint (the learner continues the version count, the evaluator appends),
so a study spans as many sittings as it needs. A larger `--total-frames` than a pair finished at extends it from its
checkpoint (the earlier budget's done.json, final weights and final test kept as `*.at<frames>.*`). Pairs run seed-major (every method of seed 0, then seed 1, ...),
so a first full table exists as early as possible. A finished pair's final weights then fly both tests once per
evaluation seed 0..K-1 (`--final-episodes`, `final_eval.json`), so the table's final figures carry intervals. One line shows pairs done, the current pair's progress and
an ETA for the whole study. `iarl report results/NAME` turns it into the paper's table and figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

from iarl.algorithms import NAMES
from iarl.config import PRESETS, SEQ_MODES
from iarl.report import PAPER_ORDER
from services.common import (
    ServiceError,
    add_config_flag,
    add_eval_policy_flag,
    add_sim_flag,
    recorded_args,
    run_service,
)

FINAL_TEST = "final_eval.json"  # a finished pair's final weights, both tests, several episodes per scene
# the same flown sampling pi_theta, where the pair's tests fly its mean: the sampled figure beside the table's
FINAL_TEST_SAMPLED = "final_eval_sampled.json"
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
    p.add_argument("--preset", choices=PRESETS, default="quick", help="default: quick")
    p.add_argument("--total-frames", type=int, help="frames per pair (default: the preset's)")
    p.add_argument("--iteration-frames", type=int, help="frames per iteration (default: the preset's)")
    p.add_argument("--actors", type=int, default=2, help="actors per pair (default: 2)")
    p.add_argument(
        "--envs",
        default="auto",
        metavar="K|auto",
        help="drones per actor, as `iarl up --envs` (default: auto, the same count for every pair)",
    )
    p.add_argument("--seq-mode", choices=SEQ_MODES, default="chunk", help="default: chunk")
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
    p.add_argument(
        "--final-episodes",
        type=int,
        default=5,
        help="a finished pair's final weights fly both tests this many times per test scene (evaluation seeds "
        f"0..K-1) into {FINAL_TEST}, so the table's final figures have error bars (default: 5; 0: none)",
    )
    add_eval_policy_flag(p, "every pair's tests")
    add_sim_flag(p)
    add_config_flag(p)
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
    for name in ("eval.jsonl", "versions.jsonl", "episodes.jsonl"):
        path = pair_dir / name
        if path.is_file() and path.stat().st_size:
            target = path.with_suffix(".orphaned.jsonl")
            path.replace(target)
            moved.append(target)
    return moved


def finished_frames(pair_dir: Path) -> int | None:
    """The frames its done.json says the pair finished at; None if it has not finished. A done.json that does
    not parse counts as finished at any budget (0 would send the pair back to training and lose its record)."""
    path = pair_dir / "done.json"
    if not path.is_file():
        return None
    try:
        return int(json.loads(path.read_text())["frames"])
    except (OSError, ValueError, TypeError, KeyError):
        return sys.maxsize


def pair_done(pair_dir: Path, total: int) -> bool:
    """The pair reached `total` frames; one that finished below it is a budget to extend."""
    frames = finished_frames(pair_dir)
    return frames is not None and frames >= total


# the run's flags that shape training: a pair continues only under the flags it was trained with
EXTEND_KEEPS = ("algo", "preset", "seq_mode", "iteration_frames", "actors", "seed", "sim", "eval_policy")
FLAGS_BEFORE_RECORDED = {
    "sim": [],
    "eval_policy": "auto",
}  # pairs trained before these flags had their defaults
# DAgger's aggregation period is the budget over its refits (iarl.config.dagger_period): a longer budget would
# change the period half-way, so a DAgger pair is not extended
NOT_EXTENDED = ("dagger",)


def extension_refusal(pair_dir: Path, total: int, run_args: dict) -> str | None:
    """Why the finished pair cannot go on to `total` frames (one line), or None: it needs its checkpoint (it
    would start from zero), a budget-independent schedule, and the flags it was trained with."""
    frames = finished_frames(pair_dir)
    if frames is None or frames >= total:
        return None
    if not (pair_dir / "checkpoints" / "latest.pt").is_file():
        return (
            f"{pair_dir.name} finished at {frames} frames and has no checkpoint to go on to {total} from "
            "(checkpoints stay out of git): extend it where it was trained, or ask for its own budget"
        )
    if run_args.get("algo") in NOT_EXTENDED:
        return (
            f"{pair_dir.name} finished at {frames} frames and cannot be extended: its aggregation period is "
            "set by the budget; run it at the new budget in a study of its own name"
        )
    try:
        recorded = json.loads((pair_dir / "config.json").read_text())["args"]
    except (OSError, ValueError, KeyError, TypeError):
        return f"{pair_dir.name} has no readable config.json to check its flags against: cannot extend it"
    recorded = FLAGS_BEFORE_RECORDED | recorded
    changed = [k for k in EXTEND_KEEPS if k in run_args and recorded.get(k) != run_args[k]]
    if changed:
        was = ", ".join(f"{k} {recorded.get(k)!r} (now {run_args[k]!r})" for k in changed)
        return f"{pair_dir.name} was trained with {was}: extend it with the same flags"
    return None


def reopen_to_extend(pair_dir: Path, total: int) -> int:
    """A pair finished below `total` goes on from its checkpoint: its final test, final weights and done.json
    are renamed `*.at<frames>.*` (done.json last: a sitting cut off between the renames still sees a finished
    pair, never one whose old final test stands for the new weights), so the record of the earlier budget stays
    beside the longer run's. Returns the frames it had finished at. Check `extension_refusal` first."""
    frames = finished_frames(pair_dir)
    assert frames is not None and frames < total
    for name in (FINAL_TEST, FINAL_TEST_SAMPLED, "final_weights.npz", "done.json"):
        path = pair_dir / name
        if path.is_file():
            stem, _, ext = name.partition(".")
            path.replace(pair_dir / f"{stem}.at{frames}.{ext}")
    return frames


def export_final_weights(pair_dir: Path, algo: str, seed: int) -> Path:
    """The checkpoint's policy and value weights as a float16 npz (no pickle), small enough to commit."""
    import numpy as np

    from iarl.algos import make_algorithm
    from iarl.algos.checkpoint import restore_checkpoint
    from iarl.config import AlgoConfig, ModelConfig

    learner = make_algorithm(algo, ModelConfig(), AlgoConfig(algo=algo), seed=seed)
    # a bad field is one CheckpointError line, not a traceback at load_state_dict
    restore_checkpoint(pair_dir / "checkpoints" / "latest.pt", learner)
    out = pair_dir / "final_weights.npz"
    np.savez_compressed(out, **{k: v.astype(np.float16) for k, v in learner.export_weights().items()})
    return out


def final_test(
    pair_dir: Path,
    algo: str,
    episodes: int,
    stop: threading.Event,
    n_scenes: int = 10,
    quiet: bool = False,
    sampled: bool = False,
) -> bool:
    """Fly the pair's final weights in both tests on the first `n_scenes` test scenes (those of its live tests)
    with evaluation seeds 0..episodes-1 and write FINAL_TEST (`iarl.evaluation.pooled_summary` and every
    evaluation); with `sampled`, sampling pi_theta whatever the pair's tests do, into FINAL_TEST_SAMPLED. False
    if interrupted."""

    from iarl.algorithms import policy_mode
    from iarl.config import ModelConfig, sim_config
    from iarl.evaluation import evaluate_seeds, pooled_summary
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.policy.model import PolicyRunner
    from iarl.report import last_version, load_weights_npz

    config_path = pair_dir / "config.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    version = last_version(pair_dir / "versions.jsonl")
    flags = config.get("args", {})  # the pair's own `iarl up` flags
    mode = "sample" if sampled else policy_mode(flags.get("eval_policy", "auto"), algo)
    name = FINAL_TEST_SAMPLED if sampled else FINAL_TEST
    seq_mode = flags.get("seq_mode", "chunk")
    runner = PolicyRunner(ModelConfig(), seq_mode, weights=load_weights_npz(pair_dir / "final_weights.npz"))
    gate = str(ensure_default_gate(log=lambda m: print(m, file=sys.stderr)))
    t0 = time.monotonic()
    # the seeds already flown for this version survive an interruption: each is written as it ends
    partial_path = pair_dir / (name + ".partial")
    key = {"version": version, "policy_mode": mode, "n_scenes": n_scenes}
    flown = _read_partial(partial_path, key)[:episodes]
    if flown and not quiet:
        print(
            f"iarl study: final test of {pair_dir.name}: seeds 1-{len(flown)} flown before", file=sys.stderr
        )

    def progress(seed: int, rep) -> None:
        flown.append(rep)
        _write_whole(partial_path, key | {"reports": [r.to_dict() for r in flown]})
        if not quiet:
            print(
                f"iarl study: final test of {pair_dir.name} ({mode}), seed {seed + 1}/{episodes}: IR {rep.ir:.3f}, "
                f"Normal-Test collisions {rep.collision_rate_nt:.0%} ({time.monotonic() - t0:.0f} s)",
                file=sys.stderr,
            )

    new = evaluate_seeds(  # on one torch thread, as every batch-1 flight
        runner,
        version,
        range(len(flown), episodes),
        gate,
        n_scenes=n_scenes,
        deterministic=mode == "mean",
        should_stop=stop.is_set,
        progress=progress,
        sim=sim_config(flags.get("sim")),
    )
    if new is None:
        return False
    reports = flown
    result = {
        "algo": algo,
        "version": version,
        "policy_mode": mode,
        "eval_seeds": list(range(episodes)),
        "wall_s": time.monotonic() - t0,
        "seq_mode": seq_mode,
        "summary": pooled_summary(reports, nt_deterministic=mode == "mean"),
        "reports": [r.to_dict() for r in reports],
    }
    # written whole or not at all: a cut-off file would count as flown and never be flown again
    _write_whole(pair_dir / name, result)
    partial_path.unlink(missing_ok=True)
    return True


def _write_whole(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _read_partial(path: Path, key: dict) -> list:
    """The evaluations (seeds 0, 1, ... in order) of an interrupted final test of the same version, policy mode
    and scenes; none if there is no such file or it is of another version (then it is flown again)."""
    from iarl.evaluation import EvalReport

    try:
        data = json.loads(path.read_text())
        if any(data.get(k) != v for k, v in key.items()):
            return []
        return [EvalReport(**r) for r in data["reports"]]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def final_test_is_current(pair_dir: Path, name: str = FINAL_TEST) -> bool:
    """The pair's final test (`name`) exists and flew its last weights version (not an earlier budget's)."""
    from iarl.report import last_version

    try:
        flown = json.loads((pair_dir / name).read_text())["version"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return flown == last_version(pair_dir / "versions.jsonl")


def _final_tested(pair_dir: Path, algo: str, args: argparse.Namespace, stop: threading.Event) -> bool:
    """The pair's final test exists or has just been flown (True), or was interrupted (False). Where its tests
    fly pi_theta's mean, the final weights are also flown sampling it: every column is tested in one mode, and
    the other mode's figure stands beside it."""
    from iarl.algorithms import policy_mode

    if args.final_episodes <= 0:
        return True
    both = [False] + ([True] if policy_mode(args.eval_policy, algo) == "mean" else [])
    todo = [s for s in both if not final_test_is_current(pair_dir, FINAL_TEST_SAMPLED if s else FINAL_TEST)]
    if not todo:
        return True
    try:
        if all(
            final_test(pair_dir, algo, args.final_episodes, stop, args.eval_scenes, args.quiet, sampled=s)
            for s in todo
        ):
            return True
    except (OSError, ValueError, KeyError) as e:  # e.g. final_weights.npz missing or unreadable
        # one pair's final test must not hold the study's training back; the next run tries it again
        print(
            f"iarl study: {pair_dir.name}'s final test failed ({e}); skipping it this time", file=sys.stderr
        )
        return True
    print(
        f"iarl study: stopped in {pair_dir.name}'s final test; run the same command to fly it",
        file=sys.stderr,
    )
    return False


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
    if args.final_episodes == 1:
        raise ServiceError("--final-episodes 1 gives no error bar: pass 0 (no final test) or at least 2")
    total = args.total_frames or preset(args.preset).total_frames
    root = Path(args.results_dir) / args.name
    root.mkdir(parents=True, exist_ok=True)
    pairs = pair_order(algos, seeds)
    study_cfg = recorded_args(args)
    (root / "study.json").write_text(
        json.dumps(study_cfg | {"pairs": [f"{a}-s{s}" for a, s in pairs]}, indent=2)
    )

    # every pair to extend is checked before any trains: not hours into the study at the second pair
    for algo, seed in pairs:
        flags = {"algo": algo, "seed": seed, "preset": args.preset, "seq_mode": args.seq_mode}
        flags |= {"actors": args.actors, "iteration_frames": args.iteration_frames}
        flags |= {"sim": args.sim, "eval_policy": args.eval_policy}
        refusal = extension_refusal(root / f"{algo}-s{seed}", total, flags)
        if refusal:
            raise ServiceError(refusal)

    started = time.monotonic()
    trained_here = {"frames": 0}  # frames trained in this sitting, for the whole study's ETA
    ran = 0
    for index, (algo, seed) in enumerate(pairs):
        if stop.is_set() or (args.max_pairs and ran >= args.max_pairs):
            break
        name = f"{algo}-s{seed}"
        pair_dir = root / name
        if pair_done(pair_dir, total):
            if not _final_tested(pair_dir, algo, args, stop):
                return 130
            continue
        if finished_frames(pair_dir) is not None:  # checked for every pair before any trained, above
            was = reopen_to_extend(pair_dir, total)
            print(f"iarl study: {name} finished at {was} frames; extending it to {total}", file=sys.stderr)
        orphans = set_aside_orphans(pair_dir)
        if orphans:
            print(
                f"iarl study: {name} has results but no checkpoint to resume from; starting it again "
                f"(old lines kept as {', '.join(p.name for p in orphans)})",
                file=sys.stderr,
            )
        done_before = sum(pair_done(root / f"{a}-s{s}", total) for a, s in pairs)
        frames_before = pair_frames(pair_dir)
        remaining_pairs = [(a, s) for a, s in pairs if not pair_done(root / f"{a}-s{s}", total)]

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
            + ["--envs", str(args.envs)]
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
            + ["--eval-policy", args.eval_policy]
            + [arg for pair in args.sim for arg in ("--sim", pair)]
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
        try:
            export_final_weights(pair_dir, algo, seed)
        except ValueError as e:  # a CheckpointError: one line naming the checkpoint and its bad field
            raise ServiceError(str(e)) from None
        (pair_dir / "done.json").write_text(
            json.dumps(
                {"algo": algo, "seed": seed, "frames": frames, "wall_s_last_sitting": time.monotonic() - t0}
            )
        )
        if not _final_tested(pair_dir, algo, args, stop):
            return 130
    done = sum(pair_done(root / f"{a}-s{s}", total) for a, s in pairs)
    print(f"iarl study {args.name}: {done}/{len(pairs)} pairs done; `iarl report {root}` writes the report")
    return 0
