"""`iarl router` and its TLS flags (issue 30): TLS settings beside a listener they would not secure (tcp/ with
--tls-cert served plaintext under a banner that said TLS) and a tls/ listener without a certificate exit 2 with one
line before anything listens; the combinations that work are accepted, and the banner says what is served. The
router runs as a real subprocess (`python -m iarl.cli router`), every wait is bounded and every process is killed by
its PID."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from cluster_util import kill_piped, read_line
from test_security_live import issue, make_ca

from iarl.wire import session as wire
from iarl.wire.session import SessionError

REPO = Path(__file__).resolve().parents[1]
# the router takes these from the environment too (compose sets them): a developer's shell must not leak in
TLS_ENV = ("IARL_ROUTER_TLS_CERT", "IARL_ROUTER_TLS_KEY", "IARL_TLS_CA", "IARL_MTLS", "IARL_USRPWD_FILE")
# a refused router exits within seconds; this bounds its imports (and .pyc compiles) on a busy machine
EXIT_S = 120.0
# pybullet prints this at import (C code, not a logger) wherever the CLI's imports reach the simulator
LIBRARY_BANNERS = ("pybullet build time:",)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("pki")
    ca = make_ca(d, "iarl-ca")
    cert, key = issue(d, ca, "router")
    client_cert, client_key = issue(d, ca, "client")
    return {
        "ca": str(ca[0]),
        "cert": str(cert),
        "key": str(key),
        "client_cert": str(client_cert),
        "client_key": str(client_key),
    }


def _spawn(args: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
    base = {k: v for k, v in os.environ.items() if k not in TLS_ENV}
    base["PYTHONPATH"] = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    return subprocess.Popen(
        [sys.executable, "-m", "iarl.cli", "router", *args],
        cwd=REPO,
        env=base | (env or {}),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _port() -> int:
    return wire.free_tcp_port()


# (id, flags ({cert} {key} {ca} {port} filled in), extra env, a phrase the one line must hold)
REFUSED = [
    (
        "tcp with cert and key",
        "--listen tcp/127.0.0.1:{port} --tls-cert {cert} --tls-key {key}",
        {},
        "tcp/127.0.0.1:{port} would serve plaintext",
    ),
    (
        "tcp with cert only",
        "--listen tcp/127.0.0.1:{port} --tls-cert {cert}",
        {},
        "would serve plaintext",
    ),
    (
        "tcp with mtls",
        "--listen tcp/127.0.0.1:{port} --tls-cert {cert} --tls-key {key} --tls-ca {ca} --mtls",
        {},
        "would serve plaintext",
    ),
    ("tcp with a ca only", "--listen tcp/127.0.0.1:{port} --tls-ca {ca}", {}, "--tls-ca"),
    ("tcp with mtls only", "--listen tcp/127.0.0.1:{port} --mtls", {}, "--mtls"),
    (
        "tcp with the cert from the environment",
        "--listen tcp/127.0.0.1:{port}",
        {"IARL_ROUTER_TLS_CERT": "{cert}", "IARL_ROUTER_TLS_KEY": "{key}"},
        "env IARL_ROUTER_TLS_CERT",
    ),
    (
        "tls beside tcp",
        "--listen tls/127.0.0.1:{port} --listen tcp/127.0.0.1:{port2} --tls-cert {cert} --tls-key {key}",
        {},
        "tcp/127.0.0.1:{port2} would serve plaintext",
    ),
    ("tls without a cert", "--listen tls/127.0.0.1:{port}", {}, "needs --tls-cert and --tls-key"),
    (
        "tls with a ca but no cert",
        "--listen tls/127.0.0.1:{port} --tls-ca {ca}",
        {},
        "needs --tls-cert and --tls-key",
    ),
    (
        "tls with a cert but no key",
        "--listen tls/127.0.0.1:{port} --tls-cert {cert}",
        {},
        "give --tls-cert and --tls-key together",
    ),
    (
        "tls with mtls but no ca",
        "--listen tls/127.0.0.1:{port} --tls-cert {cert} --tls-key {key} --mtls",
        {},
        "--mtls needs --tls-ca",
    ),
    (
        "tls with a missing cert file",
        "--listen tls/127.0.0.1:{port} --tls-cert /nonexistent/router.crt --tls-key {key}",
        {},
        "no such readable file",
    ),
]


def _argv(flags: str, values: dict[str, str]) -> list[str]:
    # split before filling in, so that a path with a space stays one argument
    return [a.format(**values) for a in flags.split()]


def _env(env: dict[str, str], values: dict[str, str]) -> dict[str, str]:
    return {k: v.format(**values) for k, v in env.items()}


@pytest.mark.parametrize(("flags", "env", "needle"), [r[1:] for r in REFUSED], ids=[r[0] for r in REFUSED])
def test_tls_settings_a_listener_would_not_honour_exit_2_with_one_line(pki, flags, env, needle) -> None:
    values = pki | {"port": str(_port()), "port2": str(_port())}
    p = _spawn(_argv(flags, values), _env(env, values))
    try:
        out, err = p.communicate(timeout=EXIT_S)
    finally:
        kill_piped(p)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(LIBRARY_BANNERS)]
    assert p.returncode == 2, (flags, out, err)
    assert len(lines) == 1 and needle.format(**values) in lines[0], (flags, err)
    assert "Traceback" not in err
    assert out == ""  # refused before it listened: no banner


# (id, flags, extra env, the banner's transport phrase, how a client connects: None (plain), "tls", "mtls")
ACCEPTED = [
    ("tcp without tls", "--listen tcp/127.0.0.1:{port}", {}, "(plaintext: traffic is not encrypted;", None),
    (
        "tls with cert and key",
        "--listen tls/127.0.0.1:{port} --tls-cert {cert} --tls-key {key}",
        {},
        "(TLS: encrypted, clients are not asked for a certificate;",
        "tls",
    ),
    (
        "tls with cert, key and a ca but no mtls",
        "--listen tls/127.0.0.1:{port} --tls-cert {cert} --tls-key {key} --tls-ca {ca}",
        {},
        "(TLS: encrypted, clients are not asked for a certificate;",
        "tls",
    ),
    (
        "tls with mtls",
        "--listen tls/127.0.0.1:{port} --tls-cert {cert} --tls-key {key} --tls-ca {ca} --mtls",
        {},
        "(mutual TLS: clients need a certificate signed by {ca};",
        "mtls",
    ),
    (
        "tls with the cert from the environment, as compose sets it",
        "--listen tls/127.0.0.1:{port}",
        {"IARL_ROUTER_TLS_CERT": "{cert}", "IARL_ROUTER_TLS_KEY": "{key}"},
        "(TLS: encrypted, clients are not asked for a certificate;",
        "tls",
    ),
]


@pytest.mark.parametrize(
    ("flags", "env", "banner", "client"), [r[1:] for r in ACCEPTED], ids=[r[0] for r in ACCEPTED]
)
def test_working_tls_combinations_are_served_as_the_banner_says(pki, flags, env, banner, client) -> None:
    port = _port()
    values = pki | {"port": str(port)}
    p = _spawn(_argv(flags, values), _env(env, values))
    sessions = []
    try:
        line = read_line(p.stdout, EXIT_S)
        assert line is not None and line.startswith(f"iarl router listening on {_argv(flags, values)[1]} "), (
            line,
            p.poll(),
        )
        assert banner.format(**values) in line and "INSECURE: no authentication" in line, line
        if client is None:
            sessions.append(wire.open_session("client", [f"tcp/127.0.0.1:{port}"], connect_timeout_s=5.0))
        else:
            tls = {"root_ca_certificate": pki["ca"]}
            if client == "mtls":
                tls |= {
                    "connect_certificate": pki["client_cert"],
                    "connect_private_key": pki["client_key"],
                    "enable_mtls": True,
                }
            ep = f"tls/127.0.0.1:{port}"
            sessions.append(wire.open_session("client", [ep], connect_timeout_s=5.0, tls=tls))
            # what it serves is TLS indeed: a plaintext session on the same port gets nowhere
            with pytest.raises(SessionError):
                sessions.append(wire.open_session("client", [f"tcp/127.0.0.1:{port}"], connect_timeout_s=2.0))
            if client == "mtls":  # and mutual: without a client certificate neither
                with pytest.raises(SessionError):
                    sessions.append(
                        wire.open_session(
                            "client", [ep], connect_timeout_s=2.0, tls={"root_ca_certificate": pki["ca"]}
                        )
                    )
        for s in sessions:
            s.close()
        sessions.clear()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=15) == 0
        rest = p.stderr.read()
        assert "Traceback" not in rest, rest
    finally:
        for s in sessions:
            s.close()
        kill_piped(p)
