"""Starting real `iarl` processes on loopback for integration tests: every wait bounded, every process
stopped by its PID."""

from __future__ import annotations

import os
import signal
import socket
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from iarl.process import spawn_iarl, stop_children, wait_listening


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proc:
    """One `python -m iarl.cli ...` child with its log in `log_dir`, started as `iarl up` starts its own
    (iarl.process.spawn_iarl); `env` is added to the child's environment."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None) -> None:
        self.name, self.argv = name, argv
        self.log = log_dir / f"{name}.log"
        self.proc = spawn_iarl(argv, self.log, env)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def kill(self) -> None:
        """SIGKILL, as a crash would."""
        if self.alive():
            os.kill(self.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self, timeout: float = 15.0) -> int:
        """SIGTERM, then SIGKILL past `timeout`; returns the exit code."""
        return stop_children([self.proc], timeout)[0]


def wait_for(
    predicate: Callable[[], object],
    timeout: float,
    what: str,
    procs: list[Proc] | None = None,
    every: float = 0.25,
):
    """Poll `predicate` until truthy (returned) or fail after `timeout` s with the tails of the logs."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    tails = "\n".join(f"--- {p.name} ---\n" + "\n".join(p.text().splitlines()[-15:]) for p in procs or [])
    raise AssertionError(f"timed out after {timeout:.0f}s waiting for {what}\n{tails}")


def wait_port(port: int, timeout: float, proc: Proc) -> None:
    """Wait until `proc` listens on `port`; fail with its log if it exits first or `timeout` passes."""
    if wait_listening(port, timeout, proc.proc):
        return
    if not proc.alive():
        raise AssertionError(f"{proc.name} exited with {proc.proc.returncode}:\n{proc.text()[-3000:]}")
    tail = "\n".join(proc.text().splitlines()[-15:])
    raise AssertionError(
        f"timed out after {timeout:.0f}s waiting for port {port}\n--- {proc.name} ---\n{tail}"
    )


def scrape(port: int) -> dict[str, list]:
    """{metric family name: [samples]} from a /metrics endpoint, parsed by prometheus_client's parser."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        text = r.read().decode()
    return {fam.name: fam.samples for fam in text_string_to_metric_families(text)}


def sample_value(samples: dict[str, list], name: str, **labels: str) -> float | None:
    """The value of the first sample called `name` (or `name` + a counter suffix) with these labels."""
    for fam in samples.values():
        for s in fam:
            if s.name in (name, name + "_total") and all(s.labels.get(k) == v for k, v in labels.items()):
                return float(s.value)
    return None


def try_scrape(port: int) -> dict[str, list] | None:
    try:
        return scrape(port)
    except OSError:
        return None


def granting_learner_argv(run_dir: Path, common: list[str]) -> list[str]:
    """A DAgger learner that grants frames and never updates (its first refit is 100,000 frames away): what a
    test of the actors' side needs from a learner."""
    return ["learner", "--algo", "dagger", "--preset", "smoke", "--iteration-frames", "100000",
            "--total-frames", "10000000", "--run-dir", str(run_dir), "--threads", "1", *common]  # fmt: skip


def run_smoke_up(
    tmp_path: Path, flags: list[str], timeout: float = 420.0
) -> tuple[Path, list[dict], list[dict]]:
    """`iarl up --preset smoke` with `flags` (1,500 frames in iterations of 500, one test scene) to its end, as a
    user runs it: its run folder, its versions.jsonl and its episodes.jsonl; fails with the log's tail."""
    import json

    port = free_port()
    run = f"up-{port}"
    argv = ["up", "--preset", "smoke", *flags, "--total-frames", "1500", "--iteration-frames", "500"]
    argv += ["--eval-scenes", "1", "--port", str(port), "--runs-dir", str(tmp_path), "--run", run, "--quiet"]
    up = Proc("up", argv, tmp_path)
    try:
        rc = up.proc.wait(timeout=timeout)
    finally:
        up.stop()
    assert rc == 0, up.text()[-3000:]
    run_dir = tmp_path / run

    def lines(name: str) -> list[dict]:
        return [json.loads(line) for line in (run_dir / name).read_text().splitlines()]

    return run_dir, lines("versions.jsonl"), lines("episodes.jsonl")


def read_line(stream, timeout_s: float) -> str | None:
    """One line from a child's pipe, or None after `timeout_s` (a thread does the blocking read)."""
    import queue
    import threading

    out: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: out.put(stream.readline()), daemon=True).start()
    try:
        return out.get(timeout=timeout_s)
    except queue.Empty:
        return None


def kill_piped(proc) -> None:
    """SIGKILL a child started with pipes (a subprocess.Popen), wait for it and close its pipes."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()
