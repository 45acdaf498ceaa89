"""Shared by the tests of the real-drone path (test_mavsdk_*.py): children started as `python -m <module>`
(ModProc), the test's own Zenoh client that decodes every chunk, ack and telemetry message of the run (Tap), the
cluster a module's `cluster` fixture starts (a router and a learner on 127.0.0.1, mavsdk_cluster), an emulator
(`iarl sitl`) and its MAVSDK actor started together (start_flight) or one at a time (sitl_proc, actor_proc), and
reading the emulator's record (read_record, mode_events, setpoints).
"""

from __future__ import annotations

import collections
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from cluster_util import Proc, free_port, wait_port

RUN = "mavtest"
ITERATION = 100  # learner frames per iteration: a version every ~10 s of one actor's flight


class ModProc(Proc):
    """A `python -m <module> ...` child (Proc starts `python -m iarl.cli`)."""

    def __init__(self, name: str, module: str, argv: list[str], log_dir: Path) -> None:
        self.name, self.argv = name, argv
        self.log = log_dir / f"{name}.log"
        self._f = self.log.open("ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *argv],
            stdout=self._f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def read_record(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    lines = path.read_text().splitlines()
    return [json.loads(ln) for ln in lines if ln.endswith("}")]  # the last line may be half written


class Tap:
    """The test's own Zenoh client: every chunk, ack and telemetry message of the run, decoded, with arrival
    times."""

    def __init__(self, endpoint: str) -> None:
        from iarl.wire import codec, keys
        from iarl.wire.session import open_session

        self.codec, self.keys = codec, keys
        self.session = open_session("client", [endpoint], connect_timeout_s=10.0)
        self.lock = threading.Lock()
        self.chunks: dict[str, dict[int, object]] = collections.defaultdict(dict)
        self.first_seen: dict[tuple[str, int], float] = {}
        self.acks: dict[str, list[tuple[float, int]]] = collections.defaultdict(list)
        self.telemetry: dict[str, list[tuple[float, object]]] = collections.defaultdict(list)
        self._subs = [
            self.session.declare_subscriber(keys.traj_all(RUN), self._on_traj),
            self.session.declare_subscriber(f"{keys.run_prefix(RUN)}/ack/*", self._on_ack),
            self.session.declare_subscriber(f"{keys.run_prefix(RUN)}/telemetry/*", self._on_telemetry),
        ]

    def _on_traj(self, sample) -> None:
        chunk = self.codec.decode_chunk(sample.payload.to_bytes())
        with self.lock:
            self.chunks[chunk.actor][chunk.seq] = chunk
            self.first_seen.setdefault((chunk.actor, chunk.seq), time.monotonic())

    def _on_ack(self, sample) -> None:
        ack = self.codec.decode_ack(sample.payload.to_bytes())
        now = time.monotonic()
        with self.lock:
            self.acks[ack.actor].extend((now, s) for s in ack.seqs())

    def _on_telemetry(self, sample) -> None:
        tel = self.codec.decode_telemetry(sample.payload.to_bytes())
        with self.lock:
            self.telemetry[tel.actor].append((time.monotonic(), tel))

    def telemetry_of(self, actor: str) -> list[tuple[float, object]]:
        with self.lock:
            return list(self.telemetry[actor])

    def of(self, actor: str) -> list:
        with self.lock:
            return [self.chunks[actor][s] for s in sorted(self.chunks[actor])]

    def acked(self, actor: str) -> list[tuple[float, int]]:
        with self.lock:
            return list(self.acks[actor])

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def mavsdk_cluster(tmp_path_factory):
    """A router and a learner (run RUN, ITERATION frames per iteration) on 127.0.0.1, and a Tap on the router;
    yields what the tests need (the module-scoped `cluster` fixture of each test module that flies), then stops
    every process in `procs` (the flights' too, the last started first)."""
    pytest.importorskip("mavsdk", minversion="4.1")
    pytest.importorskip("pymavlink")
    root = tmp_path_factory.mktemp("mavsdk")
    logs = root / "logs"
    logs.mkdir()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ports = {"learner": free_port()}
    learner_argv = [
        "learner", "--algo", "iarl", "--preset", "smoke", "--iteration-frames", str(ITERATION), "--epochs", "1",
        "--total-frames", "10000000", "--run-dir", str(root / "learner"), "--threads", "1",
        "--metrics-port", str(ports["learner"]), "--run", RUN, "--connect", endpoint,
    ]  # fmt: skip
    procs: dict[str, Proc] = {}
    tap = None
    try:
        procs["router"] = Proc("router", ["router", "--listen", endpoint], logs)
        wait_port(int(endpoint.rsplit(":", 1)[1]), 20, procs["router"])
        procs["learner"] = Proc("learner", learner_argv, logs)
        tap = Tap(endpoint)
        yield {
            "root": root,
            "logs": logs,
            "endpoint": endpoint,
            "ports": ports,
            "procs": procs,
            "tap": tap,
            "learner_argv": learner_argv,
        }
    finally:
        if tap is not None:
            tap.close()
        for p in reversed(list(procs.values())):
            p.stop()


def start_flight(cluster, name: str, sitl_args: list[str], actor_args: list[str]) -> dict:
    """An emulator and its MAVSDK actor; the actor's processes are stopped first on teardown."""
    udp = free_udp_port()
    common = ["--run", RUN, "--connect", cluster["endpoint"]]
    record = cluster["root"] / f"{name}.jsonl"
    spool = cluster["root"] / f"spool-{name}"
    mport = free_port()
    procs = cluster["procs"]
    procs[f"sitl-{name}"] = ModProc(
        f"sitl-{name}", "services.sitl.main",
        ["--actor", name, "--target", f"127.0.0.1:{udp}", "--bind", "127.0.0.1:0", "--record", str(record), *sitl_args, *common],
        cluster["logs"],
    )  # fmt: skip
    procs[f"actor-{name}"] = ModProc(
        f"actor-{name}", "services.actor.mavsdk_backend",
        ["--actor", name, "--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "90", "--spool-dir", str(spool),
         "--metrics-port", str(mport), *actor_args, *common],
        cluster["logs"],
    )  # fmt: skip
    return {
        "name": name,
        "record": record,
        "spool": spool,
        "metrics": mport,
        "sitl": procs[f"sitl-{name}"],
        "actor": procs[f"actor-{name}"],
    }


def actor_proc(cluster, name: str, argv: list[str]) -> ModProc:
    procs = cluster["procs"]
    common = [
        "--run",
        RUN,
        "--connect",
        cluster["endpoint"],
        "--spool-dir",
        str(cluster["root"] / f"spool-{name}"),
    ]
    procs[f"actor-{name}"] = ModProc(
        f"actor-{name}", "services.actor.mavsdk_backend", ["--actor", name, *argv, *common], cluster["logs"]
    )
    return procs[f"actor-{name}"]


def sitl_proc(cluster, name: str, udp: int, argv: list[str]) -> tuple[ModProc, Path]:
    record = cluster["root"] / f"{name}.jsonl"
    procs = cluster["procs"]
    procs[f"sitl-{name}"] = ModProc(
        f"sitl-{name}", "services.sitl.main",
        ["--actor", name, "--target", f"127.0.0.1:{udp}", "--bind", "127.0.0.1:0", "--record", str(record),
         "--heartbeat-hz", "1", "--run", RUN, "--connect", cluster["endpoint"], *argv],
        cluster["logs"],
    )  # fmt: skip
    return procs[f"sitl-{name}"], record


def check_alive(*procs: Proc) -> None:
    """Fail at once, with its log, when a child has died (rather than at the end of a wait)."""
    for p in procs:
        if not p.alive():
            raise AssertionError(f"{p.name} exited with {p.proc.returncode}:\n{p.text()[-3000:]}")


def mode_events(record: list[dict]) -> list[dict]:
    return [e for e in record if e["type"] == "mode"]


def setpoints(record: list[dict]) -> list[dict]:
    return [e for e in record if e["type"] == "setpoint"]
