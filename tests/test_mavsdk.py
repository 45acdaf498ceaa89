"""The real-drone path: the MAVSDK actor against `iarl sitl`, the PX4-like MAVLink vehicle emulator.

Unit tests first (RC calibration, frames, the depth message, the spool, the emulator's PX4 rules), then real
processes on 127.0.0.1: a router, a learner, emulators and MAVSDK actors. One flight serves the end-to-end,
clamp and spool tests in order; two more flights show the stale-depth hold and the geofence.
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cluster_util import Proc, free_port, sample_value, try_scrape, wait_for, wait_port

from iarl.mavlink import frames, px4
from iarl.mavlink.depth import decode_depth, encode_depth
from iarl.wire.codec import WireError
from services.actor.spool import Spool

EPS = 1e-6
CLAMP = 0.1


# --- unit tests --------------------------------------------------------------------------------------------------


def test_rc_calibration_normalises_each_side_of_trim_and_inverts_for_the_emulated_pilot():
    ch = px4.RcChannel(min=1100, trim=1510, max=1900, rev=-1.0, dz=10)
    assert ch.normalise(1510) == 0.0 and ch.normalise(1519) == 0.0  # inside the dead zone
    assert ch.normalise(1900) == -1.0 and ch.normalise(1100) == 1.0  # reversed
    assert ch.normalise(2100) == -1.0  # beyond the calibration: clipped
    for v in np.linspace(-1, 1, 41):
        assert abs(ch.normalise(ch.pwm(v)) - v) <= 1.0 / 380 + 1e-9  # one microsecond of the shorter side
    stick = px4.StickMap(roll_channel=1, pitch_channel=2, roll=px4.RcChannel(), pitch=ch)
    assert stick.a_ref({1: 2000, 2: ch.pwm(0.5)}) == pytest.approx((0.5, 1.0), abs=3e-3)
    assert stick.a_ref({1: 1500}) is None and stick.a_ref({1: 0, 2: 1500}) is None  # missing / unused


def test_px4_custom_modes_round_trip_and_match_do_set_mode():
    for name in px4.MODES:
        assert px4.mode_name(px4.custom_mode(name)) == name
    assert px4.mode_of_set_mode(6, 0) == "OFFBOARD" and px4.mode_of_set_mode(4, 3) == "HOLD"
    assert px4.mode_name(0) == "UNKNOWN"


def test_frames_quaternions_and_the_entry_frame():
    for r, p, y in ((0.1, -0.05, 1.0), (-0.3, 0.2, -2.5), (0.0, 0.0, 3.0)):
        assert frames.quaternion_to_euler(frames.euler_to_quaternion(r, p, y)) == pytest.approx(
            (r, p, y), abs=1e-9
        )
    yaw = math.radians(30)
    f = frames.EntryFrame(3.0, 4.0, -1.0, yaw)
    n, e = frames.heading_offset_to_ned(2.0, 0.5, yaw)
    s = f.state(3 + n, 4 + e, -1.2, n, e, 0.1, 0.05, 0.02, yaw + 0.1)
    # 2 m ahead and 0.5 m right of the entry point is 2 m along the simulation's heading (+y), 0.5 m to +x
    assert (s.x, s.y, s.z) == pytest.approx((5.5, 1.0, 1.2))
    assert (s.vx, s.vy, s.vz) == pytest.approx((0.5, 2.0, -0.1))
    assert s.pitch == pytest.approx(-0.02) and s.roll == pytest.approx(
        0.05
    )  # FRD nose-up is the sim's -pitch
    assert s.yaw == pytest.approx(math.pi / 2 - 0.1)  # turning right (clockwise) lowers the sim's yaw


def test_depth_message_round_trips_and_rejects_bad_frames():
    d = np.random.default_rng(0).uniform(0.1, 10, (30, 45)).astype(np.float32)
    f = decode_depth(encode_depth(123.5, 7, d))
    assert f.stamp == 123.5 and f.frame == 7 and np.array_equal(f.depth, d)
    with pytest.raises(ValueError):
        encode_depth(0.0, 0, np.full((30, 45), np.nan))
    import msgpack

    good = msgpack.unpackb(encode_depth(1.0, 1, d), raw=False)
    for bad, reason in (
        (b"\x00" * 10, "not_msgpack"),
        (b"\x00" * 70_000, "oversized"),
        (msgpack.packb({**good, "schema": "traj"}), "bad_schema"),
        (msgpack.packb({**good, "v": 2}), "bad_version"),
        (msgpack.packb({k: v for k, v in good.items() if k != "stamp"}), "missing_field"),
        (msgpack.packb({**good, "depth": {**good["depth"], "shape": [45, 30]}}), "bad_shape"),
        (encode_depth(1.0, 1, d).replace(d[0, :1].tobytes(), np.float32(np.nan).tobytes()), "non_finite"),
    ):
        with pytest.raises(WireError) as e:
            decode_depth(bad)
        assert e.value.reason == reason


def test_spool_writes_atomically_resends_with_backoff_deletes_on_ack_and_survives_a_restart(tmp_path):
    clock = [100.0]
    sp = Spool(tmp_path, resend_after_s=2.0, max_backoff_s=8.0, clock=lambda: clock[0])
    for seq in (5, 6, 7):
        sp.put(seq, 3, b"chunk%d" % seq)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{s:020d}-v3.chunk" for s in (5, 6, 7)]
    assert sp.take_due(10) == []  # just sent by the caller
    clock[0] += 2.0
    assert [s for s, _ in sp.take_due(2)] == [5, 6]  # oldest first, rate-limited
    assert [s for s, _ in sp.take_due(10)] == [7]
    clock[0] += 2.0
    assert sp.take_due(10) == []  # backed off to 4 s
    clock[0] += 2.0
    assert [d for _, d in sp.take_due(10)] == [b"chunk5", b"chunk6", b"chunk7"]
    assert sp.ack_ranges([(4, 5), (7, 9)]) == 2 and len(sp) == 1
    (tmp_path / ".8.tmp").write_bytes(b"half a chunk")  # a crash mid-write
    again = Spool(tmp_path, clock=lambda: clock[0])
    assert [s for s, _ in again.take_due(10)] == [6]  # due at once after a restart
    assert not (tmp_path / ".8.tmp").exists()
    small = Spool(tmp_path / "small", max_bytes=10)
    for seq in range(4):
        small.put(seq, 1, b"12345")
    assert sorted(small.entries) == [2, 3] and small.evicted == 2
    clock[0] += 30.0
    assert [s for s, _ in again.take_due(10)] == [6]
    assert again.take_due(10) == []  # backed off
    again.reset_backoff()  # a learner came up: the backlog is due at once
    assert [s for s, _ in again.take_due(10)] == [6]
    again.put(9, 4, b"newer")
    assert again.retire(4) == [6] and sorted(again.entries) == [9]  # too old for the learner: kept aside
    assert (tmp_path / "stale" / f"{6:020d}-v3.chunk").read_bytes() == b"chunk6"


def _vehicle(events):
    pytest.importorskip("pymavlink")
    from pymavlink.dialects.v20 import common as mav

    from iarl.mavlink.vehicle import EmulatedVehicle

    out: list[bytes] = []
    v = EmulatedVehicle(out.append, on_event=events.append, now=0.0)
    gcs = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    return v, gcs, out, mav


def _acks(v, out, mav):
    parser = mav.MAVLink(None)
    acks = []
    for data in out:
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_ACK":
                acks.append((m.command, m.result))
    out.clear()
    return acks


def test_emulator_refuses_offboard_without_a_setpoint_stream_and_falls_back_to_hold_when_it_stops():
    events: list[dict] = []
    v, gcs, out, mav = _vehicle(events)
    arm = gcs.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    offboard = gcs.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    v.receive(arm.pack(gcs), 0.1)
    v.receive(offboard.pack(gcs), 0.2)
    assert v.armed and v.mode == "POSCTL"
    assert _acks(v, out, mav) == [(400, 0), (176, mav.MAV_RESULT_TEMPORARILY_REJECTED)]
    q = frames.euler_to_quaternion(0.05, -0.08, 0.0)
    sp = gcs.set_attitude_target_encode(0, 1, 1, 7, q, 0, 0, 0, 0.5)
    v.receive(sp.pack(gcs), 0.3)
    v.receive(offboard.pack(gcs), 0.4)
    assert v.mode == "OFFBOARD" and _acks(v, out, mav) == [(176, 0)]
    setpoint = next(e for e in events if e["type"] == "setpoint")
    assert (setpoint["roll"], setpoint["pitch"]) == pytest.approx((0.05, -0.08), abs=1e-6)
    v.tick(1.2)
    assert v.mode == "OFFBOARD" and v.state.roll > 0.02 and v.state.pitch > 0.02  # FRD nose-down = sim +pitch
    v.tick(1.5)  # 1.1 s without a setpoint: COM_OF_LOSS_T
    assert v.mode == "HOLD"
    assert [e["by"] for e in events if e["type"] == "mode"] == ["command", "failsafe"]


def test_emulator_armed_on_the_ground_stays_there_unless_arming_means_take_off():
    pytest.importorskip("pymavlink")
    from pymavlink.dialects.v20 import common as mav

    from iarl.mavlink.vehicle import EmulatedVehicle

    gcs = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    arm = gcs.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    for takeoff, in_air in ((False, False), (True, True)):
        v = EmulatedVehicle(lambda _b: None, now=0.0, takeoff_on_arm=takeoff)
        v.receive(arm.pack(gcs), 0.1)
        v.tick(1.0)
        assert v.armed and v.in_air is in_air
        assert v.ned()[2] == pytest.approx(-v.cfg.height if takeoff else 0.0, abs=0.05)


def test_a_blocking_mavsdk_call_gives_way_to_stop_within_a_fraction_of_a_second():
    from services.actor.mavsdk_vehicle import Interrupted, wait_call

    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    t = time.monotonic()
    with pytest.raises(Interrupted):
        wait_call(lambda: time.sleep(5), stop, "param X", 10.0)
    assert 0.29 <= time.monotonic() - t <= 0.3 + 0.5  # polled every 0.1 s (margin for a loaded machine)
    with pytest.raises(TimeoutError):
        wait_call(lambda: time.sleep(5), threading.Event(), "param Y", 0.3)
    with pytest.raises(KeyError):  # the call's own error reaches the caller
        wait_call(lambda: {}["x"], threading.Event(), "param Z", 1.0)


def test_readmes_say_what_a_drone_needs():
    root = Path(__file__).resolve().parent.parent
    for name in ("README.md", "deploy/README.md"):
        text = " ".join((root / name).read_text().split())
        for needed in (
            "RC_MAP_ROLL",
            "RC_MAP_PITCH",
            "RC_MAP_FLTMODE",
            "COM_FLTMODE1..6",
            "`iarl/<run>/depth/<actor>`",
            "DISTANCE_SENSOR",
            "270 (left), 0 (front) and 90 (right)",
        ):
            assert needed in text, f"{name} does not say {needed!r}"


# --- processes ------------------------------------------------------------------------------------------------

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


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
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


def check_alive(*procs: Proc) -> None:
    """Fail at once, with its log, when a child has died (rather than at the end of a wait)."""
    for p in procs:
        if not p.alive():
            raise AssertionError(f"{p.name} exited with {p.proc.returncode}:\n{p.text()[-3000:]}")


def mode_events(record: list[dict]) -> list[dict]:
    return [e for e in record if e["type"] == "mode"]


def setpoints(record: list[dict]) -> list[dict]:
    return [e for e in record if e["type"] == "setpoint"]


TAKEOVER_AT, TAKEOVER_FOR = 4.0, 3.0


@pytest.fixture(scope="module")
def flight(cluster):
    """Scene 0, the pilot takes over 4 s after the first OFFBOARD for 3 s flying pi_ref's a_ref."""
    f = start_flight(
        cluster, "drone0",
        ["--scene", "0", "--takeover", f"{TAKEOVER_AT}:{TAKEOVER_FOR}", "--handover-after", "1"],
        ["--arm", "--max-learner-gap", "0"],
    )  # fmt: skip
    procs = [f["sitl"], f["actor"], cluster["procs"]["learner"]]

    def handed_back_and_flying():
        check_alive(f["sitl"], f["actor"])
        rec = read_record(f["record"])
        take = [e for e in mode_events(rec) if e["by"] == "pilot" and e["to"] == "ALTCTL"]
        back = [e for e in mode_events(rec) if e["by"] == "pilot" and e["to"] == "OFFBOARD"]
        back = [e for e in back if take and e["t"] > take[0]["t"]]  # not the hand-over at the start
        return back and any(e["t"] > back[0]["t"] + 2.0 for e in setpoints(rec))

    wait_for(handed_back_and_flying, 150, "the pilot's take-over and hand-back, then 2 s of flight", procs)
    return f


@pytest.mark.slow
def test_end_to_end_arms_flies_offboard_and_records_the_pilots_takeover_as_g1_with_its_sticks(
    cluster, flight
):
    rec = read_record(flight["record"])
    modes = mode_events(rec)
    arm = next(e for e in rec if e["type"] == "arm")
    # the actor takes the vehicle only on the pilot's hand-back (the mode switch to OFFBOARD), with a setpoint
    entry = next(e for e in modes if e["to"] == "OFFBOARD")
    assert arm["by"] == "command" and entry["by"] == "pilot" and arm["t"] <= entry["t"]
    assert not [e for e in setpoints(rec) if e["t"] < entry["t"]]  # nothing sent before the hand-back
    entry = {"t": setpoints(rec)[0]["t"]}  # the first flown OFFBOARD (the take-over windows count from it)
    take = next(e for e in modes if e["by"] == "pilot" and e["to"] == "ALTCTL")
    back = next(e for e in modes if e["by"] == "pilot" and e["to"] == "OFFBOARD" and e["t"] > take["t"])
    assert take["t"] - entry["t"] == pytest.approx(TAKEOVER_AT, abs=0.3)
    # the actor stops sending once it sees the pilot's mode, and resumes after the hand-back
    assert not [e for e in setpoints(rec) if take["t"] + 1.0 < e["t"] < back["t"]]
    assert [e for e in setpoints(rec) if back["t"] < e["t"] < back["t"] + 1.0]
    assert not [e for e in modes if e["by"] == "failsafe"]

    tap = cluster["tap"]
    sticks = np.array([e["a_ref_rc"] for e in rec if e["type"] == "stick"])
    assert len(sticks) > 10 and np.abs(sticks).max() > 0.05  # pi_ref really moved the sticks

    def recorded_takeover():
        chunks = tap.of("drone0")
        g = np.concatenate([c.g for c in chunks]) if chunks else np.zeros(0)
        return chunks if g.sum() >= 0.6 * TAKEOVER_FOR * 10 and g[-1] == 0 else None

    chunks = wait_for(recorded_takeover, 60, "the take-over's chunks", [flight["actor"]])
    g = np.concatenate([c.g for c in chunks])
    a_ref = np.concatenate([c.a_ref for c in chunks])
    action = np.concatenate([c.action for c in chunks])
    assert 0.6 * TAKEOVER_FOR * 10 <= g.sum() <= 1.2 * TAKEOVER_FOR * 10 + 3
    ones = np.flatnonzero(g)
    assert (np.diff(ones) == 1).all() and g[: ones[0]].sum() == 0  # one contiguous intervention after g = 0
    # every a_ref under the pilot is a stick position the emulated pilot set (read back through RC_CHANNELS)
    # (the first step may still read the centred sticks the pilot had when flipping the switch)
    moved = [a for a in a_ref[ones] if a.any()]
    assert len(moved) >= len(ones) - 2
    for a in moved:
        assert np.abs(sticks - a).max(axis=1).min() < 1e-4
    assert np.array_equal(action[ones], a_ref[ones])  # a_mix is the pilot's action where g = 1
    assert not a_ref[g == 0].any()
    assert all(c.scenario == 1000 and c.state.shape[0] == 4 for c in chunks)

    def accepted():
        m = try_scrape(cluster["ports"]["learner"])
        return m is not None and (sample_value(m, "iarl_learner_chunks_accepted", actor="drone0") or 0) > 0

    wait_for(accepted, 30, "the learner to accept drone0's chunks", [cluster["procs"]["learner"]])


@pytest.mark.slow
def test_the_flight_is_on_the_pilot_consoles_telemetry_at_a_bounded_rate_with_the_pilots_sticks(
    cluster, flight
):
    from iarl.wire.telemetry import PERIOD_S

    tel = cluster["tap"].telemetry_of("drone0")
    assert len(tel) > 20, "the MAVSDK actor put no telemetry for the pilot console"
    msgs = [m for _, m in tel]
    assert {m.backend for m in msgs} == {"mavsdk"} and {m.scenario for m in msgs} == {-1}  # no known map
    span = tel[-1][0] - tel[0][0]
    assert len(tel) <= span / PERIOD_S + 3  # the tap's bound, 10 Hz, whatever the actor's step rate
    assert any(m.depth.max() > m.depth.min() for m in msgs)  # the camera's depth, not a blank image
    sticks = np.array([e["a_ref_rc"] for e in read_record(flight["record"]) if e["type"] == "stick"])
    piloted = [m for m in msgs if m.g == 1]
    assert piloted and all(m.p == 1.0 for m in piloted)  # the radio's pilot, not a probability
    moved = [m.a_ref for m in piloted if m.a_ref.any()]
    assert moved and all(np.abs(sticks - a).max(axis=1).min() < 1e-4 for a in moved)
    flown = [m for m in msgs if m.g == 0]
    assert flown and not any(m.a_ref.any() for m in flown)  # no pilot input while the policy flies
    # the position is the simulation's frame of the entry: the drone starts near the scene's start, flies on
    assert max(m.interventions for m in msgs) >= len(piloted)
    assert max(float(np.hypot(*(m.pos[:2] - msgs[0].pos[:2]))) for m in msgs) > 0.5


@pytest.mark.slow
def test_commanded_tilt_never_exceeds_the_clamp(flight):
    sp = setpoints(read_record(flight["record"]))
    tilt = np.array([[abs(e["roll"]), abs(e["pitch"])] for e in sp])
    assert len(tilt) > 50
    assert tilt.max() <= CLAMP + EPS
    assert (tilt >= CLAMP - 1e-4).any()  # the untrained policy's samples do hit the clamp


@pytest.mark.slow
def test_spool_delivers_every_chunk_exactly_once_across_a_learner_outage(cluster, flight):
    procs, tap = cluster["procs"], cluster["tap"]
    spool = flight["spool"]
    files = lambda: sorted(p.name for p in spool.glob("*.chunk"))  # noqa: E731
    procs["learner"].kill()  # a crash: no goodbye, no last ack
    down = time.monotonic()
    # chunks recorded while no learner runs pile up in the spool (those before the crash may still be there too:
    # nothing is acked before a checkpoint holds it)
    recorded_since_crash = lambda: [  # noqa: E731
        s for (actor, s), t in tap.first_seen.items() if actor == "drone0" and t > down
    ]
    wait_for(
        lambda: len(recorded_since_crash()) >= 2 and len(files()) >= 2,
        30,
        "chunks piling up in the spool",
        [flight["actor"]],
    )
    procs["learner"] = Proc("learner", cluster["learner_argv"], cluster["logs"])
    up = time.monotonic()
    wait_for(
        lambda: any(t > up for t, _ in tap.acked("drone0")),
        60,
        "acks from the restarted learner",
        [procs["learner"]],
    )
    during_outage = {s for (actor, s), t in tap.first_seen.items() if actor == "drone0" and down < t < up}
    # the learner acks a chunk only once the checkpoint holding its update is on disk: wait for the chunks
    # recorded during the outage to be trained, checkpointed and acknowledged (their files leave the spool)
    wait_for(
        lambda: during_outage and during_outage <= {s for t, s in tap.acked("drone0") if t > up},
        90,
        "the outage's chunks acknowledged after a checkpoint",
        [flight["actor"], procs["learner"]],
    )
    # a clean stop ends offboard, records the last chunk and waits a moment for acks; chunks of an iteration the
    # learner has not trained yet stay in the spool, unacknowledged, for the actor's next start
    assert flight["actor"].stop(timeout=20) == 0
    seq_of = lambda name: int(name.split("-v")[0])  # noqa: E731
    left = {seq_of(n) for n in files()}
    published = {c.seq for c in tap.of("drone0")}
    acks = tap.acked("drone0")
    first = {s for t, s in acks if t < down}  # acknowledged by the learner that crashed
    second = {s for t, s in acks if t > up}  # by the restarted one
    assert not left & (first | second), "an acknowledged chunk was kept in the spool"
    assert first | second | left == published  # every chunk recorded reached a learner or waits in the spool
    assert not first & second  # and once acknowledged, it was never taken again
    assert during_outage <= second  # recorded during the outage, delivered after it

    def second_learner_took_each_once():
        m = try_scrape(cluster["ports"]["learner"])
        count = m and sample_value(m, "iarl_learner_chunks_accepted", actor="drone0")
        acked = {s for t, s in tap.acked("drone0") if t > up}
        # each chunk counted once: every acknowledged one, plus at most the untrained ones left in the spool
        return count is not None and len(acked) <= count <= len(acked | left)

    wait_for(
        second_learner_took_each_once,
        5,
        "the restarted learner's count to match its acks and the spool",
        [procs["learner"]],
    )
    log = flight["actor"].text()
    assert "ending offboard, Hold" in log
    flight["sitl"].stop()


@pytest.fixture(scope="module")
def safety_flights(cluster):
    stale = start_flight(
        cluster,
        "stale",
        ["--scene", "empty", "--pilot-stick", "0,0", "--depth-pause", "3:5", "--handover-after", "1"],
        ["--arm", "--hold-timeout", "1.5"],
    )
    fence = start_flight(
        cluster,
        "fence",
        ["--scene", "empty", "--pilot-stick", "0,0", "--wind", "0.5,0", "--handover-after", "1"],
        ["--arm", "--geofence", "1.0"],
    )
    switch = start_flight(
        cluster, "switch",
        ["--armed", "--scene", "empty", "--pilot-stick", "0.4,-0.3", "--takeover", "2:2", "--handback", "channel", "--handback-channel", "7", "--handover-after", "1"],
        ["--handback-channel", "7"],
    )  # fmt: skip
    yield stale, fence, switch
    for f in (stale, fence, switch):
        f["actor"].stop()
        f["sitl"].stop()


@pytest.mark.slow
def test_stale_depth_makes_the_actor_hold_level_then_command_hold(cluster, safety_flights):
    stale, _, _ = safety_flights
    procs = [stale["sitl"], stale["actor"]]

    def held():
        check_alive(*procs)
        rec = read_record(stale["record"])
        return rec if any(e["to"] == "HOLD" for e in mode_events(rec)) else None

    rec = wait_for(held, 150, "the stale-depth Hold", procs)
    pause = next(e for e in rec if e["type"] == "depth_pause")["t"]
    hold = next(e for e in mode_events(rec) if e["to"] == "HOLD")
    assert hold["by"] == "command"  # the actor's, not the vehicle's offboard-loss failsafe
    assert (
        pause + 0.5 + 1.5 - 0.3 <= hold["t"] <= pause + 0.5 + 1.5 + 2.0
    )  # --max-obs-age, then --hold-timeout
    level = [e for e in setpoints(rec) if pause + 0.8 < e["t"] < hold["t"] - 0.1]
    assert len(level) >= 5 and all(abs(e["roll"]) < EPS and abs(e["pitch"]) < EPS for e in level)
    before = [e for e in setpoints(rec) if e["t"] < pause]
    assert any(abs(e["roll"]) > 0.01 for e in before)  # it was flying the policy until then
    assert "holding level: depth image" in stale["actor"].text()


@pytest.mark.slow
def test_leaving_the_geofence_ends_offboard(cluster, safety_flights):
    _, fence, _ = safety_flights
    procs = [fence["sitl"], fence["actor"]]

    def fenced():
        check_alive(*procs)
        rec = read_record(fence["record"])
        hold = [e for e in mode_events(rec) if e["to"] == "HOLD"]
        return (rec, hold[0]) if hold and rec[-1]["t"] > hold[0]["t"] + 1.0 else None

    rec, hold = wait_for(fenced, 150, "the geofence Hold", procs)
    assert hold["by"] == "command" and hold["from"] == "OFFBOARD"
    # heading north: forward is north, right is east; the wind pushes it east, out of the 1 m box
    off = [
        max(abs(e["ned"][0]), abs(e["ned"][1]))
        for e in rec
        if e["type"] == "state" and abs(e["t"] - hold["t"]) < 0.6
    ]
    assert off and max(off) >= 0.9
    assert not [e for e in setpoints(rec) if e["t"] > hold["t"] + 0.5]  # offboard ended: no more setpoints
    assert "geofence" in fence["actor"].text()
    for f in safety_flights:
        sp = setpoints(read_record(f["record"]))
        assert max(max(abs(e["roll"]), abs(e["pitch"])) for e in sp) <= CLAMP + EPS


@pytest.mark.slow
def test_pilot_hands_back_with_the_switch_and_the_actor_never_arms_unasked(cluster, safety_flights):
    switch = safety_flights[2]
    procs = [switch["sitl"], switch["actor"]]

    def handed_back():
        check_alive(*procs)
        rec = read_record(switch["record"])
        entries = [e for e in mode_events(rec) if e["to"] == "OFFBOARD" and e["by"] == "command"]
        return rec if len(entries) >= 2 and rec[-1]["t"] > entries[1]["t"] + 3.0 else None

    rec = wait_for(handed_back, 150, "the hand-back by switch and 3 s of flight after it", procs)
    assert not [e for e in rec if e["type"] == "arm" or (e["type"] == "command" and e["command"] == 400)]
    take = next(e for e in rec if e["type"] == "takeover")
    pulse = next(e for e in rec if e["type"] == "handback_switch" and e["t"] > take["t"])
    entry = [e for e in mode_events(rec) if e["to"] == "OFFBOARD" and e["by"] == "command"][1]
    assert pulse["t"] < entry["t"] < pulse["t"] + 1.0  # the actor restarted offboard on the switch
    assert next(e for e in setpoints(rec) if e["t"] > pulse["t"])["t"] <= entry["t"]  # a setpoint first

    def chunks_after_handback():
        chunks = cluster["tap"].of("switch")
        g = np.concatenate([c.g for c in chunks]) if chunks else np.zeros(0)
        return chunks if g.sum() >= 12 and g[-1] == 0 else None

    chunks = wait_for(chunks_after_handback, 30, "switch's chunks", procs)
    g = np.concatenate([c.g for c in chunks]).astype(bool)
    a_ref = np.concatenate([c.a_ref for c in chunks])[g]
    sticks = np.array([e["a_ref_rc"] for e in rec if e["type"] == "stick"])
    assert np.allclose(sticks, sticks[0]) and sticks[0] == pytest.approx([0.4, -0.3], abs=3e-3)
    moved = a_ref[a_ref.any(axis=1)]
    assert len(moved) >= g.sum() - 2 and np.allclose(moved, sticks[0], atol=1e-4)
    m = try_scrape(switch["metrics"])
    assert m is not None and sample_value(m, "iarl_actor_interventions", actor="switch") == g.sum()


# --- the transitions: hand-back, start-up, take-over timing, landing, arming, link loss, the port, signals -----


def test_px4_mode_slots_follow_rc_update_and_the_emulated_switch_selects_each_mode():
    # PX4 rc_update: -1 is slot 1, the centre slot 4, +1 slot 6 (six slots over [-1.05, 1.05])
    assert [px4.mode_slot(v) for v in (-1.0, -0.7, -0.3, 0.0, 0.3, 0.7, 1.0)] == [1, 2, 3, 4, 5, 6, 6]
    sw = px4.ModeSwitch(5, px4.RcChannel(), ("POSCTL", None, "MANUAL", "ALTCTL", "HOLD", "OFFBOARD"))
    for mode in ("POSCTL", "MANUAL", "ALTCTL", "HOLD", "OFFBOARD"):
        assert sw.selected({5: sw.pwm_for(mode)}) == mode
    assert sw.selected({5: 1200}) is None and sw.selected({}) is None  # unassigned slot / no signal
    offb = px4.ModeSwitch(0, offboard_channel=8, offboard_th=0.75)
    assert offb.offboard_on({8: 1950}) is True and offb.offboard_on({8: 1500}) is False


def test_entry_gate_refuses_each_missing_condition_and_the_watchers_need_a_watched_transition():
    from services.actor.mavsdk_safety import Fitness, HandbackWatcher, TakeoverGuard, entry_refusal

    ok = dict(link_up=True, armed=True, in_air=True, altitude=1.0, alt_band=(0.5, 3.0), outside=None,
              observations=None, weights=True)  # fmt: skip
    assert entry_refusal(Fitness(**ok)) is None
    for change, words in (
        ({"link_up": False}, "link"),
        ({"armed": False}, "disarmed"),
        ({"in_air": False}, "ground"),
        ({"altitude": 0.1}, "altitude"),
        ({"outside": "geofence: 11 m"}, "geofence"),
        ({"observations": "no depth image yet"}, "depth"),
        ({"weights": False}, "weights"),
    ):
        assert words in entry_refusal(Fitness(**(ok | change)))
    w = HandbackWatcher(lambda rc: rc.get(7, 0) > 1700)
    assert not w.update({7: 1900}, True)  # already high at start-up: not a hand-back
    assert not w.update({7: 1100}, True) and w.update({7: 1900}, True)  # low -> high, watched
    w.reset()  # a Hold: the switch left high is no hand-back
    assert not w.update({7: 1900}, True) and not w.update({7: 1900}, False)
    sw = px4.ModeSwitch(5, px4.RcChannel(), ("POSCTL", None, None, "ALTCTL", None, "OFFBOARD"))
    g = TakeoverGuard(sw)
    g.arm({5: sw.pwm_for("OFFBOARD")})
    g.on_rc({5: sw.pwm_for("OFFBOARD")}, 1.0)
    assert not g.blocked()
    g.on_rc({5: sw.pwm_for("ALTCTL")}, 2.0)
    assert g.blocked() and g.seen() == (2.0, "ALTCTL")


def test_vehicle_streams_stopping_together_are_the_links_silence_however_their_last_messages_were_spaced():
    from types import SimpleNamespace

    from services.actor.mavsdk_machine import LINK_SILENT, MavsdkActor, hold_reason
    from services.actor.mavsdk_telemetry import Snapshot

    now = 100.0
    depth = SimpleNamespace(frame=SimpleNamespace(stamp=time.time()), arrived=now)
    uplink = SimpleNamespace(depth=depth, learner_gone_for=lambda _now: None)
    actor = MavsdkActor(
        SimpleNamespace(max_obs_age=0.5, handback_channel=7), threading.Event(), vehicle=None, uplink=uplink,
        episodes=None, m={"obs_age": SimpleNamespace(set=lambda _v: None)}, guard=None, stick=None, switch=None,
        hover=0.5, sim=SimpleNamespace(goal=(0.0, 12.0)),
    )  # fmt: skip

    def snap(pos_t, rc_t, ranges_t, hb_t):
        return Snapshot("OFFBOARD", hb_t, True, True, (0.0,) * 6, pos_t, (0.0,) * 3, pos_t, {}, rc_t,
                        (4.0, 4.0, 4.0), (ranges_t,) * 3)  # fmt: skip

    # the link goes at 100.0: the 10 Hz ranges last came 0.1 s before the 20 Hz position, HEARTBEAT 0.8 s before
    blackout = snap(pos_t=99.99, rc_t=99.95, ranges_t=99.89, hb_t=99.2)
    assert actor.problems(99.99 + 0.2, blackout) == []  # nothing is stale yet
    for t in (100.4, 100.5, 101.0):  # the ranges are past --max-obs-age, the position nearly or also
        depth.arrived = t  # the camera's images still come (over Zenoh, not the vehicle's link)
        problems = actor.problems(t, blackout)
        assert len(problems) == 1 and problems[0].startswith(LINK_SILENT), problems
        assert hold_reason(problems[0]) == "link"
    # the range sensors stopping while the rest keeps coming is theirs
    depth.arrived = now
    problems = actor.problems(now, snap(pos_t=99.99, rc_t=99.95, ranges_t=99.3, hb_t=99.5))
    assert [p.split(" stale")[0] for p in problems] == [
        "range sensor left",
        "range sensor front",
        "range sensor right",
    ]
    assert hold_reason(problems[0]) == "ranges"
    (problem,) = actor.problems(now, snap(pos_t=99.3, rc_t=99.95, ranges_t=99.9, hb_t=99.5))
    assert problem == "position or attitude stale" and hold_reason(problem) == "telemetry"
    # the link back at 100.0 after a silence: the streams resume one by one, and those not back yet are the
    # link's for --max-obs-age; after that, a stream still missing is its own
    actor.link_back_t = now
    for t in (100.05, 100.5):
        depth.arrived = t
        (problem,) = actor.problems(t, snap(pos_t=t - 0.02, rc_t=t - 0.01, ranges_t=98.0, hb_t=98.0))
        assert (
            problem.startswith("vehicle link back")
            and "DISTANCE_SENSOR left, DISTANCE_SENSOR front" in problem
        )
        assert "range sensor" not in problem and hold_reason(problem) == "link"
    depth.arrived = 100.51
    problems = actor.problems(100.51, snap(pos_t=100.5, rc_t=100.5, ranges_t=98.0, hb_t=98.0))
    assert len(problems) == 3 and all(p.startswith("range sensor") for p in problems)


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


IN_FLIGHT_S = (
    0.05  # a setpoint the actor sent just before the pilot's switch reached it may still be on its way
)


def takeovers_seen(text: str) -> list[tuple[float, float, str]]:
    """(arrived, detected, mode) of each take-over the actor saw in RC_CHANNELS, monotonic: the switch reached
    the actor at `arrived` (its guard blocks every setpoint from then on), its 10 Hz loop noticed at `detected`.
    On a loaded machine the switch's RC_CHANNELS can take tens of milliseconds to reach the actor's callback,
    and a setpoint sent meanwhile is no fault of the actor's."""
    out = []
    for ln in text.splitlines():
        if "the pilot took over (" in ln and "seen in RC_CHANNELS " in ln:
            mode = ln.split("the pilot took over (")[1].split(",")[0]
            after = float(ln.split("seen in RC_CHANNELS ")[1].split("s after")[0])
            detected = float(ln.split("monotonic ")[1].split(")")[0])
            out.append((detected - after, detected, mode))
    return out


def commands(rec: list[dict], number: int) -> list[dict]:
    return [e for e in rec if e["type"] == "command" and e["command"] == number]


@pytest.fixture(scope="module")
def transitions(cluster):
    """Armed in HOLD at start with a fresh actor; the pilot hands over 8 s in (channel 7), takes over 3 s
    after the first OFFBOARD for 2 s with fixed sticks, hands back, then lands armed at 24 s and works the
    hand-back switch again at 26 s. HEARTBEAT at 1 Hz. The emulator starts once the actor waits for it: the
    landing's time counts from the emulator's start, and an actor still loading (a loaded machine) would
    otherwise meet the landing during the take-over."""
    udp = free_udp_port()
    actor = actor_proc(cluster, "trans", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                          "--handback-channel", "7", "--max-learner-gap", "0"])  # fmt: skip
    wait_for(lambda: "connecting to the vehicle" in actor.text(), 150, "the actor's connect wait", [actor])
    sitl, record = sitl_proc(cluster, "trans", udp, [
        "--armed", "--start-mode", "HOLD", "--scene", "empty", "--pilot-stick", "0.5,-0.4", "--takeover", "3:2",
        "--handback", "channel", "--handback-channel", "7", "--handover-after", "8", "--land-at", "24",
        "--handback-at", "26"])  # fmt: skip

    def refused_after_landing():
        check_alive(sitl, actor)
        return "hand-back refused: on the ground" in actor.text()

    wait_for(refused_after_landing, 90, "the refused hand-back after the landing", [sitl, actor])
    time.sleep(1.0)
    yield {"rec": read_record(record), "log": actor.text(), "actor": actor, "sitl": sitl}
    actor.stop()
    sitl.stop()


@pytest.mark.slow
def test_fresh_actor_next_to_an_armed_vehicle_in_hold_waits_for_the_pilots_handback(transitions):
    rec, text = transitions["rec"], transitions["log"]
    handover = next(e for e in rec if e["type"] == "handback_switch")
    sp = setpoints(rec)
    # the actor was up and watching while the vehicle sat armed in HOLD, and did nothing
    assert text.index("waiting for the pilot's hand-back (vehicle in HOLD)") < text.index("entering offboard")
    assert sp and not [e for e in sp if e["t"] < handover["t"]]
    assert not [e for e in commands(rec, 176) if e["t"] < handover["t"]]  # no mode change either
    assert mode_events(rec)[0]["from"] == "HOLD" and mode_events(rec)[0]["by"] == "command"
    assert rec.index(sp[0]) < rec.index(mode_events(rec)[0])  # a setpoint first, then OFFBOARD
    assert mode_events(rec)[0]["t"] - sp[0]["t"] < 0.5


@pytest.mark.slow
def test_takeover_at_1hz_heartbeat_is_labelled_from_the_switch_within_200ms_and_stops_setpoints(
    cluster, transitions
):
    rec, text = transitions["rec"], transitions["log"]
    take = next(e for e in rec if e["type"] == "takeover")
    back = next(e for e in rec if e["type"] == "handback_switch" and e["t"] > take["t"])
    arrived, detected = next((a, d) for a, d, mode in takeovers_seen(text) if mode == "ALTCTL")
    assert 0.0 <= detected - take["t"] <= 0.2  # from RC_CHANNELS, not the next 1 Hz heartbeat
    assert take["t"] - 0.002 <= arrived <= detected  # (the log has milliseconds)
    # no setpoint at all reaches the vehicle after the switch reached the actor, until the pilot hands back
    assert not [e for e in setpoints(rec) if arrived + IN_FLIGHT_S < e["t"] < back["t"]]
    assert (
        len([e for e in setpoints(rec) if take["t"] < e["t"] < back["t"]]) <= 1
    )  # one was on its way at most
    first = setpoints(rec)[0]["t"]

    def chunks_through_takeover():
        chunks = cluster["tap"].of("trans")
        g = np.concatenate([c.g for c in chunks]) if chunks else np.zeros(0)
        return chunks if g.sum() >= 15 and not g[np.argmax(g) :].all() else None

    chunks = wait_for(chunks_through_takeover, 30, "trans's chunks", [transitions["actor"]])
    g = np.concatenate([c.g for c in chunks]).astype(bool)
    a_ref = np.concatenate([c.a_ref for c in chunks])
    start = int(np.argmax(g))
    ones = start + np.flatnonzero(np.cumprod(g[start:]))  # the first take-over's contiguous run
    # g = 0 steps only while the policy flew: (switch - first setpoint) / 0.1 s, to within 0.2 s
    assert ones[0] <= round((take["t"] - first) / 0.1) + 2
    assert 15 <= len(ones) <= 2.0 * 10 + 3
    assert np.allclose(a_ref[ones], [0.5, -0.4], atol=3e-3)  # the sticks are a_ref from the first g = 1 step


@pytest.mark.slow
def test_pilot_lands_armed_and_raises_the_switch_no_offboard_and_the_refusal_logged(transitions):
    rec, text = transitions["rec"], transitions["log"]
    landed = next(e for e in rec if e["type"] == "landed")
    assert landed["armed"]
    # the pilot switched to a pilot's mode and landed at once: nothing from the actor once it had the switch
    seen = [a for a, _d, _mode in takeovers_seen(text) if a <= landed["t"] + 0.2]
    assert seen, "the actor never saw the pilot take over for the landing"
    assert not [e for e in setpoints(rec) if e["t"] > seen[-1] + IN_FLIGHT_S]
    assert not [e for e in commands(rec, 176) if e["t"] > landed["t"] and e["params"][1] == 6]
    assert not [e for e in mode_events(rec) if e["t"] > landed["t"] and e["to"] == "OFFBOARD"]
    assert text.count("hand-back refused: on the ground") == 1


@pytest.mark.slow
def test_arm_without_depth_or_a_range_sensor_never_arms_and_says_what_is_missing(cluster):
    udp = free_udp_port()
    sitl, record = sitl_proc(
        cluster, "noarm", udp, ["--no-zenoh", "--scene", "empty", "--pilot", "none", "--ranges", "left,front"]
    )
    actor = actor_proc(
        cluster, "noarm", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60", "--arm"]
    )
    wait_for(lambda: "not arming (--arm)" in actor.text(), 60, "the actor's reason not to arm", [actor])
    time.sleep(3.0)
    assert actor.stop() == 0
    rec, text = read_record(record), actor.text()
    line = next(ln for ln in text.splitlines() if "not arming (--arm)" in ln)
    assert "no depth image" in line and "right (orientation 90" in line
    assert text.count("not arming (--arm)") == 1  # said once, not every tick
    assert not commands(rec, 400) and not [e for e in rec if e["type"] == "arm"]
    assert "armed" not in [ln.rsplit(" ", 1)[-1] for ln in text.splitlines()]
    sitl.stop()


@pytest.mark.slow
def test_arm_arms_once_everything_is_present_and_disarms_on_exit_when_it_never_left_the_ground(cluster):
    udp = free_udp_port()
    # --arm-on-ground: arming leaves the emulated vehicle armed and idle on the ground (no instant take-off)
    sitl, record = sitl_proc(
        cluster, "armexit", udp, ["--scene", "empty", "--pilot", "none", "--arm-on-ground"]
    )
    actor = actor_proc(cluster, "armexit", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                            "--arm", "--max-learner-gap", "0"])  # fmt: skip

    def armed():
        check_alive(sitl, actor)
        return [ln for ln in actor.text().splitlines() if ln.endswith(" INFO armed")]

    wait_for(armed, 90, "the actor to arm the vehicle", [sitl, actor])
    time.sleep(2.0)  # armed on the ground: the actor must neither take off nor enter offboard
    assert actor.stop() == 0
    time.sleep(0.5)
    sitl.stop()
    rec, text = read_record(record), actor.text()
    arming = [e for e in rec if e["type"] in ("arm", "disarm")]
    assert [(e["type"], e["by"]) for e in arming] == [("arm", "command"), ("disarm", "command")]
    assert not [e for e in rec if e["type"] == "state" and e["armed"] and e["t"] > arming[1]["t"] + 0.6]
    # it armed only once depth, the three ranges, position, RC and weights were all there, and said so once
    assert text.count("arming: depth, ranges, position, RC and weights are present") == 1
    assert "not arming (--arm)" not in text or text.index("not arming (--arm)") < text.index("arming: depth")
    assert text.count(" INFO armed") == 1
    if "no heartbeat yet" in text:  # the armed state is known only from HEARTBEAT: no arming before one
        assert text.index("no heartbeat yet") < text.index("arming: depth")
    assert "disarm: accepted (armed by this actor, it never left the ground)" in text
    assert not setpoints(rec) and not [e for e in commands(rec, 176) if e["params"][1] == 6]


@pytest.fixture(scope="module")
def refused_in_the_air(cluster):
    """Two vehicles hovering armed, each with a fresh actor the pilot hands back to twice (SIGUSR1 to `iarl
    sitl`): one actor's --alt-band is above the hover height, the other vehicle's camera never publishes."""
    flights = {}
    for name, sitl_args, actor_args in (
        ("highband", [], ["--alt-band", "1.5,3"]),
        ("nodepth", ["--no-zenoh"], []),
    ):
        udp = free_udp_port()
        sitl, record = sitl_proc(cluster, name, udp, ["--armed", "--scene", "empty", "--pilot-stick", "0,0",
                                                      "--handback", "channel", "--handback-channel", "7", *sitl_args])  # fmt: skip
        actor = actor_proc(cluster, name, ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                           "--handback-channel", "7", "--max-learner-gap", "0", *actor_args])  # fmt: skip
        flights[name] = {"sitl": sitl, "actor": actor, "record": record}
    procs = [p for f in flights.values() for p in (f["sitl"], f["actor"])]

    def watching():
        check_alive(*procs)
        return all("not fit to fly:" in f["actor"].text() for f in flights.values())

    wait_for(watching, 90, "both actors watching their vehicle", procs)
    time.sleep(1.0)
    for _ in range(2):  # the pilot raises the hand-back switch (held 1 s), twice
        for f in flights.values():
            os.kill(f["sitl"].pid, signal.SIGUSR1)
        time.sleep(3.0)
    for f in flights.values():
        check_alive(f["sitl"], f["actor"])
        f["log"] = f["actor"].text()
        f["rec"] = read_record(f["record"])
    yield flights
    for f in flights.values():
        f["actor"].stop()
        f["sitl"].stop()


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, reason",
    [("highband", "m outside the band 1.5..3 m (--alt-band)"), ("nodepth", "no depth image yet")],
)
def test_a_refused_handback_in_the_air_is_logged_with_its_reason_once_and_sends_no_offboard_entry(
    refused_in_the_air, name, reason
):
    f = refused_in_the_air[name]
    rec, text = f["rec"], f["log"]
    pulses = [e for e in rec if e["type"] == "handback_switch"]
    assert len(pulses) == 2
    assert all(e["ned"][2] < -0.9 for e in rec if e["type"] == "state")  # hovering: in the air all along
    refusals = [ln for ln in text.splitlines() if "hand-back refused" in ln]
    assert len(refusals) == 2 and all(reason in ln for ln in refusals)  # one line per hand-back, not per tick
    assert not setpoints(rec)  # not even the level setpoint that precedes an entry
    assert not [e for e in commands(rec, 176) if e["params"][1] == 6]  # no DO_SET_MODE OFFBOARD
    assert not [e for e in rec if e["type"] == "mode"]


@pytest.mark.slow
def test_link_blackout_and_a_killed_vehicle_say_link_lost_once_each_with_bounded_holds(cluster):
    udp = free_udp_port()
    sitl, record = sitl_proc(cluster, "link", udp, ["--armed", "--scene", "empty", "--pilot-stick", "0,0",
                                                    "--handover-after", "1", "--blackout", "2:4"])  # fmt: skip
    # --drain-timeout 1: the flight's last chunk stays unacknowledged (the learner trains per 100 frames)
    actor = actor_proc(cluster, "link", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60",
                                         "--link-timeout", "1", "--link-lost-exit", "5", "--max-learner-gap", "0",
                                         "--drain-timeout", "1"])  # fmt: skip
    wait_for(
        lambda: "vehicle link back" in actor.text(), 90, "the blackout and the link's return", [sitl, actor]
    )
    time.sleep(2.0)
    rec = read_record(record)
    blackout = next(e for e in rec if e["type"] == "blackout")
    back = next(e for e in rec if e["type"] == "link_back")
    assert [e for e in setpoints(rec) if e["t"] < blackout["t"]]  # the actor was flying when the link went
    assert not [e for e in setpoints(rec) if e["t"] > back["t"]]  # no flying again without a hand-back
    sitl.kill()
    killed = time.monotonic()
    wait_for(lambda: "giving up after" in actor.text(), 30, "the actor to give up", [actor], every=0.05)
    # --link-timeout, --link-lost-exit, --drain-timeout and a margin: the actor's own decision, timed at its
    # error line; the interpreter's exit after it (torch's teardown) takes seconds more on a loaded machine
    took = time.monotonic() - killed
    assert 1.0 + 5.0 - 0.2 <= took <= 1.0 + 5.0 + 1.0 + 2.0
    assert actor.proc.wait(timeout=30) == 2
    text = actor.text()
    lost = [ln for ln in text.splitlines() if "vehicle link lost" in ln]
    assert text.count("vehicle link lost: no MAVLink") == 2  # once per loss
    assert "commanding Hold every 2s" in lost[0] and "the pilot had control" in lost[1]
    # the blackout's Hold attempts: one at the loss, then at most one per 2 s
    returned = next(ln for ln in text.splitlines() if "vehicle link back after" in ln)
    lost_for = float(returned.split("vehicle link back after ")[1].split("s")[0])
    attempts = int(returned.split("(")[1].split()[0])
    assert 1 <= attempts <= lost_for / 2 + 1
    gave_up = next(ln for ln in text.splitlines() if "giving up after" in ln)
    assert int(gave_up.split("giving up after ")[1].split()[0]) <= 5 / 2 + 1  # one Hold per 2 s
    # every stream stopped together: the hold is the link's, never a sensor's, however the streams' last
    # messages were spaced (the 10 Hz ranges used to go stale before the 1 s link timeout and take the blame)
    assert "range sensor" not in text and "ultrasonic" not in text and "position or attitude" not in text
    assert "RC_CHANNELS stale" not in text
    holds = [ln for ln in text.splitlines() if "holding level:" in ln]
    assert len(holds) <= 1 and all("vehicle link silent" in ln for ln in holds)
    assert len([ln for ln in text.splitlines() if "WARNING" in ln or "ERROR" in ln]) <= 6


@pytest.mark.slow
def test_second_actor_on_the_port_exits_with_one_line_and_sigint_in_the_connect_wait_stops_within_1s(cluster):
    udp = free_udp_port()
    first = actor_proc(
        cluster, "porta", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60"]
    )
    wait_for(
        lambda: "connecting to the vehicle" in first.text(), 60, "the first actor's connect wait", [first]
    )
    second = subprocess.run(
        [sys.executable, "-m", "services.actor.mavsdk_backend", "--actor", "portb", "--system-address",
         f"udpin://127.0.0.1:{udp}", "--run", RUN, "--connect", cluster["endpoint"]],
        capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    lines = [ln for ln in (second.stdout + second.stderr).splitlines() if ln.strip()]
    assert second.returncode == 2 and len(lines) == 1 and "already uses the vehicle connection" in lines[0]
    time.sleep(1.0)
    t = time.monotonic()
    os.kill(first.pid, signal.SIGINT)
    assert first.proc.wait(timeout=10) == 0
    assert time.monotonic() - t <= 1.0


def test_bad_actor_name_is_one_line():
    r = subprocess.run(
        [sys.executable, "-m", "services.actor.mavsdk_backend", "--actor", "bad/name", "--connect", "tcp/127.0.0.1:9"],
        capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "actor" in lines[0] and "Traceback" not in r.stderr


@pytest.mark.slow
def test_an_unreadable_channel_map_is_one_line_and_no_flight(cluster):
    udp = free_udp_port()
    sitl, record = sitl_proc(
        cluster,
        "nomap",
        udp,
        ["--armed", "--scene", "empty", "--pilot", "none", "--hide-param", "RC_MAP_ROLL"],
    )
    actor = actor_proc(
        cluster, "nomap", ["--system-address", f"udpin://127.0.0.1:{udp}", "--connect-wait", "60"]
    )
    assert actor.proc.wait(timeout=60) == 2
    text = actor.text()
    assert "cannot read the vehicle parameter RC_MAP_ROLL" in text and "not flying" in text
    assert "Traceback" not in text and not setpoints(read_record(record))
    sitl.stop()
