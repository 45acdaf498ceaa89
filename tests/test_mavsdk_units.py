"""The real-drone path's pure unit tests, no processes but the actor's command line: the RC calibration and
PX4's flight modes and mode switch, the quaternions and the entry frame, the depth message, the actor's spool,
the emulator's PX4 rules (offboard needs a setpoint stream, arming on the ground), a blocking MAVSDK call giving
way to stop, the entry gate and the hand-back/take-over watchers, which stream's silence a stale observation is,
what the READMEs say a drone needs, and a bad actor name.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from iarl.config import N_BINS
from iarl.mavlink import frames, px4
from iarl.mavlink.depth import decode_depth, encode_depth
from iarl.wire.codec import WireError
from services.actor.spool import Spool, SpoolWriter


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


def test_a_stuck_fsync_never_holds_the_actors_loop_and_a_chunk_is_sent_only_once_on_disk(
    tmp_path, monkeypatch
):
    """The spool writer (services/actor/spool.py): with the disk's fsync stuck, `submit` still returns at once;
    nothing is handed back for sending until the chunk is on disk; then it is, with its file there."""
    import os

    from services.actor import spool as spool_module

    release = threading.Event()
    real_fsync = os.fsync

    def stuck_fsync(fd):
        release.wait(30)  # an SD card taking its time
        real_fsync(fd)

    monkeypatch.setattr(spool_module.os, "fsync", stuck_fsync)
    writer = SpoolWriter(Spool(tmp_path / "spool"))
    done = threading.Event()

    def loop_emits() -> None:
        for seq in range(3):
            writer.submit(seq, 1, b"chunk%d" % seq)
        done.set()

    threading.Thread(target=loop_emits, daemon=True).start()
    assert done.wait(5)  # the loop's three emits returned while the first fsync is still stuck
    assert writer.written() == []  # and nothing may go on the wire before it is on disk
    release.set()
    assert writer.flush(10)
    out = writer.written()
    assert [(seq, on_disk) for seq, _v, _d, on_disk in out] == [(0, True), (1, True), (2, True)]
    assert sorted(p.name for p in (tmp_path / "spool").iterdir()) == [f"{s:020d}-v1.chunk" for s in range(3)]
    writer.close()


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


def test_bad_actor_name_is_one_line():
    r = subprocess.run(
        [sys.executable, "-m", "services.actor.mavsdk_backend", "--actor", "bad/name", "--connect", "tcp/127.0.0.1:9"],
        capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "actor" in lines[0] and "Traceback" not in r.stderr


def test_the_mavsdk_actors_observation_is_the_simulations_at_the_same_vehicle_state() -> None:
    """Issue 32, parity: a drone flown in the simulation, its state sent as `iarl sitl` sends it (LOCAL_POSITION_NED,
    ATTITUDE, DISTANCE_SENSOR in whole centimetres), placed back by the actor's entry frame and encoded by the
    actor's `Episodes.observe`, gives the policy the observation the simulation gives it, feature by feature:
    the velocity in the heading frame, the three ranges (to the sensor's centimetre), the goal angle, the depth."""
    from types import SimpleNamespace

    pytest.importorskip("pymavlink")
    from iarl.mavlink.vehicle import EmulatedVehicle
    from iarl.sim import scenarios as scen
    from iarl.sim.env import NavigationEnv
    from services.actor.mavsdk_episodes import Episode, Episodes

    scene = scen.subset(scen.generate(), "test")[0]
    env = NavigationEnv(scenes=[scene])
    rng = np.random.default_rng(4)
    env.reset(seed=0, options={"scene": scene})
    vehicle = EmulatedVehicle(lambda _b: None, world=env.world)
    # the actor's frame, fixed where it first took the vehicle: here the simulation's start (the vehicle's origin)
    n0, e0, d0, *_ = vehicle.ned()
    frame = frames.EntryFrame(
        n0, e0, d0, vehicle.attitude()[2], env.cfg.start, env.cfg.heading, env.cfg.height
    )
    actor = Episodes(SimpleNamespace(seed=0, actor="a"), None, None, 0, {}, lambda _c: None)
    actor.episode = Episode(recorder=None, frame=frame, goal=frame.point(12.0, 0.0))
    assert actor.episode.goal == pytest.approx(env.cfg.goal)  # the actor's goal is the simulation's
    compared = 0
    for step in range(60):
        _obs, _r, term, trunc, _ = env.step(np.clip(rng.normal([0.4, 0.0], 0.5), -1, 1))
        if term or trunc:
            break
        s = env.drone.s
        vehicle.drone.s = dataclasses.replace(
            s, z=s.z - env.cfg.height
        )  # the vehicle's z is above its origin
        north, east, down, vn, ve, vd = vehicle.ned()
        roll, pitch, yaw = vehicle.attitude()
        placed = frame.state(north, east, down, vn, ve, vd, roll, pitch, yaw)
        for name in ("x", "y", "z", "vx", "vy", "roll", "pitch"):
            assert getattr(placed, name) == pytest.approx(getattr(s, name), abs=1e-9), (step, name)
        assert frames.wrap_pi(placed.yaw - s.yaw) == pytest.approx(0.0, abs=1e-9)
        ranges_cm = [int(r * 100) for r in env.world.ultrasonic(s)]  # DISTANCE_SENSOR's current_distance
        depth = env.world.depth(s)  # what `iarl sitl` renders and publishes at the vehicle's pose
        theirs = actor.observe(placed, tuple(c / 100.0 for c in ranges_cm), depth)
        ours = env.sensors.observe(s)
        assert np.array_equal(theirs["depth"], ours["depth"])
        bins = N_BINS
        f_theirs, f_ours = theirs["features"].reshape(6, -1), ours["features"].reshape(6, -1)
        np.testing.assert_allclose(f_theirs[[0, 1, 5]], f_ours[[0, 1, 5]], atol=1e-6)  # velocity, goal angle
        # the ranges, to the centimetre the sensor message carries: one bin holds ultrasonic_max / (bins - 1)
        np.testing.assert_allclose(
            f_theirs[2:5], f_ours[2:5], atol=0.01 * (bins - 1) / env.cfg.ultrasonic_max
        )
        compared += 1
    env.close()
    assert compared >= 30
