"""`iarl bench console`: the pilot console's telemetry path, actor -> Zenoh -> console -> WebSocket, and what a
slow WebSocket client costs the actor (docs/architecture.md, "Wire"; docs/benchmarks.md).

A router, a learner that grants frames and never updates (as `iarl bench cluster`'s collection phase), one
actor, and `iarl console` as that actor's expert the way `iarl up --console` runs it (the gated expert answers,
nobody flies), all over loopback without logins (as the other benches). This process holds:

- a Zenoh subscriber on `telemetry/<actor>`: the messages the actor publishes (at most 10 Hz by the actor's
  own bound, iarl.wire.telemetry) and their latency from the actor's step (the message's `t`) to arrival;
- a fast WebSocket client that reads everything as it comes: frames per second reaching a browser, the
  latency from the actor's step to the WebSocket message (median, p99), and the frames it missed (gaps in the
  console's frame number `seq`);
- in every other window, a slow client as well: a browser behind a poor link (a 4 KiB socket receive buffer
  read at `SLOW_BYTES_PER_S`, well below what the console sends). It should get fewer frames (the console hands a connection only its latest frame)
  while the actor's step rate, counted by its own frames counter, stays what it was: `actor_rate_ratio` is the
  step rate with the slow client over the rate without it, pooled and round by round; the actor's mean expert
  round trip (the console answers it) and the CPU shares of actor, console and this process are given for every
  kind of window, since a busy console would show there first;
- as a control, in windows of a third kind, a second fast client instead of the slow one: what any second
  viewer costs the actor, slow or not (`actor_rate_ratio_second_fast_client`).

The three kinds of window take turns over `ROUNDS` rounds, each kind in each place of a round equally often, so
a drift of the machine's load falls on all alike.
Every time is this machine's wall clock (the actor's `t` is `time.time()` on the same host).
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

from iarl.bench.cluster import free_port, metric_value
from iarl.process import cpu_seconds, spawn_iarl, stop_children, wait_listening

ACTOR = "a0"
ROUNDS = 6
KINDS = (
    "none",
    "slow",
    "second",
)  # windows: the fast client alone; with the slow link; with a second fast one
# the slow client's link: 8 KB/s (a poor radio link) against the ~20 KB/s of ~9 frames/s of ~2.2 KB each
SLOW_BYTES_PER_S = 8_000
SLOW_CHUNK = 512
SLOW_RCVBUF = 4096


def _actor_counters(port: int) -> dict[str, float] | None:
    """The actor's frames flown and its expert round trips (seconds, count), from its /metrics."""
    names = {
        "steps": "iarl_actor_frames_total",
        "expert_s": "iarl_actor_expert_latency_seconds_sum",
        "expert_n": "iarl_actor_expert_latency_seconds_count",
    }
    out = {k: metric_value(port, n) for k, n in names.items()}
    return None if any(v is None for v in out.values()) else out  # type: ignore[return-value]


def _pct(xs: list[float], p: float) -> float | None:
    if not xs:
        return None
    import numpy as np

    return float(np.percentile(np.asarray(xs), p))


class _SlowLink(threading.Thread):
    """A WebSocket client behind a slow link: a small socket receive buffer read at `SLOW_BYTES_PER_S`, so
    what the console writes waits on the console's side, as behind a poor radio link. A bare client (RFC 6455
    framing, enough for the console's unfragmented text frames) so that nothing reads ahead in user space."""

    def __init__(self, ws_url: str, out: list[tuple[float, dict]]) -> None:
        super().__init__(name="bench-slow-link", daemon=True)
        rest = ws_url.removeprefix("ws://")
        self.hostport, _, path = rest.partition("/")
        self.path = "/" + path
        self.out = out
        self.connects = 0
        self.closed: list[str] = []
        self._halt = threading.Event()
        self._buf = b""

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5)

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                self._session()
            except (OSError, ValueError) as e:
                if not self._halt.is_set():
                    self.closed.append(f"{type(e).__name__}: {e}")
                    self._halt.wait(0.5)

    def _read(self, sock: socket.socket, n: int) -> bytes:
        """`n` bytes, taken from the socket at most `SLOW_CHUNK` at a time at the link's rate."""
        while len(self._buf) < n:
            if self._halt.is_set():
                raise OSError("stopped")
            got = sock.recv(SLOW_CHUNK)
            if not got:
                raise ValueError("the console closed the connection")
            self._buf += got
            self._halt.wait(len(got) / SLOW_BYTES_PER_S)
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _session(self) -> None:
        import base64

        host, _, port = self.hostport.rpartition(":")
        self._buf = b""
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            # set before connecting, so the window it advertises is small from the start
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SLOW_RCVBUF)
            sock.settimeout(10.0)
            sock.connect((host, int(port)))
            key = base64.b64encode(os.urandom(16)).decode()
            sock.sendall(
                f"GET {self.path} HTTP/1.1\r\nHost: {self.hostport}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
            )
            head = b""
            while b"\r\n\r\n" not in head:
                got = sock.recv(1024)
                if not got:
                    raise ValueError("no handshake")
                head += got
            head, _, self._buf = head.partition(b"\r\n\r\n")
            if b" 101 " not in head.split(b"\r\n", 1)[0]:
                raise ValueError(head.split(b"\r\n", 1)[0].decode(errors="replace"))
            self.connects += 1
            while not self._halt.is_set():
                b0, b1 = self._read(sock, 2)
                n = b1 & 0x7F
                if n == 126:
                    n = int.from_bytes(self._read(sock, 2), "big")
                elif n == 127:
                    n = int.from_bytes(self._read(sock, 8), "big")
                payload = self._read(sock, n)  # a server's frames are not masked
                opcode = b0 & 0x0F
                if opcode == 0x9:  # ping: a pong, masked as a client's frames must be
                    mask = os.urandom(4)
                    body = bytes(c ^ mask[i % 4] for i, c in enumerate(payload))
                    sock.sendall(bytes([0x8A, 0x80 | len(payload)]) + mask + body)
                elif opcode == 0x8:
                    code = int.from_bytes(payload[:2], "big") if len(payload) >= 2 else None
                    raise ValueError(f"closed by the console ({code})")
                elif opcode == 0x1 and (f := _Clients._frame(payload.decode())) is not None:
                    self.out.append((time.time(), f))


class _Clients:
    """The WebSocket clients, on one asyncio loop in a thread of their own; every record is (arrival, frame)."""

    def __init__(self, ws_url: str) -> None:
        self.ws_url = ws_url
        self.fast: list[tuple[float, dict]] = []
        self.slow: list[tuple[float, dict]] = []
        self.second: list[
            tuple[float, dict]
        ] = []  # the control: a second fast client instead of the slow one
        self._second_task: asyncio.Future | None = None
        self.slow_connects = 0
        self.slow_closed: list[str] = []  # why the console let a slow connection go
        self.loop = asyncio.new_event_loop()
        self.slow_link: _SlowLink | None = None
        self.thread = threading.Thread(target=self.loop.run_forever, name="bench-ws", daemon=True)
        self.thread.start()
        self._fast_task = asyncio.run_coroutine_threadsafe(self._fast(self.fast), self.loop)

    @staticmethod
    def _frame(data: str) -> dict | None:
        msg = json.loads(data)
        if msg.get("type") != "frame":
            return None
        return {k: msg.get(k) for k in ("t", "seq", "episode", "step", "steps_per_s")}

    async def _fast(self, out: list[tuple[float, dict]]) -> None:
        import aiohttp

        async with aiohttp.ClientSession() as s, s.ws_connect(self.ws_url) as ws:
            async for msg in ws:
                now = time.time()
                if msg.type == aiohttp.WSMsgType.TEXT and (f := self._frame(msg.data)) is not None:
                    out.append((now, f))

    def start(self, kind: str) -> None:
        if kind == "slow":
            self.slow_link = _SlowLink(self.ws_url, self.slow)
            self.slow_link.start()
        elif kind == "second":
            self._second_task = asyncio.run_coroutine_threadsafe(self._fast(self.second), self.loop)

    def stop(self) -> None:
        if self._second_task is not None:
            self._second_task.cancel()
            self._second_task = None
        self.stop_slow()

    def stop_slow(self) -> None:
        if self.slow_link is not None:
            self.slow_link.stop()
            self.slow_connects += self.slow_link.connects
            self.slow_closed += self.slow_link.closed
            self.slow_link = None

    def close(self) -> None:
        self.stop()
        self._fast_task.cancel()
        time.sleep(0.2)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)


def _window_stats(records: list[tuple[float, dict]], t0: float, t1: float) -> dict:
    """Frames that arrived in [t0, t1): how many per second, their latency, the console's frames they missed."""
    inside = [(arr, f) for arr, f in records if t0 <= arr < t1]
    lat = [(arr - f["t"]) * 1e3 for arr, f in inside]
    seqs = [f["seq"] for _, f in inside if isinstance(f.get("seq"), int)]
    missed = sum(max(0, b - a - 1) for a, b in zip(seqs, seqs[1:], strict=False))
    return {"frames": len(inside), "latency_ms": lat, "missed": missed}


def run(args: Any) -> dict:
    """Measure the console's telemetry path and a slow client's cost to the actor; return the figures."""
    try:
        import aiohttp  # noqa: F401
    except ModuleNotFoundError:
        raise RuntimeError(
            "bench console needs aiohttp: pip install -c constraints.txt -e '.[console]'"
        ) from None
    from iarl.expert.gate_fit import ensure_default_gate
    from iarl.sim import scenarios
    from iarl.wire import codec, keys
    from iarl.wire.session import BoundedQueue, open_session

    # the scenes and G built and cached here, before any window: the console's gated expert loads G (as
    # `iarl up` does it first, so its children never fit their own)
    scenarios.generate()
    ensure_default_gate(log=lambda m: print(m, file=sys.stderr))
    window = max(float(getattr(args, "seconds", 10.0)), 5.0)
    port, web_port, actor_mport = (free_port() for _ in range(3))
    endpoint = f"tcp/127.0.0.1:{port}"
    run_name = f"bench-console-{port}"
    common = ["--run", run_name, "--connect", endpoint]
    procs: dict[str, Any] = {}
    clients = session = sub = None
    with tempfile.TemporaryDirectory(prefix="iarl-bench-console-") as tmp:
        log_dir = Path(tmp)

        def spawn(name: str, argv: list[str]):
            procs[name] = spawn_iarl(argv, log_dir / f"{name}.log")
            return procs[name]

        def fail(what: str, name: str) -> RuntimeError:
            # the logs live in a temporary folder that is gone once the bench returns: say the tail here
            text = (log_dir / f"{name}.log").read_text(errors="replace")[-2000:]
            return RuntimeError(f"{what}; last lines of its log:\n{text}")

        try:
            router = spawn("router", ["router", "--listen", endpoint])
            if not wait_listening(port, 20.0, router):
                raise fail(f"the router did not start on {endpoint}", "router")
            spawn(
                "learner",
                ["learner", "--iteration-frames", str(10**9), "--total-frames", str(10**10), "--threads", "1"]
                + ["--run-dir", str(log_dir / "run")]
                + common,
            )
            console = spawn(
                "console",
                ["console", "--actor", ACTOR, "--expert-mode", "gated", "--listen", f"127.0.0.1:{web_port}"]
                + common,
            )
            spawn("actor", ["actor", "--actor", ACTOR, "--metrics-port", str(actor_mport)] + common)
            if not wait_listening(web_port, 120.0, console):
                raise fail("the console did not serve its page", "console")

            # what the actor publishes, seen by a plain subscriber (the callback only stamps and queues)
            session = open_session("client", [endpoint])
            tq = BoundedQueue(100_000, "drop_oldest")
            sub = session.declare_subscriber(
                keys.telemetry(run_name, ACTOR), lambda s: tq.offer((time.time(), s.payload.to_bytes()))
            )
            clients = _Clients(f"ws://127.0.0.1:{web_port}/ws")
            end = time.monotonic() + 180.0
            while time.monotonic() < end and len(clients.fast) < 20:
                dead = [name for name, p in procs.items() if p.poll() is not None]
                if dead:
                    raise fail(f"the {dead[0]} exited while starting", dead[0])
                time.sleep(0.5)
            if len(clients.fast) < 20:
                raise fail("no telemetry reached the WebSocket within 180 s", "actor")
            time.sleep(3.0)  # past the first episode's start-up

            windows = []
            for r in range(ROUNDS):
                # each kind in each place of a round equally often: a drift of the machine's load falls on all
                for kind in KINDS[r % 3 :] + KINDS[: r % 3]:
                    clients.start(kind)
                    time.sleep(3.0)  # the slow link's buffers fill: its steady state is what is measured
                    pids = {
                        "actor": procs["actor"].pid,
                        "console": procs["console"].pid,
                        "bench": os.getpid(),
                    }
                    c0 = {k: cpu_seconds(pid) for k, pid in pids.items()}
                    m0, t0, w0 = _actor_counters(actor_mport), time.time(), time.monotonic()
                    time.sleep(window)
                    m1, t1, w1 = _actor_counters(actor_mport), time.time(), time.monotonic()
                    cpu = {k: cpu_seconds(pid) - c0[k] for k, pid in pids.items()}
                    clients.stop()
                    if m0 is None or m1 is None:
                        raise fail("the actor's metrics went silent", "actor")
                    d = {k: m1[k] - m0[k] for k in m0}
                    windows.append(
                        {
                            "kind": kind,
                            "round": r,
                            "t0": t0,
                            "t1": t1,
                            "seconds": w1 - w0,
                            "steps": d["steps"],
                        }
                        | {"expert_s": d["expert_s"], "expert_n": d["expert_n"], "cpu": cpu}
                    )
            zenoh_msgs = [(arr, codec.decode_telemetry(b, expect_actor=ACTOR)) for arr, b in tq.drain()]
            with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/api/state", timeout=5) as r:
                state = json.loads(r.read())
        finally:
            if clients is not None:
                clients.close()
            if sub is not None:
                sub.undeclare()
            if session is not None:
                session.close()
            stop_children(list(procs.values())[::-1], 15.0)

    def figures(kind: str) -> dict:
        ws = [w for w in windows if w["kind"] == kind]
        secs = sum(w["seconds"] for w in ws)
        pub = [(arr, t) for arr, t in zenoh_msgs if any(w["t0"] <= arr < w["t1"] for w in ws)]
        fast = [_window_stats(clients.fast, w["t0"], w["t1"]) for w in ws]
        out = {
            "windows": len(ws),
            "seconds": secs,
            "actor_steps_per_s": sum(w["steps"] for w in ws) / secs,
            # the console is the actor's expert: its answers are where a busy console would slow the actor
            "actor_expert_round_trip_ms_mean": 1e3
            * sum(w["expert_s"] for w in ws)
            / max(sum(w["expert_n"] for w in ws), 1),
            "telemetry_published_per_s": len(pub) / secs,
            "telemetry_zenoh_latency_ms_median": _pct([(a - t.t) * 1e3 for a, t in pub], 50),
            # CPU seconds per second of the processes on the path (the bench holds the clients)
            **{
                f"{name}_cpu_share": round(sum(w["cpu"][name] for w in ws) / secs, 3)
                for name in ("actor", "console", "bench")
            },
            "fast_client_frames_per_s": sum(f["frames"] for f in fast) / secs,
            "fast_client_missed": sum(f["missed"] for f in fast),
            "fast_client_latency_ms": [x for f in fast for x in f["latency_ms"]],
        }
        other = {"slow": clients.slow, "second": clients.second}.get(kind)
        if other is not None:
            sl = [_window_stats(other, w["t0"], w["t1"]) for w in ws]
            got, missed = sum(s["frames"] for s in sl), sum(s["missed"] for s in sl)
            out |= {
                f"{kind}_client_frames_per_s": got / secs,
                f"{kind}_client_missed": missed,
                f"{kind}_client_missed_fraction": missed / max(got + missed, 1),
                f"{kind}_client_latency_ms": [x for s in sl for x in s["latency_ms"]],
            }
        return out

    base, loaded, control = figures("none"), figures("slow"), figures("second")

    def per_round(kind: str) -> list[float | None]:
        """Each round's rate with `kind` over its rate without, so the spread the machine's load puts on the
        ratio shows."""
        out = []
        for r in range(ROUNDS):
            rate = {w["kind"]: w["steps"] / w["seconds"] for w in windows if w["round"] == r}
            out.append(round(rate[kind] / rate["none"], 3) if rate.get("none") else None)
        return out

    ratios = {k: per_round(k) for k in ("slow", "second")}
    lat = base.pop("fast_client_latency_ms") + loaded["fast_client_latency_ms"]
    lat_loaded = loaded.pop("fast_client_latency_ms")
    lat += control.pop("fast_client_latency_ms")
    slow_lat = loaded.pop("slow_client_latency_ms")
    control.pop("second_client_latency_ms")
    return {
        "cores": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "window_s": window,
        "rounds": ROUNDS,
        "slow_client": {"link_bytes_per_s": SLOW_BYTES_PER_S, "rcvbuf_bytes": SLOW_RCVBUF},
        "without_slow_client": base,
        "with_slow_client": loaded,
        "with_second_fast_client": control,
        "actor_rate_ratio": loaded["actor_steps_per_s"] / base["actor_steps_per_s"],
        "actor_rate_ratio_per_round": ratios["slow"],
        "actor_rate_ratio_per_round_median": statistics.median(r for r in ratios["slow"] if r is not None),
        # the control: what any second viewer costs, slow or not
        "actor_rate_ratio_second_fast_client": control["actor_steps_per_s"] / base["actor_steps_per_s"],
        "actor_rate_ratio_second_fast_client_per_round_median": statistics.median(
            r for r in ratios["second"] if r is not None
        ),
        "step_to_ws_latency_ms_median": _pct(lat, 50),
        "step_to_ws_latency_ms_p99": _pct(lat, 99),
        "step_to_ws_latency_ms_n": len(lat),
        "step_to_ws_latency_ms_median_with_slow_client": _pct(lat_loaded, 50),
        "slow_client_latency_ms_median": _pct(slow_lat, 50),
        "slow_client_connects": clients.slow_connects,
        "slow_client_let_go": clients.slow_closed[:10],
        "console_frames_received": state.get("frames"),
        "console_browser_frames_dropped": state.get("browser_frames_dropped"),
    }
