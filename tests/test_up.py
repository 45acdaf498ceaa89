"""`iarl up`: how it lays out the cluster on the cores it has, and one short run end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cluster_util import Proc, free_port

from iarl.process import learner_threads
from services.up import build_parser, service_commands


def test_learner_threads_take_every_core_because_actors_idle_during_updates() -> None:
    # flow control (iarl.flow): no actor flies while the learner updates, so the update gets the machine
    assert learner_threads(actors=2, cores=2) == 2
    assert learner_threads(actors=1, cores=1) == 1
    assert learner_threads(actors=2, cores=8) == 8
    assert learner_threads(actors=2, cores=64) == 8  # more threads stop paying for this model


def test_evaluator_tests_every_10000_frames_as_the_paper_and_runs_below_training(tmp_path) -> None:
    args = build_parser().parse_args(["--preset", "quick"])  # 2,000-frame iterations
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    ev = cmds["evaluator"]
    assert ev[ev.index("--every") + 1] == "5"
    args = build_parser().parse_args(["--preset", "quick", "--eval-every", "2"])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    assert cmds["evaluator"][cmds["evaluator"].index("--every") + 1] == "2"


def test_the_learner_gets_its_thread_count(tmp_path) -> None:
    args = build_parser().parse_args(["--preset", "smoke", "--actors", "2"])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    argv = cmds["learner"]
    assert argv[argv.index("--threads") + 1] == str(learner_threads(2))
    assert {"actor0", "actor1", "expert0", "expert1", "evaluator"} <= set(cmds)


def _processes_mentioning(marker: str) -> list[int]:
    """PIDs whose command line contains `marker` (every child of a run carries its run name)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmdline:
                pids.append(int(entry.name))
    return pids


@pytest.mark.slow
def test_iarl_up_trains_evaluates_checkpoints_and_leaves_no_process(tmp_path) -> None:
    port = free_port()
    run = f"up-test-{port}"
    argv = ["up", "--preset", "smoke", "--actors", "2", "--total-frames", "1000", "--iteration-frames", "500"]
    argv += ["--eval-scenes", "2", "--port", str(port), "--runs-dir", str(tmp_path), "--run", run, "--quiet"]
    up = Proc("up", argv, tmp_path)
    try:
        rc = up.proc.wait(timeout=420)
    finally:
        up.stop()
    out = up.text()
    assert rc == 0, out[-3000:]
    run_dir = tmp_path / run
    evals = [json.loads(line) for line in (run_dir / "eval.jsonl").read_text().splitlines()]
    assert len({e["version"] for e in evals}) >= 2, evals
    assert max(e["version"] for e in evals) >= 2  # two updates of 500 frames each were trained
    assert all(e["n_scenes"] == 2 for e in evals)
    assert list((run_dir / "checkpoints").glob("*.pt")), "no checkpoint written"
    assert json.loads((run_dir / "config.json").read_text())["args"]["run"] == run
    assert "trained to version" in out
    # every child (router, learner, actors, experts, evaluator) is gone once `iarl up` returns
    deadline = time.monotonic() + 10
    while _processes_mentioning(run) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_mentioning(run) == []

    # the run's checkpoint evaluates offline, and `iarl eval` stops at once on SIGTERM
    ckpt = run_dir / "checkpoints" / "latest.pt"
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", "eval", str(ckpt), "--scenes", "1", "--json"],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["version"] == max(e["version"] for e in evals) and report["n_scenes"] == 1
    assert 0.0 <= report["ir"] <= 1.0
    long_eval = Proc("eval", ["eval", str(ckpt)], tmp_path)  # all 10 scenes: minutes if not stopped
    try:
        time.sleep(8)  # past start-up, into the flights
        assert long_eval.alive()
        long_eval.proc.send_signal(signal.SIGTERM)
        assert long_eval.proc.wait(timeout=20) == 130
    finally:
        long_eval.stop()
