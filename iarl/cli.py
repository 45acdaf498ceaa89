"""`iarl`: one command, one verb per service or tool (docs/architecture.md, "Roles").

Verbs are registered with the function that builds their parser and the function that runs them; modules
are imported lazily so `iarl --help` and each service start fast.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from iarl.cli_checks import POST_PARSE_CHECKS, check_flag_values


class UserError(Exception):
    """A mistake the user can fix: printed as one line, exit code 2."""


def _print_json_or(args: argparse.Namespace, result: dict, text: Callable[[dict], str]) -> None:
    if getattr(args, "json", False):
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        print(text(result))


# --- tools -----------------------------------------------------------------------------------------------
def _scenarios(args: argparse.Namespace) -> int:
    from iarl.config import ExpertConfig, ScenarioConfig, SimConfig
    from iarl.sim import scenarios as scen

    scfg, sim, ecfg = ScenarioConfig(), SimConfig(), ExpertConfig()
    scenes = scen.generate(scfg, sim, ecfg)
    train, test = scen.split(scenes, scfg)
    validation = scen.subset(scenes, "validation", scfg)
    valid = [scen.has_path(scen.occupancy(s.geometry(scfg, sim), sim, ecfg), sim, ecfg) for s in scenes]
    result = {
        "scenes": len(scenes),
        "train": len(train),
        "validation": len(validation),
        "test": len(test),
        "valid_paths": int(sum(valid)),
        "attempts": scenes[-1].seed + 1,
        "dropped": scenes[-1].seed + 1 - len(scenes),
        "content_hash": scen.content_hash(scenes),
        "obstacles_mean": sum(len(s.obstacles) for s in scenes) / len(scenes),
        "validation_indices": [s.index for s in validation],
        "test_indices": [s.index for s in test],
    }
    if args.full:
        result["scenario_list"] = [s.to_dict() for s in scenes]
    _print_json_or(
        args,
        result,
        lambda r: (
            f"{r['scenes']} scenes ({r['train']} train, {r['validation']} validation, {r['test']} test), {r['valid_paths']} with a valid path, "
            f"{r['dropped']} dropped of {r['attempts']} attempts, {r['obstacles_mean']:.1f} obstacles on average\n"
            f"content hash {r['content_hash']}"
        ),
    )
    return 0


def _gate_fit(args: argparse.Namespace) -> int:
    from iarl.config import ExpertConfig
    from iarl.expert import gate_fit as gate
    from iarl.progress import Progress

    ecfg = ExpertConfig(gate_labels=args.labels)
    if args.labels != ExpertConfig().gate_labels and not args.out:
        raise UserError(f"--labels {args.labels} is not the default G: pass --out FILE for it")
    out = Path(args.out) if args.out else gate.default_gate_path()
    bar = Progress(args.frames, "gate data", unit="frames", quiet=args.json)
    data = gate.collect(args.frames, ecfg=ecfg, progress=bar.update)
    bar.close()
    stats = gate.fit(data, out)
    _print_json_or(
        args,
        stats,
        lambda r: (
            f"G fitted on {r['train_frames']} frames ({r['positive_rate']:.1%} intervened), held-out "
            f"{r['heldout_frames']} frames: log-loss {r['heldout_logloss']:.4f}, AUC {r['heldout_auc']:.4f}\nsaved {r['path']}"
        ),
    )
    return 0


def _resolve_gate(path: str | None, quiet: bool = False) -> Path:
    from iarl.expert import gate_fit as gate

    if path:
        p = Path(path)
        if not p.is_file():
            raise UserError(
                f"gate model {p} not found: create it with `iarl gate fit --out {p}` or omit --gate for the default"
            )
        return p
    return gate.ensure_default_gate(log=(lambda _m: None) if quiet else (lambda m: print(m, file=sys.stderr)))


def _expert_check(args: argparse.Namespace) -> int:
    from iarl.expert import check
    from iarl.progress import Progress

    gate_path = _resolve_gate(args.gate, args.json)
    bar = Progress(3 * args.scenes, "expert check", unit="episodes", quiet=args.json)
    result = check.run(gate_path, n_scenes=args.scenes, progress=lambda done, _total: bar.update(done))
    bar.close()

    def text(r: dict) -> str:
        ref, drv, mix = r["reference"], r["driver_alone"], r["driver_with_expert"]
        return (
            f"reference policy alone: {ref['successes']}/{r['scenes']} reached the goal, {ref['collisions']} collisions, "
            f"mean reward {ref['mean_reward']:.1f}, mean steps {ref['mean_steps']:.1f}\n"
            f"imperfect driver alone: {drv['collisions']} collisions; with the gated expert: {mix['collisions']} collisions "
            f"({mix['collisions_avoided']:.1%} avoided), intervention rate {mix['intervention_rate']:.1%}"
        )

    _print_json_or(args, result, text)
    return 0


def _finetune(args: argparse.Namespace) -> int:
    from iarl.config import sim_config
    from iarl.dataset import DatasetError
    from iarl.finetune import FinetuneError, finetune

    try:
        sim = sim_config(args.sim)
    except ValueError as e:
        raise UserError(str(e)) from None
    if args.start is not None and not Path(args.start).is_file():
        raise UserError(
            f"{args.start} not found: pass a checkpoint (.pt) or a study pair's final_weights.npz"
        )

    def progress(epoch: int, losses: dict) -> None:
        if not args.json:
            print(
                f"epoch {epoch}/{args.epochs}: label loss {losses['label_loss']:.4f}, "
                f"value loss {losses['value_loss']:.4f}",
                file=sys.stderr,
            )

    try:
        result = finetune(
            [Path(d) for d in args.data],
            Path(args.out),
            Path(args.start) if args.start else None,
            epochs=args.epochs,
            holdout=args.holdout,
            labels=args.labels,
            seed=args.seed,
            sim=sim,
            progress=progress,
        )
    except (DatasetError, FinetuneError, ValueError) as e:
        raise UserError(str(e)) from None

    def text(r: dict) -> str:
        b, a = r["held_out_before"], r["held_out_after"]
        return (
            f"fine-tuned on {r['fit_steps']} steps of {r['episodes']} episodes, {r['held_out_steps']} held out: "
            f"label error {b['label_mse']:.4f} -> {a['label_mse']:.4f}, value error {b['value_mse']:.1f} -> "
            f"{a['value_mse']:.1f}; start-up policy in {r['out']} (`iarl learner --init-from {r['out']}`)"
        )

    _print_json_or(args, result, text)
    return 0


def _report(args: argparse.Namespace) -> int:
    from iarl.report import write_report

    root = Path(args.study)
    if not root.is_dir():
        print(
            f"iarl report: error: no study folder {root}: pass results/NAME of an `iarl study` run",
            file=sys.stderr,
        )
        return 2
    out = Path(args.out) if args.out else Path("docs/results") / root.name
    try:
        write_report(
            root,
            out,
            args.gate,
            trajectories=not args.no_trajectories,
            log=lambda m: print(m, file=sys.stderr),
        )
    except FileNotFoundError as e:
        print(f"iarl report: error: {e}", file=sys.stderr)
        return 2
    print(f"report written to {out / 'report.md'}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    if args.what == "sim":
        from iarl.bench import sim

        gate_path = _resolve_gate(args.gate, args.json)
        result = sim.run(args.seconds, str(gate_path))
        text = lambda r: (  # noqa: E731
            f"env {r['env_steps_per_s']:.0f} steps/s ({r['realtime_factor']:.0f}x real time) vs bare PyBullet "
            f"{r['bound_steps_per_s']:.0f} steps/s: ratio {r['ratio_to_bound']:.2f}; expert "
            f"{r['expert_ms_per_decision_median']:.2f} ms/decision (p95 {r['expert_ms_per_decision_p95']:.2f})"
        )
    elif args.what == "learner":
        from iarl.bench import learner

        result = learner.run(args.mode, device=args.device)
        text = lambda r: json.dumps(r, indent=2)  # noqa: E731
    elif args.what == "transport":
        from iarl.bench import transport

        result = transport.run(args.seconds)
        text = lambda r: json.dumps(r, indent=2)  # noqa: E731
    elif args.what == "priority":
        from iarl.bench import priority

        result = priority.run(max(args.seconds, 3.0))
        text = lambda r: (  # noqa: E731
            "share of one core left to a loop lowered by +10 against one as is: "
            + ", ".join(f"{k} {v:.3f}" for k, v in r["share_of_lowered_loop"].items())
            + f" (the kernel's weights give {r['expected_share_at_nice_10']:.3f}; autogroups {r['autogroups']})"
        )
    elif args.what == "contention":
        from iarl.bench import contention

        if args.frames is not None and args.frames < 25:
            raise SystemExit("iarl bench: --frames must be at least 25 (one chunk)")
        result = contention.run(rounds=max(1, args.rounds), preset_name=args.preset, frames=args.frames)
        text = lambda r: (  # noqa: E731
            f"update samples/s (median of {r['rounds']} rounds; worst against alone): "
            + ", ".join(
                f"{k} {v:.0f} ({r['worst_against_alone'][k]:.2f})"
                for k, v in r["median_samples_per_s"].items()
            )
        )
    elif args.what == "console":
        from iarl.bench import console

        result = console.run(args)
        text = lambda r: (  # noqa: E731
            f"telemetry {r['without_slow_client']['telemetry_published_per_s']:.1f} msgs/s published, "
            f"{r['without_slow_client']['fast_client_frames_per_s']:.1f} frames/s at a WebSocket; actor step "
            f"to WebSocket median {r['step_to_ws_latency_ms_median']:.1f} ms, p99 "
            f"{r['step_to_ws_latency_ms_p99']:.1f} ms; a slow client got "
            f"{r['with_slow_client']['slow_client_frames_per_s']:.1f} frames/s "
            f"({r['with_slow_client']['slow_client_missed_fraction']:.0%} dropped), actor step rate with it / "
            f"without {r['actor_rate_ratio']:.2f} (with a second fast client instead: "
            f"{r['actor_rate_ratio_second_fast_client']:.2f})"
        )
    elif args.what == "collection":
        from iarl.bench import collection

        result = collection.run(
            [int(k) for k in args.envs.split(",")], steps=max(50, int(args.seconds * 100))
        )

        def text(r: dict) -> str:
            lines = []
            for s in r["settings"]:
                parts = ", ".join(f"{k} {v:.3f}" for k, v in s["per_frame_ms"].items())
                lines.append(
                    f"K={s['envs']}: {s['total_ms']:.2f} ms per frame ({parts}); bound "
                    f"{s['frames_per_s_per_core_bound']:.0f} frames/s per core, {s['speedup_vs_first']:.2f}x K={r['settings'][0]['envs']}"
                )
            return "\n".join(lines)
    else:
        from iarl.bench import cluster

        try:
            result = cluster.run(args)
        except cluster.BenchError as e:
            print(f"iarl bench cluster: {e}", file=sys.stderr)
            return 2
        text = lambda r: json.dumps(r, indent=2)  # noqa: E731
    _print_json_or(args, result, text)
    return 0


# --- services: each module exposes build_parser(parser) and main(args) --------------------------------------
SERVICES = {
    "router": ("services.router.main", "a Zenoh router, for machines without the official router image"),
    "learner": ("services.learner.main", "the learner: ingest chunks, update, checkpoint, broadcast weights"),
    "actor": (
        "services.actor.main",
        "an actor: fly a drone with the current policy, its expert may take over",
    ),
    "expert": ("services.expert.main", "one actor's simulated expert, served as a Zenoh queryable"),
    "evaluator": (
        "services.evaluator.main",
        "Normal Test and Intervention Aided Test of each weights version",
    ),
    "sitl": (
        "services.sitl.main",
        "a PX4-like MAVLink vehicle emulator for the MAVSDK actor, flown by the project's own physics",
    ),
    "up": ("services.up", "the whole cluster on this machine as local processes over loopback"),
    "eval": ("services.evaluator.offline", "evaluate a checkpoint offline on the test scenes"),
    "export": (
        "services.export",
        "the policy net of a checkpoint or final_weights.npz as ONNX, its observation layout in the metadata",
    ),
    "secrets": (
        "services.secrets",
        "make a cluster's logins, access rules and weights signing key (what iarl up does per run)",
    ),
    "study": (
        "services.study",
        "the paper's comparison: every (algorithm, seed) pair as a cluster run, resumable",
    ),
    "ablate": (
        "iarl.ablation",
        "train one algorithm in a single process, for before/after comparisons on training statistics",
    ),
    "console": (
        "services.console.main",
        "the pilot console: a web page to watch an actor and take over its drone (extra `console`)",
    ),
    "dataset": ("services.dataset", "the archived flights of <run-dir>/dataset: ls, export, merge"),
}


# --- flag values checked at parse time ---------------------------------------------------------------------
# A bad value is one line and exit 2 before any work starts (a cluster spawned, a folder made, frames
# collected). The services build their own parsers (services/*/main.py); the checks are laid over them here,
# by verb and flag, so every way in through `iarl` checks alike.


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error: `iarl VERB: error: ...` and exit 2 (argparse's usage block above the
    error pushed the reason below a screen of options; `--help` still prints it)."""

    def error(self, message: str) -> NoReturn:
        text = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {text} (usage: {self.prog} --help)\n")


def package_version() -> str:
    """The installed iarl's version (pyproject.toml's, via the package metadata)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("iarl")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


class _Version(argparse.Action):
    """`--version`, looked up only when asked: the metadata scan would cost every start."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kw: object) -> None:
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0, help=kw.get("help"))

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: object, values: object, option_string: object = None
    ) -> None:
        print(f"iarl {package_version()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="iarl",
        description="Intervention Aided Reinforcement Learning over Zenoh (Wang et al., CoRL 2018).",
    )
    parser.add_argument("--version", action=_Version, help="print the installed iarl's version and exit")
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = verbs.add_parser("scenarios", help="generate the 100 scenes and report the split and content hash")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--full", action="store_true", help="include every scene's obstacles")
    p.set_defaults(_handler=_scenarios)

    gate_p = verbs.add_parser("gate", help="the intervention model G")
    gate_verbs = gate_p.add_subparsers(dest="gate_verb", required=True, metavar="ACTION")
    p = gate_verbs.add_parser(
        "fit", help="collect frames flown by an imperfect driver with the simulated pilot, fit G"
    )
    p.add_argument(
        "--frames", type=int, default=50_000, help="frames to collect (default: 50000, as the paper)"
    )
    p.add_argument(
        "--out", help="where to save the XGBoost JSON model (default: the cache, used by every verb)"
    )
    p.add_argument(
        "--labels",
        choices=("control", "onset"),
        default="control",
        help="what G learns: the pilot in control (default) or its take-over onsets (ExpertConfig.gate_labels)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(_handler=_gate_fit)

    expert_p = verbs.add_parser(
        "expert", help="the simulated expert: `check`, or `serve` (the expert service)"
    )
    expert_verbs = expert_p.add_subparsers(dest="expert_verb", required=True, metavar="ACTION")
    p = expert_verbs.add_parser(
        "check", help="fly pi_ref alone, and the imperfect driver with and without the gated expert"
    )
    p.add_argument("--scenes", type=int, default=100, help="scenes to fly (default: all 100)")
    p.add_argument("--gate", help="gate model file (default: the cached default, fitted on first use)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(_handler=_expert_check)
    module, help_text = SERVICES["expert"]
    p = expert_verbs.add_parser("serve", help=help_text)
    _mount_service(p, module)

    p = verbs.add_parser(
        "finetune", help="a start-up policy: fit a checkpoint on recorded flights (the learner's dataset)"
    )
    p.add_argument(
        "start",
        nargs="?",
        help="checkpoint (.pt) or final_weights.npz to start from (default: an untrained policy)",
    )
    p.add_argument(
        "--data", action="append", required=True, help="a dataset folder (<run-dir>/dataset); repeatable"
    )
    p.add_argument("--out", required=True, help="where to write the start-up checkpoint (.pt)")
    p.add_argument(
        "--epochs", type=int, default=20, help="epochs over the fitted episodes (default: 20, as the paper)"
    )
    p.add_argument("--holdout", type=float, default=0.1, help="share of the episodes held out (default: 0.1)")
    p.add_argument(
        "--labels",
        choices=("intervened", "all"),
        default="intervened",
        help="intervened (default): the steps the pilot flew (g = 1); all: every step with an expert's label",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out split and the minibatch order")
    p.add_argument(
        "--sim", action="append", default=[], metavar="FIELD=VALUE", help="the world it was flown in"
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(_handler=_finetune)

    p = verbs.add_parser("report", help="the paper's table and figures from a study's results")
    p.add_argument("study", help="the study folder, e.g. results/NAME")
    p.add_argument("--out", help="where report.md, summary.json and the PNGs go (default: docs/results/NAME)")
    p.add_argument("--gate", help="gate model for the flown figures (default: the cached default)")
    p.add_argument("--no-trajectories", action="store_true", help="skip Figure 4 (it flies three policies)")
    p.set_defaults(_handler=_report)

    p = verbs.add_parser(
        "bench",
        help="benchmarks: sim, learner, transport, cluster, collection, console, priority, contention",
    )
    p.add_argument(
        "what",
        choices=("sim", "learner", "transport", "cluster", "collection", "console", "priority", "contention"),
        help="what to measure",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=3.0,
        help="seconds per timed section (default: 3; bench console: per window, at least 5)",
    )
    p.add_argument(
        "--rounds", type=int, default=3, help="rounds of each condition (bench contention; default: 3)"
    )
    p.add_argument(
        "--frames",
        type=int,
        help="frames per update (bench contention; default: the preset's iteration, 2,000 for quick); "
        "a few hundred keeps a full run short",
    )
    p.add_argument(
        "--mode",
        choices=("window", "chunk", "both"),
        default="both",
        help="learner sequence mode (bench learner)",
    )
    p.add_argument("--device", default="cpu", help="torch device for bench learner (default: cpu)")
    p.add_argument("--actors", type=int, default=2, help="actors of bench cluster (default: 2)")
    p.add_argument(
        "--envs",
        default="1,8",
        help="drones per actor of bench cluster and bench collection, a comma-separated list measured one after "
        "the other in the same run (default: 1,8)",
    )
    p.add_argument(
        "--preset", default="quick", help="preset whose sizes bench cluster trains with (default: quick)"
    )
    p.add_argument("--gate", help="gate model file (bench sim; default: the cached default)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(_handler=_bench)

    for verb, (module, help_text) in SERVICES.items():
        if verb == "expert":
            continue
        p = verbs.add_parser(verb, help=help_text, description=help_text)
        _mount_service(p, module)
    check_flag_values(parser)
    return parser


def _mount_service(p: argparse.ArgumentParser, module: str) -> None:
    def run(args: argparse.Namespace) -> int:
        mod = importlib.import_module(module)
        return int(getattr(mod, "run", mod.main)(args) or 0)

    try:
        importlib.import_module(module).build_parser(p)
    except ModuleNotFoundError:
        p.set_defaults(_handler=lambda _a: _missing(module))
        return
    p.set_defaults(_handler=run)


def _missing(module: str) -> int:
    raise UserError(f"{module} is not part of this build")


CONFIG_VERBS = ("up", "study")  # the verbs that take `--config FILE` (iarl/config_file.py)


def _expand_config(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """argv with a `--config FILE` of `iarl up` or `iarl study` replaced by the flags the file holds."""
    from iarl import config_file

    verbs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    verb = next((a for a in argv if a in verbs.choices), None)
    if verb not in CONFIG_VERBS or not any(a == "--config" or a.startswith("--config=") for a in argv):
        return argv
    try:
        return config_file.expand(argv, verb, verbs.choices[verb])
    except config_file.ConfigFileError as e:
        raise UserError(str(e)) from None


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        argv = _expand_config(parser, list(sys.argv[1:] if argv is None else argv))
    except UserError as e:
        print(f"iarl: error: {e}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    check = POST_PARSE_CHECKS.get(args.verb)
    problem = check(args) if check is not None else None
    if problem:
        print(f"iarl {args.verb}: error: {problem}", file=sys.stderr)
        return 2
    try:
        return int(args._handler(args) or 0)
    except UserError as e:
        print(f"iarl: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"iarl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("iarl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
