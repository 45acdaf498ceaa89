"""`iarl console`: the pilot console. A web page to watch one actor's drone live and to take it over.

It is an expert service ("human" mode) behind the same query interface as `iarl expert serve`: it serves
`iarl/<run>/expert/<actor>` itself, so the actor does not change. While the person holds the fly key (or a
gamepad button) and their input is fresh, every answer is g = 1 with the person's sticks as a_ref; otherwise
the embedded simulated expert answers (`--expert-mode gated|rule|always|never`), or, with `--expert-mode
human`, nobody (g = 0). Stale input (nothing valid for `--stale` s, 0.3 by default), a released key or a
closed tab ends the take-over: the last stick is never left held (services/console/pilot.py).

The page is drawn from the actor's telemetry (`iarl/<run>/telemetry/<actor>`, iarl.wire.telemetry, at most
10 Hz) and the run's evaluations (`iarl/<run>/eval`). Each browser connection gets only the latest frame when
it is ready for one, so a slow browser drops frames and never slows the console, let alone the actor. Ready
means little of what was written to it is still waiting (`MAX_BACKLOG_BYTES`, asyncio's buffer and the
socket's send queue): otherwise a slow link would be sent every frame and see them seconds late (measured by
`iarl bench console`, docs/benchmarks.md). A page that says which frames it drew (ours does) also has at most
`FRAME_WINDOW` frames sent and not yet drawn, so a page whose own script is slow gets the newest frame when it
is ready rather than a queue inside the browser.

`--watch` serves no expert key: the page only watches (e.g. an actor of `iarl up`, whose expert already runs).

Security: bound to loopback by default; any other address needs a token (`--token`, env IARL_CONSOLE_TOKEN,
or one is generated and printed). On loopback the Host header must name loopback (a DNS-rebinding page cannot
reach it), and the WebSocket must come from the page's own origin (another site open in the same browser
cannot fly the drone).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import contextlib
import functools
import hmac
import ipaddress
import itertools
import json
import logging
import os
import queue
import secrets
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

from services.common import (
    ServiceError,
    add_standard_args,
    check_name,
    limit_threads,
    open_zenoh,
    run_service,
    setup_logging,
    start_metrics,
)
from services.console.pilot import STALE_S, InputError, Pilot, parse_drawn, parse_input

try:  # the socket's send queue (Linux); elsewhere only asyncio's own buffer counts as a connection's backlog
    import fcntl
    from termios import TIOCOUTQ
except ImportError:
    fcntl = TIOCOUTQ = None

log = logging.getLogger("console")

STATIC = Path(__file__).with_name("static")
STATIC_FILES = {"console.js": "application/javascript", "console.css": "text/css"}
KEY_STICK = 0.6  # the stick value of a held arrow / WASD key (the page uses it; the tests check it)
TOKEN_COOKIE = "iarl_console_token"
_RECENT_REPLIES = 1024  # answers remembered to tell the page who flew a telemetry frame's step
# a connection with more than this written and not yet taken by its client is skipped until it drains: about
# two frames, so a client on a fast link never waits while a slow one sees recent frames, not a backlog
MAX_BACKLOG_BYTES = 4 * 1024
HEARTBEAT_S = 5.0
CONTROL_S = 0.25  # the control message (who flies, the last take-over) at least this often
# A page that says which frames it drew ({"type": "drawn", "n": N}; ours does) has at most this many frames
# sent and not yet drawn: a page whose own script is slow then gets the newest frame when it is ready, instead
# of a queue inside the browser that the socket's backlog cannot show. A client that never says is bounded by
# MAX_BACKLOG_BYTES alone. The page says it at once on open ({"type": "drawn", "n": 0}), before any frame queues.
FRAME_WINDOW = 2
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; script-src 'self'; style-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # the token may be in the URL
    "Cache-Control": "no-store",
}


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl console", description=__doc__)
    p.add_argument("--actor", required=True, help="the actor to watch and fly")
    p.add_argument(
        "--listen", default="127.0.0.1:8080", help="HOST:PORT of the web page (default: 127.0.0.1:8080)"
    )
    p.add_argument(
        "--token",
        default=os.environ.get("IARL_CONSOLE_TOKEN"),
        help="access token, required off loopback (env IARL_CONSOLE_TOKEN; default: generated and printed "
        "when not on loopback, none on loopback)",
    )
    p.add_argument(
        "--expert-mode",
        choices=("human", "gated", "rule", "always", "never"),
        default="gated",
        help="who answers while the person does not fly: the simulated expert in this mode (as `iarl expert "
        "serve`), or nobody (human: g = 0) (default: gated)",
    )
    p.add_argument("--gate", help="G's XGBoost JSON model for gated (default: the cached default)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated expert's draws")
    p.add_argument(
        "--stale",
        type=float,
        default=STALE_S,
        help=f"seconds without fresh input that end a take-over (default: {STALE_S})",
    )
    p.add_argument(
        "--pace",
        type=float,
        default=1.0,
        help="while the person flies, hold the actor to this multiple of real time (one step per dt / pace), "
        "so a person can fly it; 0 = as fast as it goes (default: 1)",
    )
    p.add_argument(
        "--max-fps",
        type=float,
        default=20.0,
        help="frames per second sent to one browser at most (default: 20)",
    )
    p.add_argument(
        "--watch", action="store_true", help="only watch: serve no expert key (another expert serves it)"
    )
    add_standard_args(p)
    return p


def main(args: argparse.Namespace) -> int:
    setup_logging(args.log_level, f"console[{args.actor}]")
    return run_service("console", lambda stop: _serve(args, stop))


def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ServiceError(f"--listen {text!r} is not HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Hub:
    """What the page shows, written by the zenoh-side threads and read by the web loop. The latest frame
    replaces the previous one: nothing queues up behind a slow reader."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.frame: dict | None = None
        self.frames = 0  # telemetry frames received and valid
        self.eval: dict | None = None
        self.evals = 0
        self.fps = 0.0  # telemetry frames per second, smoothed
        self._last_t: float | None = None
        self._prev: tuple[float, int, int] | None = None  # (actor t, episode, step) of the previous frame
        self.steps_per_s = 0.0  # the actor's step rate from consecutive frames
        self.recent: collections.OrderedDict = collections.OrderedDict()
        self.browser_frames_dropped = 0
        # set by the web loop: told of every new frame or evaluation, so a connection's sender sleeps until
        # there is something to send instead of polling (fewer wake-ups beside the actor's expert answers)
        self.on_change: Callable[[], None] | None = None

    def _changed(self) -> None:
        if self.on_change is not None:
            with contextlib.suppress(RuntimeError):  # the web loop has closed: nobody to tell
                self.on_change()

    def remember(self, scenario: int, step: int, who: str, sim_a_ref: list | None) -> None:
        with self._lock:
            self.recent[(scenario, step)] = (who, sim_a_ref)
            while len(self.recent) > _RECENT_REPLIES:
                self.recent.popitem(last=False)

    def who(self, scenario: int, step: int) -> tuple[str | None, list | None]:
        with self._lock:
            return self.recent.get((scenario, step), (None, None))

    def put_frame(self, frame: dict) -> None:
        now = time.monotonic()
        with self._lock:
            if self._last_t is not None:
                dt = max(now - self._last_t, 1e-3)
                self.fps = 0.8 * self.fps + 0.2 / dt if self.fps else 1.0 / dt
            self._last_t = now
            if self._prev is not None and self._prev[1] == frame["episode"] and frame["t"] > self._prev[0]:
                rate = (frame["step"] - self._prev[2]) / (frame["t"] - self._prev[0])
                self.steps_per_s = 0.7 * self.steps_per_s + 0.3 * rate if self.steps_per_s else rate
            self._prev = (frame["t"], frame["episode"], frame["step"])
            frame["fps"], frame["steps_per_s"] = round(self.fps, 1), round(self.steps_per_s, 1)
            self.frame, self.frames = frame, self.frames + 1
            # the console's frame number: a client counts the frames it was spared (iarl bench console)
            frame["seq"] = self.frames
        self._changed()

    def latest(self) -> tuple[int, dict | None, int, dict | None]:
        with self._lock:
            return self.frames, self.frame, self.evals, self.eval

    def put_eval(self, ev: dict) -> None:
        with self._lock:
            self.eval, self.evals = ev, self.evals + 1
        self._changed()


def backlog_bytes(transport) -> int:
    """Bytes written to a connection that its client has not taken: asyncio's write buffer plus, on Linux, the
    socket's send queue (unsent behind a closed window, or sent and not yet acknowledged)."""
    if transport is None or transport.is_closing():
        return 0
    queued = transport.get_write_buffer_size()
    sock = transport.get_extra_info("socket")
    if sock is not None and TIOCOUTQ is not None:
        with contextlib.suppress(OSError, AttributeError, ValueError):
            queued += struct.unpack("i", fcntl.ioctl(sock.fileno(), TIOCOUTQ, b"\0" * 4))[0]
    return queued


@functools.lru_cache(maxsize=128)
def scene_json(index: int) -> str:
    """The map of one scene: obstacles in the plane, the arena, the start and the goal line."""
    from iarl.config import SimConfig
    from iarl.sim import scenarios as scen

    sim = SimConfig()
    geo = scen.generate()[index].geometry()
    obstacles = [
        {
            "kind": scen.KIND_NAMES[int(geo.kind[i])],
            "x": float(geo.x[i]),
            "y": float(geo.y[i]),
            "yaw": float(geo.yaw[i]),
            "hx": float(geo.hx[i]),
            "hy": float(geo.hy[i]),
            "r": float(geo.radius[i]),
        }
        for i in range(len(geo))
    ]
    return json.dumps(
        {
            "index": index,
            "obstacles": obstacles,
            "arena_x": list(sim.arena_x),
            "start": list(sim.start),
            "goal": list(sim.goal),
            "goal_y": sim.goal_y,
            "drone_radius": sim.drone_radius,
        }
    )


def _expert_worker(args, session, q, expert, n_scenes: int, pilot: Pilot, hub: Hub, stop, m) -> None:
    """Answer the actor's expert queries: the person while they fly, else the simulated expert (or g = 0)."""
    import numpy as np

    from iarl.config import SimConfig
    from iarl.sim.drone import DroneState
    from iarl.sim.env import Privileged
    from iarl.wire import codec

    pace_s = SimConfig().dt / args.pace if args.pace > 0 else 0.0
    last_person = -float("inf")
    zeros = np.zeros(2, np.float32)
    while not stop.is_set():
        try:
            query = q.get(timeout=0.2)
        except queue.Empty:
            continue
        t0 = time.perf_counter()
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = codec.decode_expert_query(payload, known_actors={args.actor})
            if req.scenario >= n_scenes:
                raise codec.WireError("bad_value", f"scenario {req.scenario} does not exist")
        except codec.WireError as e:
            m["rejects"].reject(e.reason, e.detail)
            query.drop()
            continue
        sim = None
        if expert is not None:  # asked every step, so its pilot's state is current when the person lets go
            roll, pitch, yaw = (float(v) for v in req.att)
            state = DroneState(*(float(v) for v in req.pos), *(float(v) for v in req.vel), roll, pitch, yaw)
            if req.step == 0 or req.scenario != expert.scenario:
                expert.reset(req.scenario)
            sim = expert.act(Privileged(scenario=req.scenario, step=req.step, state=state))
        sticks = pilot.sticks()
        if sticks is not None and pace_s > 0:
            wait = last_person + pace_s - time.monotonic()
            if wait > 0:  # real time for a person; the actor's query deadline (1 s) is far off
                stop.wait(min(wait, pace_s))
                sticks = pilot.sticks()  # fresh again after the wait, or handed back
        if sticks is not None:
            g, a_ref, p, who = 1, np.asarray(sticks, np.float32), 1.0, "person"
        elif sim is not None:
            g, a_ref, p, who = sim.g, np.asarray(sim.a_ref, np.float32), float(sim.p), "expert"
        else:
            g, a_ref, p, who = 0, zeros, 0.0, "policy"
        if not g:
            who = "policy"
        reply = codec.encode_expert_reply(codec.ExpertReply(req.query_id, g, np.clip(a_ref, -1.0, 1.0), p))
        query.reply(query.key_expr, reply)
        query.drop()
        pilot.replied(who == "person", req.step)
        if who == "person":
            last_person = time.monotonic()
        sim_ref = [round(float(v), 4) for v in sim.a_ref] if sim is not None else None
        hub.remember(req.scenario, req.step, who, sim_ref)
        m["answers"].labels(args.actor, who).inc()
        m["latency"].observe(time.perf_counter() - t0)


def _telemetry_worker(args, tq, eq, hub: Hub, stop, m) -> None:
    """Decode telemetry and evaluations off zenoh's threads; keep only the latest of each."""
    from iarl.wire import codec

    while not stop.is_set():
        for msg in eq.drain():
            try:
                e = codec.decode_eval(msg.payload)
            except codec.WireError as err:
                m["eval_rejects"].reject(err.reason, err.detail)
                continue
            hub.put_eval(
                {
                    "version": e.version,
                    "n_scenes": e.n_scenes,
                    "r_nt": e.r_nt,
                    "r_iat": e.r_iat,
                    "ir": e.ir,
                    "collision_rate_nt": e.collision_rate_nt,
                    "success_rate_nt": e.success_rate_nt,
                    "received": time.time(),
                }
            )
        try:
            msg = tq.get(timeout=0.1)
        except queue.Empty:
            continue
        try:
            tel = codec.decode_telemetry(msg.payload, expect_actor=args.actor)
        except codec.WireError as err:
            m["tel_rejects"].reject(err.reason, err.detail)
            continue
        who, sim_ref = hub.who(tel.scenario, tel.step)
        if who is None:  # answered by another expert service (or --watch): g tells expert from policy
            who = "expert" if tel.g else "policy"
        r = lambda a: [round(float(v), 4) for v in a]  # noqa: E731
        hub.put_frame(
            {
                "type": "frame",
                "actor": tel.actor,
                "backend": tel.backend,
                "episode": tel.episode,
                "step": tel.step,
                "scenario": tel.scenario,
                "version": tel.version,
                "t": tel.t,
                "received": time.time(),
                "pos": r(tel.pos),
                "vel": r(tel.vel),
                "att": r(tel.att),
                "depth": base64.b64encode(tel.depth.tobytes()).decode(),
                "depth_shape": list(tel.depth.shape),
                "action": r(tel.action),
                "a_ref": r(tel.a_ref),
                "sim_a_ref": sim_ref,
                "g": tel.g,
                "p": round(tel.p, 4),
                "reward": round(tel.reward, 3),
                "interventions": tel.interventions,
                "who": who,
            }
        )


def _serve(args: argparse.Namespace, stop: threading.Event) -> int:
    limit_threads(1)
    try:
        import aiohttp  # noqa: F401
    except ModuleNotFoundError:
        raise ServiceError(
            "the console needs aiohttp: pip install -c constraints.txt -e '.[console]'"
        ) from None
    from iarl import metrics
    from iarl.sim import scenarios as scen
    from iarl.wire import codec, keys
    from iarl.wire.session import BoundedQueue, declare_alive, queryable_to_queue, subscribe_to_queue

    check_name(args.actor, "actor")
    check_name(args.run, "run")
    host, port = parse_listen(args.listen)
    if args.stale <= 0 or args.pace < 0 or args.max_fps <= 0:
        raise ServiceError("--stale and --max-fps must be positive, --pace zero or positive")
    token = args.token
    if token is not None and len(token) < 16:
        raise ServiceError("--token must be at least 16 characters")
    if token is None and not is_loopback(host):
        token = secrets.token_urlsafe(24)
        print(f"iarl console: token for {host}:{port}: {token}", flush=True)
    n_scenes = len(scen.generate())
    expert = None
    if not args.watch and args.expert_mode != "human":
        from iarl.expert.expert import Expert
        from iarl.expert.gate import GateModel
        from iarl.expert.gate_fit import ensure_default_gate

        gate = None
        if args.expert_mode == "gated":
            gate = GateModel(args.gate) if args.gate else GateModel(ensure_default_gate(log=log.info))
        expert = Expert(gate=gate, mode=args.expert_mode, seed=args.seed)
    start_metrics(args.metrics_port)
    m = {
        "answers": metrics.counter(
            "iarl_console_answers_total", "expert queries answered, by who flew", ["actor", "who"]
        ),
        "latency": metrics.histogram(
            "iarl_console_answer_seconds", "time to answer one query (pacing included)", ["actor"]
        ).labels(args.actor),
        "dropped": metrics.counter(
            "iarl_console_queries_dropped_total", "queries dropped: queue full", ["actor"]
        ).labels(args.actor),
        "tel_dropped": metrics.counter(
            "iarl_console_telemetry_dropped_total", "telemetry frames dropped before decoding", ["actor"]
        ).labels(args.actor),
        "rejects": metrics.Rejections("expert_query", log),
        "tel_rejects": metrics.Rejections("telemetry", log),
        "eval_rejects": metrics.Rejections("eval", log),
        "input_rejects": metrics.Rejections("console_input", log),
    }
    pilot = Pilot(stale_s=args.stale)
    hub = Hub()
    session = open_zenoh(args)
    declared: list = []
    try:
        tq = BoundedQueue(4, "drop_oldest", on_drop=m["tel_dropped"].inc)  # only the newest frames matter
        eq = BoundedQueue(4, "drop_oldest")
        declared.append(
            subscribe_to_queue(
                session,
                keys.telemetry(args.run, args.actor),
                tq,
                max_bytes=codec.MAX_BYTES["telemetry"],
                on_reject=m["tel_rejects"].reject,
            )
        )
        declared.append(
            subscribe_to_queue(
                session,
                keys.eval_results(args.run),
                eq,
                max_bytes=codec.MAX_BYTES["eval"],
                on_reject=m["eval_rejects"].reject,
            )
        )
        threading.Thread(
            target=_telemetry_worker, args=(args, tq, eq, hub, stop, m), name="telemetry", daemon=True
        ).start()
        if not args.watch:
            q = BoundedQueue(64, "drop_newest", on_drop=m["dropped"].inc)
            declared.append(queryable_to_queue(session, keys.expert(args.run, args.actor), q))
            declared.append(declare_alive(session, args.run, "expert", args.actor))
            threading.Thread(
                target=_expert_worker,
                args=(args, session, q, expert, n_scenes, pilot, hub, stop, m),
                name="expert",
                daemon=True,
            ).start()
            log.info("serving %s: the person, else %s", keys.expert(args.run, args.actor), args.expert_mode)
        asyncio.run(_web(args, host, port, token, n_scenes, pilot, hub, stop, m))
    finally:
        for d in reversed(declared):
            with contextlib.suppress(Exception):
                d.undeclare()
        session.close()
    log.info("stopped")
    return 0


async def _web(args, host: str, port: int, token: str | None, n_scenes: int, pilot, hub, stop, m) -> None:
    from aiohttp import WSMsgType, web

    loopback = is_loopback(host)
    allowed_hosts = {f"{host}:{port}", f"[{host}]:{port}"}
    if loopback:
        allowed_hosts |= {f"localhost:{port}", f"127.0.0.1:{port}", f"[::1]:{port}"}
    conn_ids = itertools.count(1)
    min_interval = 1.0 / args.max_fps

    def authorized(request: web.Request) -> bool:
        if token is None:
            return True
        given = request.query.get("token") or request.cookies.get(TOKEN_COOKIE) or ""
        return hmac.compare_digest(given.encode(), token.encode())

    @web.middleware
    async def guard(request: web.Request, handler):
        # loopback: a page on another domain that rebinds its name to 127.0.0.1 sends its own Host
        if loopback and request.host not in allowed_hosts:
            raise web.HTTPForbidden(text="unexpected Host header")
        if not authorized(request):
            raise web.HTTPUnauthorized(text="this console needs ?token=...")
        response = await handler(request)
        for k, v in SECURITY_HEADERS.items():
            response.headers.setdefault(k, v)
        if token is not None and request.query.get("token"):
            response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="Strict")
        return response

    async def index(_request: web.Request) -> web.Response:
        return web.FileResponse(STATIC / "index.html", headers={"Content-Type": "text/html; charset=utf-8"})

    async def static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in STATIC_FILES:  # a fixed list: no path from the URL reaches the file system
            raise web.HTTPNotFound()
        return web.FileResponse(STATIC / name, headers={"Content-Type": STATIC_FILES[name]})

    async def scene(request: web.Request) -> web.Response:
        text = request.match_info["index"]
        if not text.isdigit() or int(text) >= n_scenes:
            raise web.HTTPNotFound()
        return web.Response(text=scene_json(int(text)), content_type="application/json")

    def config() -> dict:
        return {
            "type": "hello",
            "run": args.run,
            "actor": args.actor,
            "watch": bool(args.watch),
            "expert_mode": args.expert_mode,
            "stale_s": args.stale,
            "key_stick": KEY_STICK,
            "pace": args.pace,
        }

    async def state(_request: web.Request) -> web.Response:
        frames, frame, _, ev = hub.latest()
        small = {k: v for k, v in (frame or {}).items() if k != "depth"}
        return web.json_response(
            config()
            | {
                "type": "state",
                "frames": frames,
                "frame": small or None,
                "eval": ev,
                "flying": pilot.sticks() is not None,
                "takeovers": pilot.takeovers(),
                "browser_frames_dropped": hub.browser_frames_dropped,
            }
        )

    loop = asyncio.get_running_loop()
    wakes: set[asyncio.Event] = set()

    def wake_all() -> None:
        for wake in wakes:
            wake.set()

    hub.on_change = lambda: loop.call_soon_threadsafe(wake_all)

    async def send_loop(
        ws: web.WebSocketResponse, conn: int, transport, wake: asyncio.Event, flow: dict
    ) -> None:
        await ws.send_str(json.dumps(config()))
        sent_frame, sent_eval, last_control, last_frame = 0, 0, 0.0, 0.0
        sent_ns: collections.deque = collections.deque(maxlen=FRAME_WINDOW)  # the last frames sent
        while not ws.closed:
            # a new frame or evaluation wakes it (Hub.on_change); otherwise the control message is due
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(wake.wait(), timeout=CONTROL_S)
            wake.clear()
            wait = last_frame + min_interval - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)  # the bound on what one browser gets
            frames, frame, evals, ev = hub.latest()
            now = time.monotonic()
            out = []
            # a client still taking earlier frames skips this one (counted as dropped when it gets the next);
            # the small control and eval messages still go
            ready = backlog_bytes(transport) <= MAX_BACKLOG_BYTES
            if flow["drawn"] is not None:
                in_flight = sum(n > flow["drawn"] for n in sent_ns)
                ready = ready and in_flight < FRAME_WINDOW
            if frame is not None and frames != sent_frame and ready:
                if sent_frame:
                    hub.browser_frames_dropped += max(0, frames - sent_frame - 1)
                sent_frame, last_frame = frames, now
                sent_ns.append(frames)
                out.append({**frame, "n": frames})
            if ev is not None and evals != sent_eval:
                sent_eval = evals
                out.append({"type": "eval", **ev})
            if out or now - last_control >= 0.8 * CONTROL_S:
                last_control = now
                takeovers = pilot.takeovers()
                out.append(
                    {
                        "type": "control",
                        "role": pilot.role(conn),
                        "last": takeovers[-1] if takeovers else None,
                    }
                )
            for item in out:
                # a browser that reads nothing for 5 s is let go; a merely slow one just gets fewer frames
                await asyncio.wait_for(ws.send_str(json.dumps(item)), timeout=5.0)

    async def websocket(request: web.Request) -> web.WebSocketResponse:
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            raise web.HTTPForbidden(text="cross-origin WebSocket refused")
        # a ping every HEARTBEAT_S of silence, its pong due within half that: a dead link is let go, while a
        # slow one, whose pong waits behind up to MAX_BACKLOG_BYTES, is not (safety needs no heartbeat: stale
        # input ends a take-over within --stale)
        ws = web.WebSocketResponse(heartbeat=HEARTBEAT_S, max_msg_size=4096)
        await ws.prepare(request)
        conn = next(conn_ids)
        wake = asyncio.Event()
        wakes.add(wake)
        flow: dict = {"drawn": None}  # the last frame the page drew (None: it does not say; FRAME_WINDOW)
        sender = asyncio.create_task(send_loop(ws, conn, request.transport, wake, flow))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    m["input_rejects"].reject("bad_schema", f"{msg.type.name} frame")
                    continue
                try:
                    drawn = parse_drawn(msg.data)
                    if drawn is not None:
                        flow["drawn"] = max(drawn, flow["drawn"] or 0)
                        wake.set()  # the page is ready: the newest frame goes now
                        continue
                    inp = parse_input(msg.data)
                except InputError as e:
                    m["input_rejects"].reject(e.reason, e.detail)
                    continue
                if not args.watch:
                    pilot.update(conn, inp)
        finally:
            pilot.disconnect(conn)  # a closed tab ends its take-over now, not at the stale timeout
            wakes.discard(wake)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
        return ws

    app = web.Application(middlewares=[guard], client_max_size=4096)
    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/scene/{index}", scene)
    app.router.add_get("/api/state", state)
    app.router.add_get("/ws", websocket)
    app.router.add_get("/favicon.ico", lambda _r: web.Response(status=204))  # spares the browser a 404
    runner = web.AppRunner(app, access_log=None, handle_signals=False)
    await runner.setup()
    try:
        site = web.TCPSite(runner, host, port)
        try:
            await site.start()
        except OSError as e:
            raise ServiceError(f"cannot listen on {host}:{port}: {e.strerror}") from None
        # the token is printed once at start (when generated), never logged
        print(f"iarl console: pilot console for {args.actor} on http://{host}:{port}/", flush=True)
        while not stop.is_set():
            await asyncio.sleep(0.1)
    finally:
        hub.on_change = None
        await runner.cleanup()
