"""Every verb given a bad value: exit 2, one line on stderr naming what is wrong, no traceback, and nothing made
(no run folder, no secrets, no frames collected): the checks run before any work starts."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from iarl.cli import build_parser, package_version

# (argv, a piece of the one line): for every verb, the flags whose bad values used to pass or fail late
BAD = [
    (["nope"], "invalid choice"),
    (["scenarios", "--bogus"], "unrecognized arguments"),
    (["gate", "fit", "--frames", "-5"], "--frames"),  # was an IndexError after 29 s of collection
    (["gate", "fit", "--frames", "300"], "at least 1500"),  # fitted G on no held-out frame: log-loss nan
    (["gate", "fit", "--frames", "many"], "not a whole number"),
    (["expert", "check", "--scenes", "0"], "--scenes"),
    (["expert", "check", "--scenes", "101"], "1..100"),
    (["expert", "serve", "--actor", "a0", "--seed", "-1"], "non-negative seeds"),
    (["expert", "serve", "--actor", "a0", "--max-query-age", "0"], "--max-query-age"),
    (["expert", "serve"], "required: --actor"),
    (["report"], "required: study"),
    (["bench", "cluster", "--frames", "3"], "at least 25"),
    (["bench", "cluster", "--envs", "1,x"], "--envs"),
    (["bench", "cluster", "--actors", "0"], "--actors"),
    (["bench", "sim", "--seconds", "nan"], "--seconds"),
    (["bench", "contention", "--rounds", "0"], "--rounds"),
    (["router", "--metrics-port", "-1"], "not a TCP port"),
    (["learner", "--total-frames", "0"], "--total-frames"),
    (["learner", "--threads", "0"], "--threads"),
    (["learner", "--grant-lease", "-1"], "--grant-lease"),
    (["learner", "--queue", "0"], "--queue"),
    (["learner", "--metrics-port", "70000"], "not a TCP port"),
    (["actor", "--actor", "a0", "--max-episodes", "-1"], "--max-episodes"),
    (["actor", "--actor", "a0", "--expert-timeout", "0"], "--expert-timeout"),
    (["actor", "--actor", "a0", "--seed", "x"], "--seed"),
    (["actor", "--actor", "a0", "--envs", "0"], "--envs"),
    (["evaluator", "--scenes", "11"], "1..10"),
    (["evaluator", "--nice", "20"], "--nice"),
    (["evaluator", "--every", "0"], "--every"),
    (["sitl", "--metrics-port", "65536"], "not a TCP port"),
    (["up", "--metrics-port", "99999"], "not a TCP port"),  # a child failed on port 100029
    (["up", "--metrics-port", "65520"], "65520..65550"),  # the router's +30 is past 65535
    (["up", "--metrics-port", "9000", "--actors", "11"], "11 actors"),  # actor 10's port is expert 0's
    (["up", "--metrics-port", "7417"], "--port 7447"),  # the router's metrics port is the router's port
    (["up", "--metrics-port", "8070", "--console"], "--console-port 8080"),  # actor0's metrics port
    (["up", "--actors", "0"], "--actors"),
    (["up", "--port", "0"], "not a TCP port"),
    (["up", "--total-frames", "-1"], "--total-frames"),
    (["up", "--eval-scenes", "11"], "--eval-scenes"),
    (["up", "--envs", "0"], "--envs"),
    (["up", "--algo", "nope"], "invalid choice"),
    (["eval", "x.pt", "--scenes", "0"], "--scenes"),
    (["eval", "x.pt", "--episodes-per-scene", "0"], "--episodes-per-scene"),
    (["eval", "missing.pt"], "not found"),
    (["export", "x.pt"], "required: --onnx"),
    (["export", "missing.pt", "--onnx", "out.onnx"], "not found"),
    (["secrets", "--run", "r", "--out", "secrets", "--actors", "-3"], "--actors"),  # exited 0 making nothing
    (["secrets", "--run", "r", "--out", "secrets", "--actors", "0"], "--actors"),
    (["study", "x", "--seeds", "a"], "seed 'a'"),  # was a ValueError traceback
    (["study", "x", "--seeds", ","], "names no seed"),
    (["study", "x", "--seeds", "0,-1"], "seed '-1'"),
    (["study", "x", "--seeds", "1,1"], "named twice"),
    (["study", "x", "--algos", "iarl,nope"], "unknown algorithm 'nope'"),
    (["study", "x", "--total-frames", "-1"], "--total-frames"),  # was accepted, sat at 0/-1
    (["study", "x", "--port", "65536"], "not a TCP port"),
    (["study", "x", "--envs", "0"], "--envs"),
    (["study", "x", "--final-episodes", "-1"], "--final-episodes"),
    (["study", "x", "--max-pairs", "-2"], "--max-pairs"),
    (["ablate", "--algo", "nope"], "unknown algorithm"),
    (["ablate", "--total-frames", "0"], "--total-frames"),
    (["console", "--actor", "a0", "--max-fps", "0"], "--max-fps"),
    (["console", "--actor", "a0", "--seed", "-2"], "--seed"),
    (["finetune", "--data", "d", "--out", "o.pt", "--epochs", "0"], "--epochs"),
    (["finetune", "--data", "d", "--out", "o.pt", "--holdout", "1"], "--holdout"),
    (["finetune", "missing.pt", "--data", "d", "--out", "o.pt"], "not found"),
    (["finetune", "--data", "no-such-folder", "--out", "o.pt"], "not a dataset folder"),
    (["up", "--config", "missing.toml"], "No such file"),
    (["study", "x", "--config", "run.ini"], "must be one of"),
]


def _verbs() -> list[str]:
    return sorted(next(a for a in build_parser()._actions if a.dest == "verb").choices)


# every verb, a later one included: none may take a flag it does not know (a typo silently ignored, or a traceback);
# where the verb has a required argument, argparse names that first: any one line will do
BAD += [([verb, "--no-such-flag", "1"], "") for verb in _verbs()]
# the verbs whose values the table above checks one by one (a verb added later gets the unknown-flag case only)
CHECKED = {
    "scenarios", "gate", "expert", "report", "bench", "router", "learner", "actor", "evaluator", "sitl", "up",
    "eval", "export", "secrets", "study", "ablate", "console", "finetune",
}  # fmt: skip


def test_the_table_covers_every_verb() -> None:
    assert set(_verbs()) >= CHECKED
    assert {argv[0] for argv, _ in BAD} == set(_verbs()) | {"nope"}


@pytest.mark.parametrize(("argv", "needle"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_a_bad_value_is_one_line_and_exit_2_before_any_work(
    tmp_path: Path, argv: list[str], needle: str
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    env = dict(os.environ, IARL_CACHE=str(tmp_path / "cache"))
    # the timeout only stops a case that slipped through the checks and started work: it is not what is tested
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=work,
        env=env,
    )
    lines = r.stderr.splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("iarl") and ": error: " in lines[0] and needle in lines[0], lines[0]
    assert list(work.iterdir()) == [] and not (tmp_path / "cache").exists()  # no run, secrets or results made
    assert r.stdout == ""


def test_version_prints_the_installed_version() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", "--version"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout == f"iarl {package_version()}\n"
    from importlib.metadata import version

    assert package_version() == version("iarl")


@pytest.mark.parametrize(
    ("argv", "dest", "value"),
    [
        (["study", "x"], "seeds", "0,1,2"),  # list flags keep their text: the verb parses it as before
        (["study", "x", "--seeds", "0,4", "--algos", "iarl,sl"], "algos", "iarl,sl"),
        (["study", "x", "--envs", "auto"], "envs", "auto"),
        (["bench", "cluster"], "envs", "1,8"),
        (["up", "--metrics-port", "9000"], "metrics_port", 9000),
        (["up", "--metrics-port", "0"], "metrics_port", 0),
        (["up", "--envs", "3"], "envs", 3),
        (["gate", "fit", "--frames", "1500"], "frames", 1500),
        (["learner", "--linger", "0"], "linger", 0.0),
        (["eval", "x.pt", "--scenes", "10"], "scenes", 10),
        (["secrets", "--run", "r", "--out", "s"], "actors", 2),
    ],
)
def test_good_values_parse_to_what_the_verbs_read(argv: list[str], dest: str, value: object) -> None:
    args = build_parser().parse_args(argv)
    assert getattr(args, dest) == value and type(getattr(args, dest)) is type(value)
