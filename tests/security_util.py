"""Helpers of the security tests (tests/test_security_access.py, tests/test_security_live.py): routers started
as `iarl up` starts them, logins, hand-made chunks, every process stopped by its PID."""

from __future__ import annotations

import argparse
import dataclasses
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
from cluster_util import Proc, free_port, sample_value, try_scrape, wait_port

from iarl.bench.transport import make_chunk
from iarl.wire import codec
from iarl.wire import session as wire
from services.secrets import ensure_cluster_secrets
from services.up import router_command

RUN = "sec"


@contextmanager
def processes():
    """A list to append Procs to; every one is stopped by PID on the way out."""
    procs: list[Proc] = []
    try:
        yield procs
    finally:
        for p in reversed(procs):
            p.stop(timeout=10)


@contextmanager
def sessions():
    opened: list = []
    try:
        yield opened
    finally:
        for s in opened:
            s.close()


def secure_router(tmp: Path, procs: list[Proc], actors: list[str], extra: list[str] | None = None):
    """A router started exactly as `iarl up` starts it (usrpwd + default-deny ACL), plus `extra` flags."""
    secrets = ensure_cluster_secrets(tmp / "secrets", RUN, actors)
    port = free_port()
    proto = "tls" if extra and "--tls-cert" in extra else "tcp"
    endpoint = f"{proto}/127.0.0.1:{port}"
    argv = router_command(argparse.Namespace(metrics_port=0), endpoint, secrets) + (extra or [])
    procs.append(Proc("router", argv, tmp))
    wait_port(port, 20, procs[-1])
    return secrets, endpoint


def login(endpoint: str, secrets, user: str, **kw):
    return wire.open_session(
        "client", [endpoint], connect_timeout_s=3.0, user=user, password=secrets.password(user), **kw
    )


def metric(port: int, name: str, **labels: str) -> float:
    return sample_value(try_scrape(port) or {}, name, **labels) or 0.0


def chunk(actor: str, seq: int, version: int = 0, seed: int = 0):
    return dataclasses.replace(make_chunk(seed=seed), actor=actor, seq=seq, episode=seq, version=version)


def mutated_chunk(actor: str, seq: int, name: str, value: float) -> bytes:
    """A chunk message with one value changed after encoding, as an attacker bypassing the codec would."""
    msg = msgpack.unpackb(codec.encode_chunk(chunk(actor, seq)), raw=False)
    obj = msg[name]
    a = np.frombuffer(obj["data"], obj["dtype"]).reshape(obj["shape"]).copy()
    a.flat[0] = value
    msg[name] = codec.encode_array(a)
    return msgpack.packb(msg, use_bin_type=True)


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0
