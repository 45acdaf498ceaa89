"""What every service shares: the standard flags, the Zenoh session, metrics, and shutdown on signals.

This is infrastructure, not a service: services still talk to each other over Zenoh only.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable

from iarl.process import die_with_parent  # noqa: F401  (re-exported for the services)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ServiceError(Exception):
    """A failure a user can act on: one line, exit code 2."""


def add_standard_args(p: argparse.ArgumentParser, metrics_default: int = 0) -> None:
    g = p.add_argument_group("cluster")
    g.add_argument(
        "--run", default="default", help="run name: every key lives under iarl/<run>/ (default: default)"
    )
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh router endpoint, repeatable (default: {DEFAULT_ENDPOINT})",
    )
    g.add_argument(
        "--mode",
        choices=("client", "peer"),
        default="client",
        help="Zenoh session mode (default: client of the router)",
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        help="seconds to reach the router before giving up (default: 10)",
    )
    g.add_argument(
        "--user",
        default=os.environ.get("IARL_ZENOH_USER"),
        help="Zenoh user name (usrpwd auth; env IARL_ZENOH_USER)",
    )
    g.add_argument(
        "--password",
        default=os.environ.get("IARL_ZENOH_PASSWORD"),
        help="Zenoh password (usrpwd auth; prefer env IARL_ZENOH_PASSWORD over the command line)",
    )
    g.add_argument(
        "--metrics-port",
        type=int,
        default=metrics_default,
        help=f"Prometheus /metrics port, 0 = off (default: {metrics_default})",
    )
    g.add_argument(
        "--log-level", default=os.environ.get("IARL_LOG", "INFO"), help="logging level (default: INFO)"
    )


def check_name(name: str, what: str) -> str:
    """A run/actor name from the command line: a bad one is the user's error, said in one line."""
    from iarl.wire import keys

    try:
        return keys.check_name(name, what)
    except ValueError as e:
        raise ServiceError(str(e)) from None


def setup_logging(level: str, name: str) -> logging.Logger:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    return logging.getLogger(name)


def open_zenoh(args: argparse.Namespace):
    from iarl.wire.session import SessionError, open_session

    connect = args.connect or [DEFAULT_ENDPOINT]
    try:
        return open_session(
            args.mode, connect, connect_timeout_s=args.connect_timeout, user=args.user, password=args.password
        )
    except (SessionError, ValueError) as e:
        raise ServiceError(str(e)) from None


def start_metrics(port: int) -> None:
    from iarl.metrics import MetricsPortInUse, start_metrics_server

    if port:
        try:
            start_metrics_server(port)
        except MetricsPortInUse as e:
            raise ServiceError(str(e)) from None


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: loops poll it and wind down cleanly."""
    stop = threading.Event()

    def handler(_signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def run_service(name: str, body: Callable[[threading.Event], int]) -> int:
    """Run `body(stop)`, turning ServiceError into one clear line and exit code 2."""
    stop = stop_on_signals()
    try:
        return body(stop)
    except ServiceError as e:
        print(f"iarl {name}: error: {e}", file=sys.stderr)
        return 2


def limit_threads(n: int) -> None:
    """Actors and the evaluator share two cores with the learner: keep torch to `n` threads."""
    import torch

    torch.set_num_threads(n)
    with contextlib.suppress(RuntimeError):  # only allowed before torch's first parallel work
        torch.set_num_interop_threads(1)
