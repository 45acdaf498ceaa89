"""`iarl bench cluster`: end-to-end frames/s of the real cluster (router, learner, N actors with their
experts as processes over loopback) with 1 and 2 actors, and the learner's share of wall time.

Frames/s is counted where it matters, at the learner (frames in accepted chunks), over a fixed window after
warm-up. The learner's share is the time it spent in updates over the same window. No evaluator runs.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from iarl.process import die_with_parent, learner_threads


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _metric(port: int, name: str) -> float | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2) as r:
            text = r.read().decode()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            return float(line.rsplit(" ", 1)[1])
    return None


def _measure(n_actors: int, seconds: float, iteration_frames: int, epochs: int, log_dir: Path) -> dict:
    port, mport = _free_port(), _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"bench{n_actors}"
    common = ["--run", run, "--connect", endpoint]
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    procs: list[subprocess.Popen] = []

    def spawn(name: str, argv: list[str]) -> None:
        f = (log_dir / f"{run}-{name}.log").open("ab")
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "iarl.cli", *argv],
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
                preexec_fn=die_with_parent,
            )
        )

    try:
        spawn("router", ["router", "--listen", endpoint])
        end = time.monotonic() + 20
        while time.monotonic() < end:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        learner = [
            "learner",
            "--iteration-frames",
            str(iteration_frames),
            "--epochs",
            str(epochs),
            "--total-frames",
            "100000000",
            "--threads",
            str(learner_threads(n_actors)),  # laid out as `iarl up` lays it out
        ]
        spawn("learner", learner + ["--run-dir", str(log_dir / run), "--metrics-port", str(mport), *common])
        for i in range(n_actors):
            spawn(f"expert{i}", ["expert", "serve", "--actor", f"a{i}", *common])
            spawn(f"actor{i}", ["actor", "--actor", f"a{i}", "--seed", str(i), *common])
        # warm-up: until the first frames arrive (processes import torch, build their scenes)
        end = time.monotonic() + 180
        while time.monotonic() < end and not (_metric(mport, "iarl_learner_frames_received_total") or 0) > 0:
            time.sleep(0.5)
        f0, u0, t0 = (
            _metric(mport, "iarl_learner_frames_received_total") or 0.0,
            _metric(mport, "iarl_learner_update_seconds_total") or 0.0,
            time.monotonic(),
        )
        time.sleep(seconds)
        f1, u1, t1 = (
            _metric(mport, "iarl_learner_frames_received_total") or 0.0,
            _metric(mport, "iarl_learner_update_seconds_total") or 0.0,
            time.monotonic(),
        )
        return {
            "actors": n_actors,
            "frames_per_s": (f1 - f0) / (t1 - t0),
            "learner_update_share": (u1 - u0) / (t1 - t0),
            "window_s": t1 - t0,
        }
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


def run(args) -> dict:
    seconds = max(float(getattr(args, "seconds", 60.0)), 30.0)
    with tempfile.TemporaryDirectory(prefix="iarl-bench-cluster-") as tmp:
        rows = [_measure(n, seconds, iteration_frames=2000, epochs=4, log_dir=Path(tmp)) for n in (1, 2)]
    return {
        "window_s": seconds,
        "iteration_frames": 2000,
        "epochs": 4,
        "results": rows,
        "scaling_2_over_1": rows[1]["frames_per_s"] / max(rows[0]["frames_per_s"], 1e-9),
    }
