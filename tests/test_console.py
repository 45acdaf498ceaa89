"""The pilot console (services/console/): its input rules and telemetry on their own, then the real page in a
real headless Chromium against a live smoke cluster (router, learner, one actor, the console as its expert).

The browser test drives Debian's `chromium` through Playwright and installs nothing: `.ci/run` installs the
package (scripts/ci_chromium.sh); without /usr/bin/chromium it skips with one line. The cluster's actor and
learner run DAgger, whose chunks go out as they are cut (IARL holds an episode's chunks to its end), and the
console's fallback expert is `never` (g = 0): every g = 1 step the learner receives is the person's.
"""

from __future__ import annotations

import io
import json
import math
import os
import statistics
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from cluster_util import Proc, free_port, granting_learner_argv, sample_value, scrape, wait_for, wait_port

from iarl.config import DEPTH_H, DEPTH_W
from iarl.wire import codec, keys
from services.console.pilot import STALE_S, InputError, Pilot, StickInput, parse_drawn, parse_input

CHROMIUM = "/usr/bin/chromium"
# without the background-networking flags Chromium phones home at start, which this closed network refuses
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
KEY_STICK = 0.6  # services/console/main.py KEY_STICK: what a held W or D key sends


# --- input validation and who holds the drone (no network) ------------------------------------------------------


def _msg(**kw) -> str:
    base = {"type": "input", "seq": 1, "hold": True, "pitch": 0.0, "roll": 0.0, "source": "keyboard"}
    return json.dumps(base | kw)


def test_input_is_validated_and_clamped_like_a_wire_message() -> None:
    inp = parse_input(_msg(pitch=1.2, roll=-0.25, t_key=1.7e12))
    assert (inp.pitch, inp.roll, inp.hold) == (1.0, -0.25, True)  # a gamepad's overshoot is clamped
    assert inp.t_key == pytest.approx(1.7e9)
    bad = {
        "oversized": "x" * 600,
        "not_json": "{",
        "bad_schema": json.dumps([1, 2]),
        "unknown_field": _msg(extra=1),
        "missing_field": json.dumps(
            {"type": "input", "seq": 1, "hold": True, "pitch": 0, "source": "keyboard"}
        ),
        "non_finite": _msg().replace('"pitch": 0.0', '"pitch": NaN'),
    }
    for reason, text in bad.items():
        with pytest.raises(InputError) as e:
            parse_input(text)
        assert e.value.reason == reason, (reason, e.value)
    for text in (
        _msg(pitch=5.0),
        _msg(pitch="1"),
        _msg(hold=1),
        _msg(seq=-1),
        _msg(source="mouse"),
        _msg(t_key="now"),
    ):
        with pytest.raises(InputError) as e:
            parse_input(text)
        assert e.value.reason == "bad_value", text


def test_a_drawn_message_is_validated_and_other_types_pass_to_input() -> None:
    assert parse_drawn(json.dumps({"type": "drawn", "n": 17})) == 17
    assert parse_drawn(_msg()) is None  # an input message: parse_input judges it
    assert parse_drawn("{") is None and parse_drawn("x" * 600) is None  # parse_input counts these
    for text, reason in (
        (json.dumps({"type": "drawn", "n": -1}), "bad_value"),
        (json.dumps({"type": "drawn", "n": True}), "bad_value"),
        (json.dumps({"type": "drawn", "n": "3"}), "bad_value"),
        (json.dumps({"type": "drawn", "n": 1, "extra": 0}), "unknown_field"),
        (json.dumps({"type": "drawn"}), "unknown_field"),
    ):
        with pytest.raises(InputError) as e:
            parse_drawn(text)
        assert e.value.reason == reason, text


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _inp(seq: int, hold: bool = True, pitch: float = 0.6, roll: float = 0.0) -> StickInput:
    return StickInput(seq, hold, pitch, roll, None, "keyboard")


def test_stale_input_released_key_and_closed_tab_each_end_the_take_over() -> None:
    clock = FakeClock()
    pilot = Pilot(stale_s=STALE_S, clock=clock, wall=clock)
    assert pilot.sticks() is None
    assert pilot.update(1, _inp(1)) == "flying"
    assert pilot.sticks() == (0.6, 0.0)
    assert pilot.update(2, _inp(1)) == "busy"  # one pilot at a time
    clock.t += STALE_S * 0.9
    assert pilot.update(1, _inp(2, roll=-0.6)) == "flying"  # fresh input keeps it
    t_last = clock.t
    clock.t += STALE_S * 0.9
    assert pilot.sticks() == (0.6, -0.6)
    assert pilot.update(1, _inp(2, pitch=-1.0)) == "flying"  # a replayed seq refreshes nothing...
    clock.t += STALE_S * 0.2
    assert pilot.sticks() is None  # ...so the take-over goes stale: the last stick is not held
    assert pilot.takeovers()[-1]["end_reason"] == "stale"
    assert pilot.takeovers()[-1]["ended"] == pytest.approx(
        t_last + STALE_S
    )  # when it went stale, not when seen
    # the other tab may fly now; releasing its key hands back at once
    assert pilot.update(2, _inp(5)) == "flying"
    assert pilot.update(2, _inp(6, hold=False)) == "watching" and pilot.sticks() is None
    assert pilot.takeovers()[-1]["end_reason"] == "released"
    assert pilot.update(1, _inp(7)) == "flying"
    pilot.disconnect(1)
    assert pilot.sticks() is None and pilot.takeovers()[-1]["end_reason"] == "closed"
    pilot.replied(False, 3)
    assert pilot.takeovers()[-1]["end_to_hand_back_ms"] == 0.0


# --- telemetry on the wire and the actor's rate bound -------------------------------------------------------------


def _telemetry(**kw) -> codec.Telemetry:
    base = dict(
        actor="a0", backend="sim", episode=7, step=12, scenario=3, version=2, t=time.time(),
        pos=np.array([5.0, 1.0, 1.0]), vel=np.zeros(3), att=np.array([0.0, 0.0, math.pi / 2]),
        depth=np.arange(DEPTH_H * DEPTH_W, dtype=np.uint8).reshape(DEPTH_H, DEPTH_W),
        action=np.array([0.5, -0.5]), a_ref=np.array([0.6, 0.0]), g=1, p=1.0, reward=12.5, interventions=4,
    )  # fmt: skip
    return codec.Telemetry(**(base | kw))


def test_telemetry_round_trips_and_is_validated() -> None:
    m = codec.decode_telemetry(codec.encode_telemetry(_telemetry()), expect_actor="a0")
    assert (m.step, m.g, m.interventions, m.scenario) == (12, 1, 4, 3)
    assert np.allclose(m.a_ref, [0.6, 0.0]) and m.depth[0, 5] == 5
    assert len(codec.encode_telemetry(_telemetry())) < 2500  # ~10 Hz of these is nothing on any link
    with pytest.raises(codec.WireError) as e:
        codec.decode_telemetry(codec.encode_telemetry(_telemetry()), expect_actor="a1")
    assert e.value.reason == "bad_value"
    with pytest.raises(ValueError):
        codec.encode_telemetry(_telemetry(a_ref=np.array([1.5, 0.0])))
    # hand-made hostile messages: a NaN, an unknown field, a real drone's scenario -1 is fine but -2 is not
    import msgpack

    good = msgpack.unpackb(codec.encode_telemetry(_telemetry()), raw=False)
    cases = {
        "non_finite": good | {"pos": codec.encode_array(np.array([np.nan, 0, 0], np.float32))},
        "unknown_field": good | {"extra": 1},
        "bad_value": good | {"scenario": -2},
        "bad_shape": good | {"depth": codec.encode_array(np.zeros((2, 2), np.uint8))},
    }
    for reason, msg in cases.items():
        with pytest.raises(codec.WireError) as e:
            codec.decode_telemetry(msgpack.packb(msg, use_bin_type=True))
        assert e.value.reason == reason
    assert codec.decode_telemetry(msgpack.packb(good | {"scenario": -1}, use_bin_type=True)).scenario == -1


def test_the_actor_puts_telemetry_at_most_every_period_and_never_waits() -> None:
    import zenoh

    from iarl.rollout import StepInfo
    from iarl.sim.drone import DroneState
    from iarl.sim.env import Privileged
    from iarl.wire.telemetry import TelemetryTap

    class Publisher:
        def __init__(self) -> None:
            self.puts: list[bytes] = []

        def put(self, payload: bytes) -> None:
            self.puts.append(payload)

    class Session:
        def declare_publisher(self, key, **kw):
            self.key, self.kw, self.pub = key, kw, Publisher()
            return self.pub

    class Env:
        def privileged(self) -> Privileged:
            return Privileged(3, 0, DroneState(5.0, 0.0, 1.0, 0.0, 0.5, 0.0, 0.0, 0.0, math.pi / 2))

    class Recorder:
        episode, scenario, version = 9, 3, 4

    clock, session = FakeClock(), Session()
    tap = TelemetryTap(session, "r", "a0", Env(), clock=clock)
    assert session.key == keys.telemetry("r", "a0")
    assert session.kw["congestion_control"] == zenoh.CongestionControl.DROP  # a full link drops, never blocks
    hook = tap.hook(Recorder())
    obs = {"depth": np.full((DEPTH_H, DEPTH_W), 0.5, np.float32)}
    for i in range(1000):  # 10 s of an actor at 100 steps/s
        clock.t += 0.01
        hook(StepInfo(i, obs, np.array([3.0, -0.2]), None, 0, 1.0, False, False))
    assert 80 <= len(session.pub.puts) <= 101  # at most one per 0.1 s (float steps make it 0.11)
    last = codec.decode_telemetry(session.pub.puts[-1])
    assert last.reward > 990 and last.episode == 9 and last.depth[0, 0] == 128
    assert np.allclose(last.action, [1.0, -0.2])  # the raw sample, clipped as flown


def test_a_connection_whose_client_has_not_taken_what_was_written_gets_no_frame() -> None:
    """The console's send loop skips a frame while more than MAX_BACKLOG_BYTES wait for that client: asyncio's
    buffer and, on Linux, the socket's send queue (a slow link shows as the latter)."""
    import contextlib
    import socket

    from services.console.main import MAX_BACKLOG_BYTES, TIOCOUTQ, backlog_bytes

    class Transport:  # what backlog_bytes reads of an asyncio transport
        def __init__(self, sock: socket.socket, buffered: int = 0) -> None:
            self.sock, self.buffered = sock, buffered

        def is_closing(self) -> bool:
            return False

        def get_write_buffer_size(self) -> int:
            return self.buffered

        def get_extra_info(self, name: str):
            return self.sock if name == "socket" else None

    with socket.create_server(("127.0.0.1", 0)) as srv, socket.socket() as client:
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a slow link's small window
        client.connect(srv.getsockname())
        conn, _ = srv.accept()
        with conn:
            assert backlog_bytes(Transport(conn)) == 0 and backlog_bytes(None) == 0
            assert backlog_bytes(Transport(conn, MAX_BACKLOG_BYTES + 1)) > MAX_BACKLOG_BYTES
            if TIOCOUTQ is None:
                return
            conn.setblocking(False)
            sent = 0
            with contextlib.suppress(BlockingIOError):
                while sent < 1 << 20:
                    sent += conn.send(b"x" * 4096)
            assert backlog_bytes(Transport(conn)) > MAX_BACKLOG_BYTES  # the client has taken nothing
            client.settimeout(5)
            got = 0
            while got < sent:
                got += len(client.recv(1 << 16))
            wait_for(lambda: backlog_bytes(Transport(conn)) == 0, 5, "the send queue to drain")


# --- the page in a real browser against a live cluster ----------------------------------------------------------


def _get(url: str, headers: dict | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    pytest.importorskip("aiohttp", reason="aiohttp is not installed (extra `console`)")
    from iarl.wire.session import BoundedQueue, open_session, subscribe_to_queue

    root = tmp_path_factory.mktemp("console")
    port, web_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = f"console-{port}"
    common = ["--run", run, "--connect", endpoint]
    mports = {name: free_port() for name in ("learner", "actor0", "console")}
    procs: dict[str, Proc] = {}
    session = None
    sub = None
    try:
        procs["router"] = Proc("router", ["router", "--listen", endpoint], root)
        wait_port(port, 20, procs["router"])
        procs["learner"] = Proc(
            "learner",
            granting_learner_argv(root / "run", ["--metrics-port", str(mports["learner"]), *common]),
            root,
        )  # fmt: skip
        procs["console"] = Proc(
            "console",
            ["console", "--actor", "actor0", "--expert-mode", "never", "--listen", f"127.0.0.1:{web_port}",
             "--metrics-port", str(mports["console"]), *common],
            root,
        )  # fmt: skip
        procs["actor0"] = Proc(
            "actor0",
            ["actor", "--actor", "actor0", "--algo", "dagger", "--metrics-port", str(mports["actor0"]), *common],
            root,
        )  # fmt: skip
        session = open_session("client", [endpoint])
        chunks_q = BoundedQueue(4000, "drop_oldest")
        sub = subscribe_to_queue(session, keys.traj(run, "actor0"), chunks_q)
        base = f"http://127.0.0.1:{web_port}"
        state = lambda: json.loads(_get(base + "/api/state")[1])  # noqa: E731
        wait_port(web_port, 90, procs["console"])
        wait_for(lambda: state()["frames"] > 5, 120, "telemetry at the console", list(procs.values()))
        yield {
            "base": base, "state": state, "run": run, "session": session, "chunks": chunks_q,
            "procs": procs, "mports": mports, "root": root,
        }  # fmt: skip
    finally:
        if sub is not None:
            sub.undeclare()
        if session is not None:
            session.close()
        for name in ("actor0", "console", "learner", "router"):
            if name in procs:
                procs[name].stop()


def _chunks(cluster, seen: list) -> list:
    for msg in cluster["chunks"].drain():
        seen.append(codec.decode_chunk(msg.payload))
    return seen


def _png_stats(png: bytes) -> tuple[float, int]:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32)
    return float(img.std()), len(np.unique(img.reshape(-1, 3), axis=0))


def _wait_text(page, selector: str, text: str, timeout: float) -> None:
    """Poll an element's text from Python: the page's CSP (script-src 'self') forbids Playwright's eval'd waits."""
    wait_for(
        lambda: text in (page.locator(selector).text_content() or ""), timeout, f"{text!r} in {selector}"
    )


def _takeover(cluster, after: int) -> dict | None:
    t = cluster["state"]()["takeovers"]
    return t[after] if len(t) > after else None


@pytest.mark.slow
def test_the_page_draws_the_flight_and_a_person_takes_over_and_hands_back(cluster) -> None:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium; .ci/run does): no browser test")
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed (extra `test`)")
    from playwright.sync_api import sync_playwright

    base, state, procs = cluster["base"], cluster["state"], list(cluster["procs"].values())
    # what the guard refuses: a page of another site (DNS rebinding, cross-site WebSocket)
    assert _get(base + "/", {"Host": f"evil.example:{base.rsplit(':', 1)[1]}"})[0] == 403
    assert _get(base + "/ws", {"Origin": "http://evil.example", "Connection": "Upgrade", "Upgrade": "websocket",
                               "Sec-WebSocket-Version": "13", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})[0] == 403  # fmt: skip
    assert _get(base + "/static/../main.py")[0] == 404

    seen: list = []
    with tempfile.TemporaryDirectory() as profile, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1180, "height": 560},
        )  # fmt: skip
        try:
            page = ctx.new_page()
            page.goto(base + "/", timeout=30_000)
            _wait_text(page, "#who", "flying", 30)

            # (1) frames are drawn: depth view and map are not blank, and the page changes as the drone flies
            # blank = one fill colour. A depth frame of open space is a few grey levels (far walls clip at 10 m),
            # so it needs less variety than the map, which draws obstacles, the drone, its trail and the goal.
            # The map waits for its scene (fetched by the page), so both are polled up to a deadline
            deadline = time.monotonic() + 15.0
            while True:
                time.sleep(0.5)
                depth1, map1 = page.locator("#depth").screenshot(), page.locator("#map").screenshot()
                views = [
                    (name, *_png_stats(png), least)
                    for name, png, least in (("depth", depth1, 4), ("map", map1, 20))
                ]
                blank = [v for v in views if not (v[1] > 10 and v[2] >= v[3])]
                if not blank or time.monotonic() > deadline:
                    break
            for name, std, colours, _least in blank:
                raise AssertionError(
                    f"{name} view still looks blank after 15 s: std {std:.1f}, {colours} colours"
                )
            shot1 = page.screenshot()
            time.sleep(1.5)
            depth2, map2 = page.locator("#depth").screenshot(), page.locator("#map").screenshot()
            assert page.screenshot() != shot1 and (depth2 != depth1 or map2 != map1), (
                "the page did not change"
            )

            # the run's latest evaluation, as the evaluator puts it
            ev = codec.EvalResult(version=3, r_nt=12.5, r_iat=9.25, ir=0.125, collision_rate_nt=0.2,
                                  success_rate_nt=0.4, n_scenes=10)  # fmt: skip
            cluster["session"].put(keys.eval_results(cluster["run"]), codec.encode_eval(ev))
            _wait_text(page, "#eval", "R_NT 12.5", 10)

            # (2) a held key: g = 1 with the key's stick as a_ref, at the learner; releasing hands back
            _chunks(cluster, seen)
            n0 = len(state()["takeovers"])
            page.keyboard.down("KeyW")  # the stick first, so every g = 1 step carries it
            page.keyboard.down("Space")
            wait_for(
                lambda: (_takeover(cluster, n0) or {}).get("first_reply"), 10, "the first g = 1 answer", procs
            )
            _wait_text(page, "#who", "person", 10)
            time.sleep(2.5)  # about 25 steps at real time (--pace 1)
            if os.environ.get("IARL_CONSOLE_SCREENSHOT"):  # how docs/console.png is made
                page.screenshot(path=os.environ["IARL_CONSOLE_SCREENSHOT"])
            page.keyboard.up("Space")
            page.keyboard.up("KeyW")
            first = wait_for(lambda: (t := _takeover(cluster, n0)) and t["first_reply_after_end"] and t, 10,
                             "the hand-back", procs)  # fmt: skip
            assert first["end_reason"] == "released" and first["replies"] >= 10

            def person_steps() -> tuple[np.ndarray, bool]:
                _chunks(cluster, seen)
                steps = [(c.g[i], c.a_ref[i]) for c in seen for i in range(len(c))]
                g = np.array([s[0] for s in steps])
                # handed back: a g = 0 step arrived after the person's last g = 1 step
                handed = bool(g.any()) and not g[np.flatnonzero(g)[-1] :].all()
                return np.array([s[1] for s in steps if s[0] == 1]).reshape(-1, 2), handed

            wait_for(lambda: person_steps()[1] and len(person_steps()[0]) >= first["replies"] - 1, 30,
                     "the take-over's chunks and the hand-back at the learner", procs)  # fmt: skip
            refs, _ = person_steps()
            assert np.allclose(refs, [KEY_STICK, 0.0], atol=1e-6), refs[:5]
            m = scrape(cluster["mports"]["learner"])
            assert (sample_value(m, "iarl_learner_chunks_accepted_total", actor="actor0") or 0) >= 1
            assert sample_value(m, "iarl_rejected_total", kind="traj") is None

            # more presses for the latency's spread
            for _ in range(4):
                page.keyboard.down("Space")
                time.sleep(0.4)
                page.keyboard.up("Space")
                time.sleep(0.3)
            wait_for(lambda: len(state()["takeovers"]) >= n0 + 5 and state()["takeovers"][-1]["ended"], 10,
                     "the short take-overs", procs)  # fmt: skip

            # (3) closing the page mid-take-over ends it within the stated time
            n1 = len(state()["takeovers"])
            page.keyboard.down("Space")
            page.keyboard.down("KeyD")
            wait_for(lambda: (_takeover(cluster, n1) or {}).get("first_reply"), 10, "the take-over", procs)
            time.sleep(0.5)
            t_close = time.time()
            page.close()
            closed = wait_for(lambda: (t := _takeover(cluster, n1)) and t["first_reply_after_end"] and t, 10,
                              "the hand-back after the tab closed", procs)  # fmt: skip
        finally:
            ctx.close()
    assert closed["end_reason"] in (
        "released",
        "closed",
    )  # the page's pagehide handler usually gets a release out
    assert closed["ended"] - t_close < STALE_S, closed
    # the actor's next answer is the fallback's: one step later (0.1 s at --pace 1), unless the actor is
    # between episodes or asking for a grant just then
    assert closed["first_reply_after_end"] - t_close < 1.0, closed

    takeovers = state()["takeovers"][n0:]  # the browser's, before the raw WebSocket ones below
    # a tab that stops sending (frozen, hidden) with the key held: stale after STALE_S, never left held
    stale = _raw_ws_take_over(base, state, close=False)
    assert stale["end_reason"] == "stale"
    # a WebSocket closed with the key held (no release sent): ended at once
    dropped = _raw_ws_take_over(base, state, close=True)
    assert dropped["end_reason"] == "closed" and dropped["end_ms"] < 1000 * STALE_S, dropped

    press = [t["press_to_first_g1_ms"] for t in takeovers if t["press_to_first_g1_ms"] is not None]
    arrival = [t["arrival_to_first_g1_ms"] for t in takeovers if t["arrival_to_first_g1_ms"] is not None]
    assert len(press) >= 6
    print(
        f"\nconsole latency, key press to the actor's first g = 1 step over {len(press)} take-overs: median "
        f"{statistics.median(press):.1f} ms, max {max(press):.1f} ms (browser keydown to the console's first "
        f"g = 1 answer, which the actor flies on arrival); WebSocket arrival to answer: median "
        f"{statistics.median(arrival):.1f} ms; tab closed to take-over ended {1000 * (closed['ended'] - t_close):.0f} ms,"
        f" to the actor's first fallback answer {1000 * (closed['first_reply_after_end'] - t_close):.0f} ms; stale "
        f"input ended {stale['end_ms'] + 100:.0f} ms after the last message (bound {1000 * STALE_S:.0f} ms)"
    )


def _raw_ws_take_over(base: str, state, close: bool) -> dict:
    """One hold message from a raw WebSocket that then stays open and silent (`close=False`: a frozen tab) or
    closes at once (`close=True`: a dropped connection, no release sent)."""
    import asyncio

    import aiohttp

    n = len(state()["takeovers"])
    result: dict = {}

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            ws = await s.ws_connect(base.replace("http", "ws") + "/ws")
            await ws.send_str(_msg(seq=1, hold=True, pitch=0.6))
            await asyncio.sleep(0.1)
            result["sent"] = time.time()
            if close:
                await ws.close()
            end = time.monotonic() + 5
            while time.monotonic() < end:
                t = await asyncio.to_thread(_takeover, {"state": state}, n)
                if t and t["ended"]:
                    result.update(t)
                    break
                await asyncio.sleep(0.05)
            await ws.close()

    th = threading.Thread(target=lambda: asyncio.run(go()), daemon=True)
    th.start()
    th.join(timeout=15)
    assert result.get("ended"), f"the take-over did not end: {result}"
    result["end_ms"] = 1000 * (result["ended"] - result["sent"])
    if not close:  # stale STALE_S after the hold message, which went out 0.1 s before "sent"
        assert 1000 * STALE_S - 150 <= result["end_ms"] <= 1000 * STALE_S + 150, result
    return result


def _ws_frames(base: str, seconds: float, draw_s: float | None) -> list[tuple[float, dict]]:
    """(arrival, frame) of every frame one raw WebSocket gets in `seconds`. `draw_s`: it says it drew each frame
    that long after its arrival, as a slow page would (None: it never says, as a plain client)."""
    import asyncio

    import aiohttp

    got: list[tuple[float, dict]] = []

    async def go() -> None:
        async with aiohttp.ClientSession() as s:
            ws = await s.ws_connect(base.replace("http", "ws") + "/ws")
            if draw_s is not None:  # as the page does on open: it will say what it drew
                await ws.send_str(json.dumps({"type": "drawn", "n": 0}))
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    msg = await ws.receive(timeout=max(0.01, end - time.monotonic()))
                except asyncio.TimeoutError:
                    break
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                data = json.loads(msg.data)
                if data.get("type") != "frame":
                    continue
                got.append((time.time(), data))
                if draw_s is not None:
                    await asyncio.sleep(draw_s)  # the page's slow script
                    await ws.send_str(json.dumps({"type": "drawn", "n": data["n"]}))
            await ws.close()

    th = threading.Thread(target=lambda: asyncio.run(go()), daemon=True)
    th.start()
    th.join(timeout=seconds + 15)
    return got


@pytest.mark.slow
def test_a_slow_page_gets_the_newest_frame_when_it_has_drawn_the_last_not_a_queue(cluster) -> None:
    """A page that takes 0.5 s to draw a frame and says so gets about two frames a second, each as fresh as a
    fast page's (the console's frame window), while a client that never says is sent frames at the actor's
    telemetry rate."""
    from services.console.main import FRAME_WINDOW

    draw_s, seconds = 0.5, 6.0
    slow = _ws_frames(cluster["base"], seconds, draw_s)
    plain = _ws_frames(cluster["base"], 3.0, None)
    assert len(plain) >= 10, f"a plain client got {len(plain)} frames in 3 s"  # ~10 Hz of telemetry
    assert 4 <= len(slow) <= seconds / draw_s + FRAME_WINDOW + 1, len(slow)
    # each frame it gets is the newest, not one queued behind its slow drawing: its age on arrival (from the
    # actor's step) stays that of a fast client's, where a queue would grow by about 0.4 s per frame
    ages = [arrived - f["t"] for arrived, f in slow]
    plain_ages = [arrived - f["t"] for arrived, f in plain]
    assert max(ages[2:]) < max(plain_ages) + draw_s + 0.3, (ages, plain_ages)
    assert np.all(np.diff([f["n"] for _, f in slow]) > 0)  # the frames move on, skipping those it missed


@pytest.mark.slow
def test_a_watch_only_console_behind_a_token(cluster) -> None:
    """A second console on the same actor: `--watch` serves no expert key (so it can watch an actor whose expert
    runs elsewhere), and with a token nothing is served without it."""
    from services.console.main import is_loopback, parse_listen

    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")
    assert parse_listen("[::1]:8080") == ("::1", 8080)
    port, token = free_port(), "t" * 8 + "0123456789abcdef"
    argv = ["console", "--actor", "actor0", "--watch", "--listen", f"127.0.0.1:{port}", "--token", token]
    argv += ["--run", cluster["run"], "--connect", cluster["procs"]["router"].argv[-1]]
    proc = Proc("console-watch", argv, cluster["root"])
    try:
        wait_port(port, 90, proc)
        base = f"http://127.0.0.1:{port}"
        assert _get(base + "/")[0] == 401 and _get(base + "/api/state")[0] == 401
        assert _get(base + "/api/state?token=" + "x" * len(token))[0] == 401
        req = urllib.request.Request(base + "/?token=" + token)
        with urllib.request.urlopen(req, timeout=5) as r:
            assert r.status == 200 and "iarl pilot console" in r.read().decode()
            cookie = r.headers["Set-Cookie"].split(";")[0]
            assert "HttpOnly" in r.headers["Set-Cookie"] and "SameSite=Strict" in r.headers["Set-Cookie"]
            assert "script-src 'self'" in r.headers["Content-Security-Policy"]
        state = lambda: json.loads(_get(base + "/api/state", {"Cookie": cookie})[1])  # noqa: E731
        wait_for(lambda: state()["frames"] > 3, 30, "telemetry at the watching console", [proc])
        assert state()["watch"] is True and state()["takeovers"] == []
    finally:
        proc.stop()
