"""Starting real `iarl` processes on loopback for integration tests: every wait bounded, every process
stopped by its PID."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from iarl.process import die_with_parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proc:
    """One `python -m iarl.cli ...` child with its log in `log_dir`."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict | None = None) -> None:
        self.name, self.argv = name, argv
        self.log = log_dir / f"{name}.log"
        self._f = self.log.open("ab")
        child_env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", **(env or {}))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "iarl.cli", *argv],
            stdout=self._f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=child_env,
            start_new_session=True,
            preexec_fn=die_with_parent,
        )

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
        if self.alive():
            os.kill(self.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
        self._f.close()
        return self.proc.returncode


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
    def up() -> bool:
        if not proc.alive():
            raise AssertionError(f"{proc.name} exited with {proc.proc.returncode}:\n{proc.text()[-3000:]}")
        with socket.socket() as s:
            s.settimeout(0.2)
            return s.connect_ex(("127.0.0.1", port)) == 0

    wait_for(up, timeout, f"port {port}", [proc])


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
