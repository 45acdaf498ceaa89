"""services.common.stop_on_signals: a first Ctrl-C asks a staged wind-down, SIGTERM or a second Ctrl-C asks to
stop now (`iarl up` drains its evaluator only in the first case)."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from services.common import stop_now, stop_on_signals


@pytest.fixture
def restored_handlers():
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def _deliver(signum: int) -> None:
    os.kill(os.getpid(), signum)
    time.sleep(0.05)  # the handler runs on the main thread at the next bytecode boundary


def test_first_ctrl_c_stops_in_stages_and_a_second_stops_now(restored_handlers) -> None:
    stop = stop_on_signals()
    assert not stop.is_set() and not stop_now(stop)
    _deliver(signal.SIGINT)
    assert stop.is_set() and not stop_now(stop)
    _deliver(signal.SIGINT)
    assert stop_now(stop)


def test_sigterm_stops_now_at_once(restored_handlers) -> None:
    stop = stop_on_signals()
    _deliver(signal.SIGTERM)
    assert stop.is_set() and stop_now(stop)


def test_a_plain_event_that_is_set_means_now() -> None:
    stop = threading.Event()
    assert not stop_now(stop)
    stop.set()
    assert stop_now(stop)
