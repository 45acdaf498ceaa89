"""Child-process hygiene and layout shared by everything that starts `iarl` processes.

`iarl up`, `iarl bench cluster` and the integration tests start services one way (`spawn_iarl`), wait for a
port one way (`wait_listening`) and stop them one way (`stop_children`): a child started by any of them gets
the same environment, log, session and death with its parent.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path


def die_with_parent() -> None:
    """For a child's `preexec_fn`: the kernel sends it SIGTERM if its parent dies, even by SIGKILL, so an
    orchestrator that is killed outright still leaves no process behind (Linux; elsewhere a no-op)."""
    import ctypes

    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def learner_threads(actors: int, cores: int | None = None) -> int:
    """Torch threads for the learner: every core, up to 8 (more stop paying for this model).

    With flow control (iarl.flow) the actors are idle while the learner updates, so the update may use the
    whole machine; `actors` is kept for callers that size it per cluster. The evaluator runs at a lower
    priority (its share is a stated choice: docs/architecture.md, "Cores").
    """
    del actors
    cores = cores or os.cpu_count() or 1
    return max(1, min(8, cores))


AUTOGROUP_ENABLED = Path("/proc/sys/kernel/sched_autogroup_enabled")
SELF_AUTOGROUP = Path("/proc/self/autogroup")


def autogroup_nice(autogroup: Path = SELF_AUTOGROUP) -> int | None:
    """The nice value of this process's scheduler autogroup, or None where the scheduler has no usable ones.

    The file reads `/autogroup-N nice K`. Some kernels and sandboxes (containers, CI runners) have the file but
    leave it empty or unwritable, and some have autogroups switched off: all of those are None, so a caller
    falls back to plain nice.
    """
    if AUTOGROUP_ENABLED.exists() and AUTOGROUP_ENABLED.read_text().strip() == "0":
        return None
    try:
        fields = autogroup.read_text().split()
    except OSError:
        return None
    if len(fields) != 3 or fields[1] != "nice":
        return None
    try:
        return int(fields[2])
    except ValueError:
        return None


def lower_priority(nice: int, autogroup: Path = SELF_AUTOGROUP) -> bool:
    """Run this process `nice` steps below its peers, and say whether the scheduler will honour it.

    Under Linux's scheduler autogroups (`/proc/sys/kernel/sched_autogroup_enabled` = 1, most distributions'
    default) CPU time is shared between sessions first and nice orders processes only within a session. Each
    `iarl up` child has its own session (`spawn_iarl`), so `os.nice` alone would leave the evaluator an equal
    share with the learner. A session leader therefore also lowers its autogroup, which holds only itself. A
    process that is not a session leader (a user's shell started it) leaves the autogroup alone: lowering it
    would lower the user's whole terminal. Returns True when the lower priority holds across sessions.
    """
    if nice <= 0:
        return False
    os.nice(nice)
    if autogroup_nice(autogroup) is None:
        return True  # no usable autogroups: plain nice already orders it against every process
    if os.getsid(0) != os.getpid():
        return False
    try:
        autogroup.write_text(f"{nice}\n")  # raising it needs no privilege; lowering it would
    except OSError:
        return False
    return True


def cpu_seconds(pid: int) -> float:
    """CPU seconds (user + system, all threads) a process has used so far; 0 where /proc is absent."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def child_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """A child's environment: this process's, unbuffered output (its log is read while it runs), one OpenMP
    thread (each service sets its own torch threads; OpenMP's default of every core oversubscribes a small
    machine running a cluster), then `extra`, which wins."""
    return {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", **(extra or {})}


def spawn_iarl(
    argv: Sequence[str], log: Path, env: Mapping[str, str] | None = None, module: str = "iarl.cli"
) -> subprocess.Popen:
    """`python -m iarl.cli ARGV` (or another of the project's modules) as a child, stdout and stderr appended
    to `log`, stdin closed, environment `child_env(env)`.

    Its own session, so a Ctrl-C at the terminal reaches the parent only, which then stops its children in
    its own order; `die_with_parent`, so none outlives a parent killed outright. The parent closes its copy of
    the log at once: the child holds its own.
    """
    with Path(log).open("ab") as f:
        return subprocess.Popen(
            [sys.executable, "-m", module, *argv],
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=child_env(env),
            start_new_session=True,
            preexec_fn=die_with_parent,
        )


def wait_listening(port: int, deadline_s: float, proc: subprocess.Popen) -> bool:
    """True once something accepts on 127.0.0.1:`port`; False if `proc` exits first or `deadline_s` passes."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            return False
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


def stop_children(procs: Sequence[subprocess.Popen], grace_s: float) -> list[int]:
    """SIGTERM every child still running, all at once (so they shut down side by side), wait for them until
    one deadline `grace_s` away, SIGKILL any left; returns their exit codes, in order.

    Signals go through each Popen, i.e. to that PID, never to a name. A service winds down on SIGTERM
    (services.common.stop_on_signals); SIGKILL is for one that hangs.
    """
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    end = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)
    return [p.returncode for p in procs]
