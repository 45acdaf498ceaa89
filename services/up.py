"""`iarl up`: the whole training cluster on this machine, as local processes over loopback.

Router + learner + N actors, each with its own expert, + evaluator: the same verbs the compose file runs.
A run folder holds the config, checkpoints, the evaluator's JSON lines and every process's log. One status
line shows frames, frames/s, version, the latest IR and collision rate, and the ETA. The run ends at its
frame budget (after the evaluator has scored the final version) or on Ctrl-C, which stops training at once
and lets the evaluator finish the tests it owes (a second Ctrl-C or SIGTERM: at once); either way every child
is stopped and none is left behind. A child that dies ends the run with its name and the tail of its log.

`--console [ACTOR]` hands one actor (the first by default) to a person: its expert is the pilot console
(`iarl console`, services/console/main.py) instead of `iarl expert serve`, with the algorithm's simulated
expert as the fallback while nobody flies, on http://127.0.0.1:<--console-port>/, printed once
(docs/architecture.md, "Wire"). It logs in as its own identity, allowed only that actor's expert,
telemetry and the run's evaluations (iarl.wire.acl, "console").

Secure by default: every service logs in to the router with its own generated password and may use only its
own keys (iarl.wire.acl), and the learner signs its weights with a key pair made for the run; all of it lives
in `<run-dir>/secrets/` (0600) and is reused when the run is resumed. Metrics bind 127.0.0.1. `--insecure`
starts the cluster with none of this, and its status line says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from iarl import algorithms
from iarl.config import PRESETS, SEQ_MODES
from iarl.process import learner_threads, spawn_iarl, stop_children, wait_listening
from iarl.wire import acl
from iarl.wire.keys import drone_names
from services.common import (
    ServiceError,
    add_config_flag,
    add_eval_policy_flag,
    add_sim_flag,
    drone_count,
    recorded_args,
    run_service,
    sim_from_flags,
    stop_now,
)
from services.secrets import ClusterSecrets, ensure_cluster_secrets

FINAL_EVAL_GRACE_S = 180.0
STOP_GRACE_S = 15.0


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl up", description=__doc__)
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default="quick",
        help="smoke: ~2 min; quick: the README's job (default); paper: 1M frames",
    )
    p.add_argument(
        "--actors", type=int, default=2, help="simulated actors, each with its own expert (default: 2)"
    )
    p.add_argument(
        "--envs",
        type=lambda text: text if text == "auto" else drone_count(text),
        default="auto",
        metavar="K|auto",
        help="simulated drones per actor, flown with one batched policy forward and one expert query a step "
        "(`iarl actor --envs`; the --console actor flies one). auto (default): as many as keep every drone's "
        "episode within the learner's policy lag (all drones x 600 steps <= iteration frames x max lag), at most "
        f"{AUTO_ENVS_MAX}: 1 for smoke, 3 for quick and 8 for paper with 2 actors",
    )
    p.add_argument(
        "--algo",
        choices=algorithms.NAMES,
        default="iarl",
        help="algorithm (default: iarl)",
    )
    p.add_argument(
        "--seq-mode", choices=SEQ_MODES, default="chunk", help="LSTM sequence mode (default: chunk)"
    )
    p.add_argument("--total-frames", type=int, help="override the preset's frame budget")
    p.add_argument("--iteration-frames", type=int, help="override the preset's frames per iteration")
    p.add_argument("--epochs", type=int, help="override the preset's epochs per iteration")
    p.add_argument(
        "--eval-scenes",
        type=int,
        default=10,
        help="test scenes the evaluator flies per version (default: all 10, as the paper averages)",
    )
    p.add_argument(
        "--eval-every",
        type=int,
        help="evaluate every k-th weights version, and the final one (default: every 10,000 frames trained)",
    )
    p.add_argument(
        "--eval-nice",
        type=int,
        default=10,
        help="niceness of the evaluator: 10 (default) tests in the time training leaves and skips versions it "
        "cannot reach; 0 shares the cores equally, so every k-th version is tested while training runs",
    )
    p.add_argument("--run", help="run name (default: <algo>-<preset>-<time>)")
    p.add_argument("--runs-dir", default="runs", help="parent of the run folder (default: runs)")
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default: 7447)")
    p.add_argument(
        "--metrics-port",
        type=int,
        default=0,
        help="first Prometheus port; services get consecutive ones (0 = off)",
    )
    p.add_argument("--device", default="cpu", help="learner torch device (default: cpu)")
    p.add_argument("--seed", type=int, default=0, help="base seed")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument(
        "--console",
        nargs="?",
        const="",
        default=None,
        metavar="ACTOR",
        help="also serve the pilot console for ACTOR (default: the first actor) as its expert: watch its drone "
        "in a browser and take it over (hold Space), the algorithm's simulated expert answering whenever you "
        "do not fly; its URL is printed once, even with --quiet (extra `console`)",
    )
    p.add_argument(
        "--console-port",
        type=int,
        default=8080,
        help="port of the pilot console, bound to 127.0.0.1 only (default: 8080)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="no logins, no access control, unsigned weights: anyone who reaches the router port can fly "
        "the drones (default: secure, with credentials in <run-dir>/secrets/)",
    )
    add_eval_policy_flag(p, "the evaluator's tests")
    add_sim_flag(p)
    add_config_flag(p)
    return p


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    essential: bool = True  # its death ends the run


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def listening(port: int, host: str = "127.0.0.1") -> bool:
    """Something accepts on host:port now (one connect, no wait)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def tail(path: Path, lines: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def actor_names(args: argparse.Namespace) -> list[str]:
    return [f"actor{i}" for i in range(args.actors)]


AUTO_ENVS_MAX = 8  # where batching stops paying on 2 cores (docs/benchmarks.md, "Batched collection")


def auto_envs(args: argparse.Namespace) -> int:
    """`--envs auto`: the most drones per actor whose episodes still reach the learner within its policy lag.

    An IARL episode is published at its end (the paper drops collided ones), so with D drones sharing an
    iteration of F frames a 600-step episode spans 600 D / F iterations, and its first chunk arrives that many
    versions late: past `max_policy_lag` it is dropped as stale. D <= F x max_lag / 600 keeps every episode.
    The same count serves every algorithm, so a study's columns are collected alike."""
    from iarl.config import preset

    cfg = preset(args.preset)
    frames = args.iteration_frames or cfg.algo.iteration_frames
    per_actor = frames * cfg.algo.max_policy_lag // (cfg.sim.max_steps * max(1, args.actors))
    return max(1, min(AUTO_ENVS_MAX, per_actor))


def actor_envs(args: argparse.Namespace, actor: str) -> int:
    """Drones `actor` flies: --envs (or its auto count), but one for the --console actor (a person flies one)."""
    if actor == console_actor(args):
        return 1
    envs = getattr(args, "envs", 1)
    return auto_envs(args) if envs == "auto" else int(envs)


def actor_drones(args: argparse.Namespace) -> dict[str, list[str]]:
    """Each actor's drones, the names its logins may key chunks, grants and telemetry by (iarl.wire.acl)."""
    return {a: drone_names(a, actor_envs(args, a)) for a in actor_names(args)}


def console_actor(args: argparse.Namespace) -> str | None:
    """The actor `--console` hands to a person (the first one when none is named), or None."""
    name = getattr(args, "console", None)  # iarl study builds its own namespace: no console then
    if name is None:
        return None
    actors = actor_names(args)
    if name == "":
        return actors[0]
    if name not in actors:
        raise ServiceError(f"--console {name}: no such actor, choose one of {', '.join(actors)}")
    return name


def console_url(args: argparse.Namespace) -> str:
    return f"http://127.0.0.1:{args.console_port}/"


def service_commands(
    args: argparse.Namespace, run: str, run_dir: Path, endpoint: str, secrets: ClusterSecrets | None = None
) -> list[tuple[str, list[str], bool]]:
    """(name, iarl arguments, essential) for every service of the cluster; with `secrets`, each one logs in
    as its own identity, the learner signs and the followers check its signature."""
    common = ["--run", run, "--connect", endpoint]
    mport = args.metrics_port
    sim = [arg for pair in getattr(args, "sim", []) for arg in ("--sim", pair)]  # every env of the run alike

    def metrics(offset: int) -> list[str]:
        return ["--metrics-port", str(mport + offset), "--metrics-host", "127.0.0.1"] if mport else []

    def login(user: str) -> list[str]:
        return secrets.login(user) if secrets is not None else []

    key = ["--learner-key", str(secrets.learner_pub)] if secrets is not None else []

    learner = [
        "learner",
        "--algo",
        args.algo,
        "--preset",
        args.preset,
        "--seq-mode",
        args.seq_mode,
        "--run-dir",
        str(run_dir),
        "--device",
        args.device,
        "--seed",
        str(args.seed),
        "--threads",
        str(learner_threads(args.actors)),
    ]
    for flag, value in (
        ("--total-frames", args.total_frames),
        ("--iteration-frames", args.iteration_frames),
        ("--epochs", args.epochs),
    ):
        if value is not None:
            learner += [flag, str(value)]
    if secrets is not None:
        learner += ["--signing-key", str(secrets.signing_key)]
    cmds = [("learner", learner + sim + common + login("learner") + metrics(0), True)]
    expert_mode = algorithms.spec(args.algo).expert_mode
    console = console_actor(args)
    for i in range(args.actors):
        actor = f"actor{i}"
        # the actor and its expert service share a key: no other session of the actor's login is answered
        # (the console, as an actor's expert, answers its login as before)
        pair = (
            ["--pair-key", str(secrets.pair_key(actor))]
            if secrets and expert_mode and actor != console
            else []
        )
        if actor == console:
            # the console is this actor's expert service (the person, else the algorithm's simulated expert),
            # so no `expert serve` runs beside it; without an expert mode the actor asks nobody: watch only
            flies = ["--expert-mode", expert_mode] if expert_mode else ["--watch"]
            argv = ["console", "--actor", actor, *flies, "--seed", str(args.seed + i)]
            argv += ["--listen", f"127.0.0.1:{args.console_port}"]
            user = acl.console_user(actor_names(args), actor)
            cmds.append(("console", argv + common + login(user) + metrics(2), True))
        elif expert_mode:
            cmds.append(
                (
                    f"expert{i}",
                    [
                        "expert",
                        "serve",
                        "--actor",
                        actor,
                        "--expert-mode",
                        expert_mode,
                        "--seed",
                        str(args.seed + i),
                    ]
                    + common
                    + login(f"expert{i}")
                    + pair
                    + metrics(20 + i),
                    True,
                )
            )
        cmds.append(
            (
                actor,
                [
                    "actor",
                    "--actor",
                    actor,
                    "--algo",
                    args.algo,
                    "--seq-mode",
                    args.seq_mode,
                    "--seed",
                    str(args.seed + i),
                    "--envs",
                    str(actor_envs(args, actor)),
                ]
                + sim
                + common
                + login(actor)
                + key
                + pair
                + metrics(10 + i),
                True,
            )
        )
    cmds.append(
        (
            "evaluator",
            [
                "evaluator",
                "--out",
                str(run_dir / "eval.jsonl"),
                "--scenes",
                str(args.eval_scenes),
                "--seq-mode",
                args.seq_mode,
                "--seed",
                str(args.seed),
                "--every",
                str(eval_every(args)),
                "--algo",
                args.algo,
                "--nice",
                str(getattr(args, "eval_nice", 10)),
            ]
            + (["--eval-policy", args.eval_policy] if getattr(args, "eval_policy", "auto") != "auto" else [])
            + sim
            + common
            + login("evaluator")
            + key
            + metrics(1),
            True,
        )
    )
    return cmds


def eval_every(args: argparse.Namespace) -> int:
    """Evaluate every k-th version so the tests come every 10,000 frames trained, as the paper's do (one
    after each 10,000-frame iteration); DAgger, whose versions come once per aggregation period, is tested
    after every refit, as the paper's is. `--eval-every` overrides it."""
    if getattr(args, "eval_every", None):
        return int(args.eval_every)
    import dataclasses

    from iarl.config import dagger_period, preset

    cfg = preset(args.preset)
    algo_cfg = dataclasses.replace(
        cfg.algo, iteration_frames=args.iteration_frames or cfg.algo.iteration_frames
    )
    frames = algo_cfg.iteration_frames
    if args.algo == "dagger":
        frames = dagger_period(algo_cfg, args.total_frames or cfg.total_frames)
    return max(1, round(10_000 / frames))


EVAL_FIELDS = ("version", "ir", "collision_rate_nt", "r_nt", "r_iat")


def read_eval_rows(path: Path) -> list[dict]:
    """The run's evaluation lines (eval.jsonl) that parse and carry the status line's fields; others skipped."""
    from iarl.report import read_jsonl

    return [
        row
        for row in read_jsonl(path)
        if isinstance(row, dict) and all(isinstance(row.get(k), (int, float)) for k in EVAL_FIELDS)
    ]


class Status:
    """The live one-line status, fed by the learner's status key and the evaluator's results."""

    def __init__(self, total: int, quiet: bool, insecure: bool = False) -> None:
        self.total, self.quiet, self.insecure = total, quiet, insecure
        self.tty = sys.stderr.isatty()
        self.learner: dict = {}
        self.evals: list[dict] = []
        self.lock = threading.Lock()
        self.start = time.monotonic()
        self._last_print = 0.0
        self.prefix = None  # a callable whose text leads the line (iarl study: the study's own progress)
        self._first: tuple[float, int] | None = None  # (time, frames) of the learner's first status

    def resume_from(self, eval_path: Path) -> None:
        """A resumed run shows its last test until the next one, not "no eval yet"."""
        rows = read_eval_rows(eval_path)[-1:]
        with self.lock:
            self.evals = [{k: r[k] for k in EVAL_FIELDS} for r in rows] + self.evals

    def tested(self) -> int:
        """The newest version the evaluator has reported tested (this run's or, resumed, the last run's); -1 if none."""
        with self.lock:
            return max((e["version"] for e in self.evals), default=-1)

    def line(self) -> str:
        with self.lock:
            s, ev = dict(self.learner), (self.evals[-1] if self.evals else None)
        frames = int(s.get("frames", 0)) + int(s.get("pending", 0))
        now = time.monotonic()
        if self._first is None and s:
            # a resumed run starts at its checkpoint's frames: the rate counts this sitting's frames only
            self._first = (now, frames)
        since, base = self._first or (self.start, 0)
        rate = (frames - base) / (now - since) if now - since > 1.0 else 0.0
        eta = (self.total - frames) / rate if rate > 0 else float("nan")
        ev_text = (
            f"v{ev['version']} IR {ev['ir']:.3f} collisions {ev['collision_rate_nt']:.0%}"
            if ev
            else "no eval yet"
        )
        eta_text = f"ETA {eta:.0f}s" if eta == eta else "ETA ?"
        lead = self.prefix(frames, rate) + " | " if self.prefix else ""
        if self.insecure:
            lead = "INSECURE (no auth, unsigned weights) | " + lead
        return f"{lead}frames {frames}/{self.total} ({rate:.0f}/s) | version {s.get('version', 0)} | {s.get('state', 'starting')} | eval {ev_text} | {eta_text}"

    def show(self, force: bool = False) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        every = 1.0 if self.tty else 15.0
        if force or now - self._last_print >= every:
            self._last_print = now
            if self.tty:
                print("\r\x1b[2K" + self.line(), end="", file=sys.stderr, flush=True)
            else:
                print(self.line(), file=sys.stderr, flush=True)

    def announce(self, text: str) -> None:
        """One line that stays (the console's URL), printed even when quiet, above the live line."""
        lead = "\r\x1b[2K" if self.tty and not self.quiet else ""
        print(lead + text, file=sys.stderr, flush=True)
        self._last_print = 0.0  # redraw the live line at once


def run_record(args: argparse.Namespace, sim_cfg=None) -> tuple:
    """The run's resolved configuration and its config.json: the flags as given (`args`, which `iarl up
    --config config.json` takes back) and what they resolve to (`config`): the preset with the method's own
    settings, the --iteration-frames, --epochs and --total-frames overrides, the drones per actor, and the world
    with its --sim overrides, as the children run them."""
    from iarl.config import preset, to_dict

    cfg = preset(args.preset)
    algo = dataclasses.replace(cfg.algo, algo=args.algo, **algorithms.spec(args.algo).config)
    if args.iteration_frames:
        algo = dataclasses.replace(algo, iteration_frames=args.iteration_frames)
    if args.epochs:
        algo = dataclasses.replace(algo, epochs=args.epochs)
    cfg = dataclasses.replace(
        cfg,
        algo=algo,
        sim=sim_cfg if sim_cfg is not None else sim_from_flags(args.sim),
        total_frames=args.total_frames or cfg.total_frames,
    )
    resolved = to_dict(cfg) | {"drones_per_actor": auto_envs(args) if args.envs == "auto" else int(args.envs)}
    return cfg, {"argv": sys.argv[1:], "args": recorded_args(args), "config": resolved}


def main(args: argparse.Namespace) -> int:
    return run_service("up", lambda stop: _up(args, stop))


def _up(args: argparse.Namespace, stop: threading.Event) -> int:
    if args.actors < 1:
        raise ServiceError("--actors must be at least 1")
    if not 1 <= args.eval_scenes <= 10:
        raise ServiceError("--eval-scenes must be 1 to 10 (there are 10 test scenes)")
    sim_cfg = sim_from_flags(args.sim)  # a wrong --sim is one line here, not a child's traceback
    if not port_free(args.port):
        raise ServiceError(
            f"port {args.port} on 127.0.0.1 is in use (another router or `iarl up`?): stop it or pass --port N"
        )
    console = console_actor(args)
    if console is not None:
        import importlib.util

        if importlib.util.find_spec("aiohttp") is None:
            raise ServiceError("--console needs aiohttp: pip install -c constraints.txt -e '.[console]'")
        if args.console_port == args.port or not port_free(args.console_port):
            raise ServiceError(
                f"port {args.console_port} on 127.0.0.1 is in use (another console?): pass --console-port N"
            )
    run = args.run or f"{args.algo}-{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    args.run = run
    cfg, record = run_record(args, sim_cfg)
    total = cfg.total_frames
    run_dir = Path(args.runs_dir) / run
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(record, indent=2, default=str))

    # Fit and cache the gate, the scenes and the compiled kernels once here, so the children do not race to
    # build them.
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.expert.mpc import compile_kernels
    from iarl.sim import scenarios

    compile_kernels()
    scenarios.generate()
    # every algorithm needs G: the evaluator's Intervention Aided Test runs the gated expert
    ensure_default_gate(log=lambda m: print(m, file=sys.stderr))

    endpoint = f"tcp/127.0.0.1:{args.port}"
    children: list[Child] = []
    insecure = bool(getattr(args, "insecure", False))  # iarl study builds its own namespace: secure then
    secrets = (
        None
        if insecure
        else ensure_cluster_secrets(
            run_dir / "secrets",
            run,
            actor_names(args),
            console=console,
            console_flies=algorithms.spec(args.algo).needs_expert,
            drones=actor_drones(args),
        )
    )
    status = Status(total, args.quiet, insecure)
    status.prefix = getattr(args, "status_prefix", None)
    status.resume_from(run_dir / "eval.jsonl")
    # metrics of every child on loopback only, including those whose flags do not say (IARL_METRICS_HOST)
    env = {"IARL_METRICS_HOST": "127.0.0.1"}

    def spawn(name: str, argv: list[str], essential: bool) -> Child:
        log = run_dir / "logs" / f"{name}.log"
        # in its own session (spawn_iarl): Ctrl-C reaches `iarl up` only, which then stops the children in order
        child = Child(name, spawn_iarl(argv, log, env), log, essential)
        children.append(child)
        return child

    session = None
    exit_code = 0
    try:
        router = spawn("router", router_command(args, endpoint, secrets), True)
        if not wait_listening(args.port, 15.0, router.proc):
            raise ServiceError(f"the router did not start on {endpoint}:\n{tail(router.log)}")
        for name, argv, essential in service_commands(args, run, run_dir, endpoint, secrets):
            spawn(name, argv, essential)
        session = _watch(endpoint, run, status, secrets)
        if not args.quiet:
            security = (
                "INSECURE: no logins, no access control, unsigned weights"
                if insecure
                else f"secure: per-role logins and signed weights, secrets in {secrets.dir}"
            )
            print(
                f"iarl up: {args.algo}, preset {args.preset}, {args.actors} actors flying {sum(map(len, actor_drones(args).values()))} drones, run folder {run_dir} ({security})",
                file=sys.stderr,
            )
        learner = next(c for c in children if c.name == "learner")
        evaluator = next(c for c in children if c.name == "evaluator")
        pending_url = console_url(args) if console is not None else None
        while not stop.is_set():
            time.sleep(0.2)
            if pending_url and listening(args.console_port):
                # once, when the page is there to open
                how = (
                    "hold Space to fly it with W/A/S/D, let go and the "
                    f"{algorithms.spec(args.algo).expert_mode} expert answers"
                    if algorithms.spec(args.algo).needs_expert
                    else f"watch only: {args.algo} flies without an expert"
                )
                status.announce(f"iarl up: pilot console for {console} on {pending_url} ({how})")
                pending_url = None
            status.show()
            dead = [c for c in children if c.proc.poll() is not None and c is not learner]
            if dead:
                c = dead[0]
                raise ServiceError(
                    f"the {c.name} process exited with code {c.proc.returncode}; last lines of {c.log}:\n{tail(c.log)}"
                )
            rc = learner.proc.poll()
            if rc is not None and rc != 0:
                raise ServiceError(
                    f"the learner exited with code {rc}; last lines of {learner.log}:\n{tail(learner.log)}"
                )
            if rc == 0:
                # trained to the budget: the evaluator still owes the final version (and any backlog)
                wait_for_tests(status, int(status.learner.get("version", -1)), evaluator, stop)
                break
        if stop.is_set():
            exit_code = 130
            if not stop_now(stop):
                # a run stopped while its final test was under way owes that one, not only the k-th versions
                every = 1 if learner.proc.poll() == 0 else eval_every(args)
                drain_evaluator(children, status, every, evaluator, stop, run_dir / "versions.jsonl")
    finally:
        if session is not None:
            session.close()
        _stop_all(children)
        if not args.quiet and sys.stderr.isatty():
            print(file=sys.stderr)
    _summary(run_dir, status, children)
    return exit_code


def router_command(args: argparse.Namespace, endpoint: str, secrets: ClusterSecrets | None) -> list[str]:
    """The router's arguments: logins and per-role access control unless insecure."""
    argv = ["router", "--listen", endpoint]
    if secrets is not None:
        argv += ["--usrpwd-file", str(secrets.usrpwd), "--acl-file", str(secrets.acl)]
    if args.metrics_port:
        argv += ["--metrics-port", str(args.metrics_port + 30), "--metrics-host", "127.0.0.1"]
    return argv


def _watch(endpoint: str, run: str, status: Status, secrets: ClusterSecrets | None = None):
    """A client session feeding the status line; its callbacks only copy small validated values."""
    from iarl.wire import codec, keys
    from iarl.wire.session import open_session

    login = {} if secrets is None else {"user": "watcher", "password": secrets.password("watcher")}
    session = open_session("client", [endpoint], connect_timeout_s=10.0, **login)

    def on_status(sample) -> None:
        try:
            data = json.loads(sample.payload.to_bytes()[:4096])
            clean = {k: data[k] for k in ("state", "version", "frames", "pending", "fps") if k in data}
            with status.lock:
                status.learner = clean
        except (ValueError, TypeError, AttributeError):
            pass

    def on_eval(sample) -> None:
        try:
            e = codec.decode_eval(sample.payload.to_bytes())
        except codec.WireError:
            return
        with status.lock:
            status.evals.append({k: getattr(e, k) for k in EVAL_FIELDS})

    session.declare_subscriber(keys.status(run, "learner"), on_status)
    session.declare_subscriber(keys.eval_results(run), on_eval)
    return session


def wait_for_tests(status: Status, target: int, evaluator: Child, abort: threading.Event) -> bool:
    """Wait until the evaluator has tested version `target` (it tests in order, so everything it owes up to it).
    It may hold a backlog (it pauses through updates): each test it finishes renews FINAL_EVAL_GRACE_S, so a
    working evaluator is never cut off, and a silent one is given up on. False if given up or aborted."""
    deadline, seen = 0.0, -1
    while not abort.is_set() and evaluator.proc.poll() is None:
        with status.lock:
            n_tested = len(status.evals)
        if status.tested() >= target:
            return True
        if n_tested > seen:
            deadline, seen = time.monotonic() + FINAL_EVAL_GRACE_S, n_tested
        elif time.monotonic() > deadline:
            return False
        status.show()
        time.sleep(0.2)
    return False


def drain_evaluator(
    children: list[Child],
    status: Status,
    every: int,
    evaluator: Child,
    stop: threading.Event,
    versions_path: Path,
) -> None:
    """After a Ctrl-C: stop training at once, and let the evaluator finish the tests of versions already
    trained (every k-th up to the last), which a resumed run could not give back (the checkpoint holds only
    the newest weights; its evaluator skips versions already tested). A second Ctrl-C or SIGTERM ends it."""
    from iarl.report import last_version

    if evaluator.proc.poll() is not None:
        return
    # training stops first, so the last version is the learner's last checkpoint (its versions.jsonl line), not
    # a status message that an update finishing meanwhile would leave behind
    training = [c for c in children if c.name not in ("router", "evaluator")]
    stop_children([c.proc for c in training], STOP_GRACE_S)
    last = last_version(versions_path, default=-1)
    owed = last - last % every if last >= 0 else -1
    if owed <= status.tested():
        return
    status.announce(
        f"iarl up: training stopped at version {last}; the evaluator finishes its tests up to version {owed} "
        "(Ctrl-C again to stop now)"
    )
    now = getattr(stop, "now", stop)
    wait_for_tests(status, owed, evaluator, now)


def _stop_all(children: list[Child]) -> None:
    """SIGTERM everyone (router last), wait, SIGKILL stragglers; no process is left behind."""
    order = [c for c in children if c.name != "router"] + [c for c in children if c.name == "router"]
    # the router last, so the services can still reach each other while they wind down
    for group in (order[:-1], order[-1:]):
        stop_children([c.proc for c in group], STOP_GRACE_S)


def _summary(run_dir: Path, status: Status, children: list[Child]) -> None:
    rows = read_eval_rows(run_dir / "eval.jsonl")
    print(f"run folder: {run_dir}")
    print(
        f"trained to version {status.learner.get('version', 0)} on {status.learner.get('frames', 0)} frames"
    )
    if rows:
        print("version  R_NT     R_IAT    IR      collisions(NT)  success(NT)")
        for r in rows:
            print(
                f"{r['version']:>7}  {r['r_nt']:7.1f}  {r['r_iat']:7.1f}  {r['ir']:.3f}   {r['collision_rate_nt']:>13.0%}  {r.get('success_rate_nt', float('nan')):>10.0%}"
            )
    left = [c.name for c in children if c.proc.poll() is None]
    if left:
        print(f"warning: still running: {', '.join(left)}", file=sys.stderr)
