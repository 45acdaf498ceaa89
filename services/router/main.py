"""`iarl router`: the Zenoh router every service of a run connects to, run from Python.

    python -m services.router.main --listen tcp/127.0.0.1:7447

It prints one line once it listens, saying what it serves (TLS, mutual TLS or plaintext) and whether it
authenticates, serves until SIGINT or SIGTERM, then closes and exits 0. A bad flag, a port in use or an unreadable
user/password file prints one line and exits 2, before anything listens; so do TLS settings beside a listener they
would not secure (a tcp/ endpoint with --tls-cert serves plaintext), and a tls/ endpoint without a certificate.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import signal
import sys
import threading
import time

from iarl import metrics
from iarl.wire import session as wire

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
TLS_SCHEMES = ("tls/", "quic/")  # the endpoints Zenoh's transport/link/tls settings apply to
EXIT_USAGE = 2


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The router's flags, added to `parser` (e.g. the `iarl router` subparser) or to a new parser."""
    if parser is None:
        parser = argparse.ArgumentParser(
            prog="iarl router",
            description="Run the Zenoh router that the learner, actors, experts and evaluator of a run connect to.",
        )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to accept sessions on, e.g. {DEFAULT_LISTEN} (the default) or tcp/0.0.0.0:7447 to accept "
        "other machines; repeat for several",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to join (retried in the background until it answers); repeatable",
    )
    parser.add_argument(
        "--usrpwd-file",
        metavar="PATH",
        default=os.environ.get("IARL_USRPWD_FILE") or None,
        help="require user/password authentication: a file of user:password lines; sessions then need "
        "--user and --password",
    )
    parser.add_argument(
        "--learner-user",
        action="append",
        default=[],
        metavar="USER",
        help="with --usrpwd-file: only this user may publish weights (iarl/*/weights and weights/latest); "
        "repeatable",
    )
    parser.add_argument(
        "--acl-file",
        metavar="PATH",
        default=os.environ.get("IARL_ACL_FILE") or None,
        help="a JSON5 file holding a zenoh access_control section, for rules beyond --learner-user",
    )
    # env defaults, so that a compose file can switch these on without changing the command
    parser.add_argument(
        "--tls-cert",
        metavar="PATH",
        default=os.environ.get("IARL_ROUTER_TLS_CERT") or None,
        help="certificate (PEM) for tls/ listen endpoints (env IARL_ROUTER_TLS_CERT)",
    )
    parser.add_argument(
        "--tls-key",
        metavar="PATH",
        default=os.environ.get("IARL_ROUTER_TLS_KEY") or None,
        help="private key (PEM) of --tls-cert (env IARL_ROUTER_TLS_KEY)",
    )
    parser.add_argument(
        "--tls-ca",
        metavar="PATH",
        default=os.environ.get("IARL_TLS_CA") or None,
        help="with --mtls: the CA (PEM) whose certificates clients must present (env IARL_TLS_CA)",
    )
    parser.add_argument(
        "--mtls",
        action="store_true",
        default=os.environ.get("IARL_MTLS", "") not in ("", "0"),
        help="require every TLS client to present a certificate signed by --tls-ca (mutual TLS; env IARL_MTLS=1)",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="allow listening on a non-loopback address without --usrpwd-file: anyone who reaches the port may "
        "then publish weights, answer as an expert and forge chunks",
    )
    parser.add_argument(
        "--metrics-port",
        type=int,
        default=0,
        metavar="PORT",
        help="serve Prometheus metrics on this port (0, the default: off)",
    )
    parser.add_argument(
        "--metrics-host",
        default="0.0.0.0",
        help="address the metrics endpoint binds (default: 0.0.0.0; iarl up: 127.0.0.1)",
    )
    parser.add_argument(
        "--log-level",
        default="warning",
        choices=("debug", "info", "warning", "error"),
        help="Python log level",
    )
    return parser


def is_loopback(endpoint: str) -> bool:
    """Whether a listen endpoint accepts connections from this machine only (127.0.0.0/8, ::1, localhost)."""
    if endpoint.startswith("unixsock-stream/"):
        return True
    host = endpoint.split("/", 1)[1].split("?", 1)[0].split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


def _tls_flags(args: argparse.Namespace) -> list[tuple[str, object]]:
    """(label, value) of each TLS setting; the label names the env variable too, since compose sets them so."""
    return [
        ("--tls-cert (env IARL_ROUTER_TLS_CERT)", args.tls_cert),
        ("--tls-key (env IARL_ROUTER_TLS_KEY)", args.tls_key),
        ("--tls-ca (env IARL_TLS_CA)", args.tls_ca),
        ("--mtls (env IARL_MTLS)", args.mtls),
    ]


def transport_label(args: argparse.Namespace, kw: dict) -> str:
    """What the listeners serve, for the banner: said from the settings actually passed to Zenoh."""
    if "tls" not in kw:
        return "plaintext: traffic is not encrypted"
    if kw["tls"].get("enable_mtls"):
        return f"mutual TLS: clients need a certificate signed by {args.tls_ca}"
    return "TLS: encrypted, clients are not asked for a certificate"


def _config(args: argparse.Namespace) -> dict:
    """Keyword arguments of wire.open_session from the flags; ValueError with one line when they are wrong."""
    listen = args.listen or [DEFAULT_LISTEN]
    for ep in listen:
        wire.check_endpoint(ep)
        if ep.rsplit(":", 1)[-1] == "0":
            raise ValueError(f"{ep}: give the router an explicit port, the other services need to know it")
    # Zenoh applies the TLS settings to tls/ and quic/ links only: with a tcp/ (or any other) listener beside
    # them the router would serve that one in plaintext while the operator believes it encrypted. Refuse.
    tls_given = [label for label, value in _tls_flags(args) if value]
    plain = [ep for ep in listen if not ep.startswith(TLS_SCHEMES)]
    if tls_given and plain:
        rest = plain[0].split("/", 1)[1]
        raise ValueError(
            f"{', '.join(tls_given)} given, but {plain[0]} would serve plaintext (TLS applies to tls/ and "
            f"quic/ endpoints only): listen on tls/{rest} instead, or drop the TLS settings"
        )
    exposed = [ep for ep in listen if not is_loopback(ep)]
    if exposed and not args.usrpwd_file and not args.insecure:
        raise ValueError(
            f"refusing to listen on {', '.join(exposed)} without authentication: pass --usrpwd-file (and an "
            "--acl-file; `iarl up` makes both), or --insecure to accept anyone who reaches the port"
        )
    for flag, path in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key), ("--tls-ca", args.tls_ca)):
        if path and not os.access(path, os.R_OK):
            raise ValueError(f"{flag} {path}: no such readable file")
    kw: dict = {"listen": listen, "connect": list(args.connect)}
    if args.usrpwd_file:
        kw["usrpwd_file"] = args.usrpwd_file
    if args.learner_user:
        if not args.usrpwd_file:
            raise ValueError("--learner-user needs --usrpwd-file: users are told apart by their login")
        if args.acl_file:
            raise ValueError("use --learner-user or --acl-file, not both")
        kw["access_control"] = wire.learner_only_weights_acl(
            args.learner_user, wire.usrpwd_users(args.usrpwd_file)
        )
    elif args.acl_file:
        try:
            with open(args.acl_file, encoding="utf-8") as f:
                kw["access_control"] = f.read()
        except OSError as e:
            raise ValueError(f"cannot read --acl-file {args.acl_file}: {e.strerror}") from None
    if bool(args.tls_cert) != bool(args.tls_key):
        raise ValueError("give --tls-cert and --tls-key together")
    if args.tls_cert:
        kw["tls"] = {
            "listen_certificate": os.path.abspath(args.tls_cert),
            "listen_private_key": os.path.abspath(args.tls_key),
        }
        if args.mtls:
            if not args.tls_ca:
                raise ValueError("--mtls needs --tls-ca: the CA that signed the clients' certificates")
            kw["tls"] |= {"root_ca_certificate": os.path.abspath(args.tls_ca), "enable_mtls": True}
    elif any(ep.startswith(TLS_SCHEMES) for ep in listen):
        raise ValueError("a tls/ or quic/ listen endpoint needs --tls-cert and --tls-key")
    elif args.mtls:
        raise ValueError("--mtls needs a tls/ listen endpoint with --tls-cert and --tls-key")
    return kw


def run(args: argparse.Namespace) -> int:
    """Run the router with parsed flags; return the exit code."""
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        kw = _config(args)
        session = wire.open_session("router", **kw)
    except (ValueError, wire.SessionError) as e:
        print(e, file=sys.stderr, flush=True)
        return EXIT_USAGE
    try:
        try:
            metrics.start_metrics_server(args.metrics_port, addr=args.metrics_host)
        except (ValueError, metrics.MetricsPortInUse) as e:
            print(e, file=sys.stderr, flush=True)
            return EXIT_USAGE
        sessions = metrics.gauge("iarl_router_sessions", "Sessions connected to this router", ("whatami",))
        metrics.gauge("iarl_router_start_time_seconds", "when the router started, Unix time").set(time.time())

        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
        security = "usrpwd authentication" if args.usrpwd_file else "INSECURE: no authentication"
        if args.usrpwd_file and "access_control" not in kw:
            security += ", no access control"
        print(
            f"iarl router listening on {', '.join(kw['listen'])} ({transport_label(args, kw)}; {security}; "
            f"zenoh id {session.zid()})",
            flush=True,
        )
        while not stop.wait(1.0):
            counts = {"client": 0, "peer": 0, "router": 0}
            for t in session.info.transports():
                w = str(t.whatami).lower()
                counts[w] = counts.get(w, 0) + 1
            for w, n in counts.items():
                sessions.labels(whatami=w).set(n)
        return 0
    finally:
        session.close()
        metrics.stop_metrics_server()


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
