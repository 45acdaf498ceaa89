"""iarl.process: the one way `iarl up`, `iarl bench cluster` and the tests start and stop `iarl` children."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from iarl.process import autogroup_nice, child_env, spawn_iarl, stop_children, wait_listening


def _python(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def test_child_env_is_unbuffered_one_openmp_thread_and_extra_wins() -> None:
    env = child_env({"OMP_NUM_THREADS": "3", "IARL_METRICS_HOST": "127.0.0.1"})
    assert env["PYTHONUNBUFFERED"] == "1" and env["OMP_NUM_THREADS"] == "3"
    assert env["IARL_METRICS_HOST"] == "127.0.0.1"
    assert child_env()["OMP_NUM_THREADS"] == "1"


def test_spawn_iarl_appends_to_its_log_in_its_own_session(tmp_path: Path) -> None:
    log = tmp_path / "help.log"
    log.write_text("earlier run\n")
    proc = spawn_iarl(["--help"], log)
    assert proc.wait(timeout=60) == 0
    text = log.read_text()
    assert text.startswith("earlier run\n") and "usage: iarl" in text  # appended, stdout captured
    assert proc.args[:3] == [sys.executable, "-m", "iarl.cli"]
    other = spawn_iarl(["--help"], log, module="services.router.main")
    assert other.wait(timeout=60) == 0 and other.args[:3] == [sys.executable, "-m", "services.router.main"]


def test_stop_children_terminates_then_kills_a_child_that_ignores_sigterm() -> None:
    polite = _python("import time; print('ready', flush=True); time.sleep(60)")
    stubborn = _python(
        "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); "
        "time.sleep(60)"
    )
    for p in (polite, stubborn):
        assert p.stdout.readline().strip() == "ready"  # its handler is in place before the signal
    t0 = time.monotonic()
    codes = stop_children([polite, stubborn], grace_s=1.0)
    assert codes == [-signal.SIGTERM, -signal.SIGKILL]
    assert time.monotonic() - t0 < 10  # one deadline for all, not one per child
    assert stop_children([polite], grace_s=1.0) == [-signal.SIGTERM]  # an exited child is left as it is
    for p in (polite, stubborn):
        p.stdout.close()


def test_wait_listening_gives_up_when_the_child_exits() -> None:
    gone = _python("pass")
    gone.wait(timeout=30)
    t0 = time.monotonic()
    assert not wait_listening(1, 10.0, gone)  # port 1: nothing listens
    assert time.monotonic() - t0 < 1.0
    gone.stdout.close()


_REPORT_PRIORITY = (
    "import os, sys; from iarl.process import autogroup_nice, lower_priority;"
    "held = lower_priority(int(sys.argv[1]));"
    "print(held, os.getpriority(os.PRIO_PROCESS, 0), autogroup_nice())"
)


def _autogroups_on() -> bool:
    return autogroup_nice() is not None


def _report(nice: int, own_session: bool) -> tuple[str, int, str]:
    out = subprocess.run(
        [sys.executable, "-c", _REPORT_PRIORITY, str(nice)],
        capture_output=True,
        text=True,
        timeout=30,
        start_new_session=own_session,
        check=True,
    ).stdout.split()
    return out[0], int(out[1]), out[2]


def test_lower_priority_in_its_own_session_lowers_its_autogroup_too() -> None:
    base = os.getpriority(os.PRIO_PROCESS, 0)
    held, nice, group_nice = _report(7, own_session=True)
    assert held == "True"
    assert nice == min(19, base + 7)
    if _autogroups_on():
        assert group_nice == "7"  # else plain nice would not order it against the learner's session


def test_lower_priority_outside_its_own_session_leaves_the_callers_autogroup() -> None:
    if not _autogroups_on():
        pytest.skip("no scheduler autogroups here: plain nice is the whole story")
    before = str(autogroup_nice())
    held, _, group_nice = _report(7, own_session=False)
    assert held == "False"  # the evaluator warns that its share is not the stated one
    assert group_nice == before  # the caller's (this test's) session keeps its priority


def test_autogroup_nice_reads_the_kernels_line_and_is_none_for_an_empty_or_odd_file(tmp_path: Path) -> None:
    group = tmp_path / "autogroup"
    group.write_text("/autogroup-1837 nice 4\n")
    enabled = autogroup_nice(group) is not None  # None only where the kernel switched autogroups off
    if enabled:
        assert autogroup_nice(group) == 4
    for odd in ("", "/autogroup-1837\n", "/autogroup-1837 nice x\n"):
        group.write_text(odd)
        assert autogroup_nice(group) is None  # a sandbox's empty file means plain nice, not a crash
    assert autogroup_nice(tmp_path / "missing") is None
