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

from iarl.wire.keys import drone_count  # noqa: F401  (the --envs type of iarl actor and iarl up)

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
        "--password-file",
        metavar="PATH",
        default=os.environ.get("IARL_ZENOH_PASSWORD_FILE") or None,
        help="read the Zenoh password from this file (mode 0600; iarl up writes <run-dir>/secrets/<user>.pw; "
        "env IARL_ZENOH_PASSWORD_FILE): keeps it off the command line",
    )
    g.add_argument(
        "--tls-ca",
        metavar="PATH",
        default=os.environ.get("IARL_TLS_CA") or None,
        help="root CA (PEM) that signed the router's certificate, for tls/ endpoints (env IARL_TLS_CA)",
    )
    g.add_argument(
        "--tls-cert",
        metavar="PATH",
        default=os.environ.get("IARL_TLS_CERT") or None,
        help="this service's client certificate (PEM), for a router that requires mTLS (env IARL_TLS_CERT)",
    )
    g.add_argument(
        "--tls-key",
        metavar="PATH",
        default=os.environ.get("IARL_TLS_KEY") or None,
        help="private key (PEM) of --tls-cert (env IARL_TLS_KEY)",
    )
    g.add_argument(
        "--metrics-port",
        type=int,
        default=metrics_default,
        help=f"Prometheus /metrics port, 0 = off (default: {metrics_default})",
    )
    g.add_argument(
        "--metrics-host",
        default=os.environ.get("IARL_METRICS_HOST", "0.0.0.0"),
        help="address /metrics binds (default: 0.0.0.0 for a scraper in another container; iarl up: 127.0.0.1)",
    )
    g.add_argument(
        "--log-level", default=os.environ.get("IARL_LOG", "INFO"), help="logging level (default: INFO)"
    )


def recorded_args(args: argparse.Namespace) -> dict:
    """The flags of a run as written into its config.json or study.json: values only, not the callables a
    caller hands along (a study's status prefix), private entries, nor the verb (`iarl up --config` takes the
    record back as flags)."""
    return {k: v for k, v in vars(args).items() if not callable(v) and not k.startswith("_") and k != "verb"}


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


def read_secret(path: str, what: str) -> str:
    """The first line of a secret file; a missing or empty one is the user's error, in one line."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.readline().strip()
    except OSError as e:
        raise ServiceError(f"cannot read the {what} file {path} ({e.strerror})") from None
    if not text:
        raise ServiceError(f"the {what} file {path} is empty")
    return text


def tls_settings(args: argparse.Namespace) -> dict:
    """transport/link/tls settings from --tls-ca/--tls-cert/--tls-key; every named file must be readable."""
    ca, cert, key = (getattr(args, n, None) for n in ("tls_ca", "tls_cert", "tls_key"))
    for flag, path in (("--tls-ca", ca), ("--tls-cert", cert), ("--tls-key", key)):
        if path and not os.access(path, os.R_OK):
            raise ServiceError(f"{flag} {path}: no such readable file")
    if bool(cert) != bool(key):
        raise ServiceError("give --tls-cert and --tls-key together (mTLS needs both)")
    tls: dict = {}
    if ca:
        tls["root_ca_certificate"] = os.path.abspath(ca)
    if cert:
        tls |= {
            "connect_certificate": os.path.abspath(cert),
            "connect_private_key": os.path.abspath(key),
            "enable_mtls": True,
        }
    return tls


def open_zenoh(args: argparse.Namespace):
    from iarl.wire.session import SessionError, open_session

    connect = args.connect or [DEFAULT_ENDPOINT]
    password = args.password
    if getattr(args, "password_file", None):
        password = read_secret(args.password_file, "password")
    if any(ep.startswith(("tls/", "quic/")) for ep in connect) and not getattr(args, "tls_ca", None):
        raise ServiceError(
            "a tls/ endpoint needs --tls-ca: the CA (PEM) that signed the router's certificate"
        )
    try:
        return open_session(
            args.mode,
            connect,
            connect_timeout_s=args.connect_timeout,
            user=args.user,
            password=password,
            tls=tls_settings(args) or None,
        )
    except (SessionError, ValueError) as e:
        raise ServiceError(str(e)) from None


def weights_client(
    session, run: str, shapes: dict, rejects, stop: threading.Event, *, learner_key=None, **kw
):
    """The one weights client of every follower; a bad --learner-key file is the user's error, in one line."""
    from iarl.wire.signing import KeyFileError
    from iarl.wire.weights_client import WeightsClient, load_verifier

    try:
        verifier = load_verifier(learner_key)
    except KeyFileError as e:
        raise ServiceError(str(e)) from None
    return WeightsClient(session, run, shapes, rejects, stop, verifier=verifier, **kw)


def fetch_weights(client, wait_s: float):
    """`client.fetch(wait_s)`, its WeightsUnavailable turned into the service's one-line error."""
    from iarl.wire.weights_client import WeightsUnavailable

    try:
        return client.fetch(wait_s)
    except WeightsUnavailable as e:
        raise ServiceError(str(e)) from None


def start_metrics(port: int, host: str | None = None) -> None:
    """Serve /metrics on `host:port` (port 0: off). The host defaults to env IARL_METRICS_HOST, else every
    interface (a scraper in another container); `iarl up` sets 127.0.0.1 for its children."""
    from iarl.metrics import MetricsPortInUse, start_metrics_server

    host = host or os.environ.get("IARL_METRICS_HOST", "0.0.0.0")
    if port:
        try:
            start_metrics_server(port, addr=host)
        except MetricsPortInUse as e:
            raise ServiceError(str(e)) from None


class StopEvent(threading.Event):
    """Set by the first SIGINT or SIGTERM: loops poll it and wind down cleanly. `now` is set too by SIGTERM or
    by a second SIGINT: a service that winds down in stages (`iarl up` lets its evaluator finish the tests it
    owes after a Ctrl-C) skips to the end then, as a supervisor's SIGTERM expects."""

    def __init__(self) -> None:
        super().__init__()
        self.now = threading.Event()


def stop_now(stop: threading.Event) -> bool:
    """Whether a stop asks for no staged wind-down (SIGTERM, a second Ctrl-C, or a plain Event that is set)."""
    now = getattr(stop, "now", None)
    return stop.is_set() if now is None else now.is_set()


def stop_on_signals() -> StopEvent:
    """A StopEvent set by SIGINT or SIGTERM."""
    stop = StopEvent()

    def handler(signum, _frame) -> None:
        if signum == signal.SIGTERM or stop.is_set():
            stop.now.set()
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


def sim_from_flags(pairs: list[str] | None):
    """The SimConfig of `--sim FIELD=VALUE` flags; an unknown field is one clear ServiceError."""
    from iarl.config import sim_config

    try:
        return sim_config(pairs)
    except ValueError as e:
        raise ServiceError(str(e)) from None


def add_sim_flag(p) -> None:
    """`--sim FIELD=VALUE`, repeatable: the simulated world every service of a run must share."""
    p.add_argument(
        "--sim",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="SimConfig override shared by the run's actors and evaluator (e.g. goal_feature=route)",
    )


def add_pair_key_flag(p, side: str) -> None:
    """`--pair-key FILE`: the key an actor shares with its expert service (iarl.wire.pair_key)."""
    p.add_argument(
        "--pair-key",
        metavar="FILE",
        help=f"the key this {side} shares with its "
        + (
            "expert service: every query is tagged with it"
            if side == "actor"
            else "actor: untagged queries are refused"
        )
        + " (`iarl up` and the image's actor pair make one per actor; default: none, any session of the actor's "
        "login is answered)",
    )


def pair_key_from_flag(args: argparse.Namespace) -> bytes | None:
    """The --pair-key file's key, None without one; a bad file is the user's error, said in one line."""
    from iarl.wire.pair_key import PairKeyError, load_pair_key

    if not getattr(args, "pair_key", None):
        return None
    try:
        return load_pair_key(args.pair_key)
    except PairKeyError as e:
        raise ServiceError(str(e)) from None


def add_config_flag(p) -> None:
    """`--config FILE`: flags from a TOML, YAML or JSON file (a run's config.json too), typed ones win
    (iarl/config_file.py; `iarl` expands it before parsing)."""
    p.add_argument(
        "--config",
        metavar="FILE",
        help="flags from a TOML, YAML or JSON file, e.g. a run's config.json (flags typed here win)",
    )


def add_split_flag(p, who: str = "the tests") -> None:
    """`--split test|validation` (iarl.sim.scenarios.subset): which 10 scenes `who` fly."""
    p.add_argument(
        "--split",
        choices=("test", "validation"),
        default="test",
        help=f"the scenes {who} fly: the paper's 10 test scenes (90..99, for the report) or the 10 validation "
        "scenes held out from training (80..89, for every choice: hyperparameters, deviations, checkpoints); "
        "default: test",
    )


def add_eval_policy_flag(p, who: str = "the tests") -> None:
    """`--eval-policy auto|sample|mean` (iarl.algorithms.policy_mode): how `who` fly pi_theta."""
    p.add_argument(
        "--eval-policy",
        choices=("auto", "sample", "mean"),
        default="auto",
        help=f"how {who} fly pi_theta: sample its Gaussian as in training, or its mean action; auto (default): as "
        "the algorithm's actors fly it (the mean for SL and DAgger, whose pi_theta is the regressor; samples "
        "otherwise)",
    )
