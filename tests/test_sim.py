"""The simulated world (docs/architecture.md, "Layout": sim/): dynamics, scenarios, sensors and the Gymnasium env.

Every expected value is derived here from the geometry or the physics, not copied from a run.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from sim_util import HEADING_Y, obstacles

from iarl.config import DEPTH_H, DEPTH_W, N_BINS, N_FEATURES, ExpertConfig, ScenarioConfig, SimConfig
from iarl.sim import scenarios as scen
from iarl.sim.drone import GRAVITY, Drone, DroneState
from iarl.sim.env import NavigationEnv, base_reward, mixed_reward
from iarl.sim.sensors import Sensors, goal_angle, two_hot
from iarl.sim.world import World

CFG = SimConfig()


def box(x: float, y: float, hx: float, hy: float, yaw: float = 0.0, height: float = 3.0) -> tuple:
    return (scen.WALL_3M, x, y, yaw, hx, hy, 0.0, height)


def bucket(x: float, y: float) -> tuple:
    return (scen.BUCKET, x, y, 0.0, 0.0, 0.0, scen.BUCKET_RADIUS, scen.BUCKET_HEIGHT)


def level(x: float, y: float, yaw: float = HEADING_Y, **kw) -> DroneState:
    return DroneState(x=x, y=y, z=CFG.height, yaw=yaw, **kw)


def decode(bins: np.ndarray, lo: float, hi: float) -> float:
    """Weighted mean of the bin centres: the value a two-hot vector encodes."""
    centres = np.linspace(lo, hi, bins.shape[-1])
    return float(bins @ centres)


@pytest.fixture(scope="module")
def world():
    w = World(CFG)
    yield w
    w.close()


def terminal_speed(tilt: float, cfg: SimConfig = CFG) -> float:
    """Steady state of g tan(tilt) = c1 v + c2 v^2 (thrust's horizontal part against linear + quadratic drag)."""
    c1, c2 = cfg.drag_linear, cfg.drag_quadratic
    a = GRAVITY * math.tan(tilt)
    return (-c1 + math.sqrt(c1 * c1 + 4.0 * c2 * a)) / (2.0 * c2)


# --- 1. drone dynamics ------------------------------------------------------------------------------------


def test_inner_loops_run_at_least_240_hz():
    d = Drone(CFG)
    assert d.substeps >= 24
    assert d.h <= 1.0 / 240.0 + 1e-12
    assert d.h * d.substeps == pytest.approx(CFG.dt, abs=1e-12)


def test_full_pitch_accelerates_forward_and_settles_at_terminal_speed():
    d = Drone(CFG)
    d.reset(5.0, -1.0)
    speeds = []
    for _ in range(100):  # 10 s: about 12 time constants of the linearised drag (~0.85 s)
        d.step(CFG.max_tilt, 0.0)  # action pitch = 1.0
        speeds.append(d.s.vy)
        assert abs(d.s.z - CFG.height) < 0.02
        assert abs(d.s.yaw - HEADING_Y) < 0.01
    assert speeds[4] > 0.2  # it accelerated forward (+y) within 0.5 s
    assert all(b >= a - 1e-9 for a, b in zip(speeds, speeds[1:], strict=False))  # monotone, no overshoot
    assert d.s.y > -1.0 + 8.0
    assert abs(d.s.x - 5.0) < 1e-6 and abs(d.s.vx) < 1e-6  # no lateral motion
    v_term = terminal_speed(CFG.max_tilt)
    assert v_term == pytest.approx(1.16, abs=0.01)  # the figure the config comment promises
    assert d.s.vy == pytest.approx(v_term, rel=0.03)
    assert abs(speeds[-1] - speeds[-11]) < 0.01  # settled: change over the last second


def test_half_pitch_terminal_speed_follows_the_drag_law():
    d = Drone(CFG)
    d.reset(5.0, -1.0)
    for _ in range(100):
        d.step(0.5 * CFG.max_tilt, 0.0)
    assert d.s.vy == pytest.approx(terminal_speed(0.5 * CFG.max_tilt), rel=0.03)


def test_roll_accelerates_right_and_negative_roll_left():
    for sign in (1.0, -1.0):
        d = Drone(CFG)
        d.reset(5.0, -1.0)
        for _ in range(60):
            d.step(0.0, sign * CFG.max_tilt)
            assert abs(d.s.z - CFG.height) < 0.02
            assert abs(d.s.yaw - HEADING_Y) < 0.01
        # heading +y: right is +x
        assert sign * d.s.vx == pytest.approx(terminal_speed(CFG.max_tilt), rel=0.05)
        assert abs(d.s.vy) < 1e-6
        assert d.body_velocity()[1] == pytest.approx(sign * terminal_speed(CFG.max_tilt), rel=0.05)


def test_altitude_and_heading_hold_during_aggressive_commands():
    d = Drone(CFG)
    d.reset(5.0, -1.0)
    rng = np.random.default_rng(0)
    for _ in range(200):  # full-scale bang-bang commands, switching every step
        pitch, roll = rng.choice([-1.0, 1.0], size=2) * CFG.max_tilt
        d.step(float(pitch), float(roll))
        assert abs(d.s.z - CFG.height) < 0.02
        assert abs(d.s.yaw - HEADING_Y) < 0.01
        assert abs(d.s.pitch) <= CFG.max_tilt * 1.2 and abs(d.s.roll) <= CFG.max_tilt * 1.2


def test_zero_command_from_rest_hovers_in_place():
    d = Drone(CFG)
    d.reset(5.0, -1.0)
    for _ in range(50):
        d.step(0.0, 0.0)
    s = d.s
    assert (s.x, s.y) == pytest.approx((5.0, -1.0), abs=1e-9)
    assert s.z == pytest.approx(CFG.height, abs=1e-9)
    assert math.hypot(s.vx, s.vy) < 1e-9


def test_commands_beyond_max_tilt_are_clipped():
    a, b = Drone(CFG), Drone(CFG)
    a.reset(5.0, -1.0)
    b.reset(5.0, -1.0)
    for _ in range(20):
        a.step(CFG.max_tilt, -CFG.max_tilt)
        b.step(5.0, -5.0)
    assert (b.s.vx, b.s.vy) == pytest.approx((a.s.vx, a.s.vy), abs=1e-12)


# --- 2. world and sensors ---------------------------------------------------------------------------------


def test_depth_of_a_wall_straight_ahead(world):
    distance = 3.0  # drone centre to the wall's face
    face_y = 1.0 + distance
    world.load(obstacles(box(5.0, face_y + 0.05, 2.0, 0.05)))  # 4 m wide, 3 m tall, perpendicular to +y
    s = level(5.0, 1.0)
    world.place_drone(s.x, s.y, s.z)
    depth = world.depth(s)
    assert depth.shape == (DEPTH_H, DEPTH_W) and depth.dtype == np.float32
    assert 0.0 < World.CAMERA_FORWARD_OFFSET <= CFG.drone_radius  # at the front of the frame
    expected = distance - World.CAMERA_FORWARD_OFFSET
    centre = depth[DEPTH_H // 2 - 1 : DEPTH_H // 2 + 1, DEPTH_W // 2 - 1 : DEPTH_W // 2 + 2]
    assert np.all(np.abs(centre - expected) < 0.02)
    # planar depth: every pixel of the upper half (above the horizon) sees the flat face at the same depth
    # (the wall spans +-2 m at 2.9 m: +-34.6 deg, inside the +-43.5 deg view only in the middle columns)
    half_w = math.degrees(math.atan(2.0 / expected))
    tan_half = math.tan(math.radians(CFG.hfov_deg / 2))
    inner = int(DEPTH_W / 2 * (1 - math.tan(math.radians(half_w - 3)) / tan_half))
    assert np.all(np.abs(depth[: DEPTH_H // 2, inner : DEPTH_W - inner] - expected) < 0.02)
    # the observation scales depth by depth_max into [0, 1]
    obs = Sensors(world, CFG).observe(s)
    assert obs["depth"][DEPTH_H // 2, DEPTH_W // 2] == pytest.approx(expected / CFG.depth_max, abs=0.002)
    assert obs["depth"].min() >= 0.0 and obs["depth"].max() <= 1.0


def test_depth_scaling_clips_to_unit_interval(world):
    sensors = Sensors(world, CFG)
    depth_m = np.linspace(0.0, 2 * CFG.depth_max, DEPTH_H * DEPTH_W, dtype=np.float32).reshape(
        DEPTH_H, DEPTH_W
    )
    out = sensors.encode(depth_m, np.zeros(6))["depth"]
    np.testing.assert_allclose(out, np.clip(depth_m / CFG.depth_max, 0.0, 1.0), atol=1e-6)


def test_empty_world_shows_only_the_floor_and_never_the_drone(world):
    world.load(obstacles())
    s = level(5.0, 1.0)
    # PyBullet renders the drone's sphere; a depth query must put it around the camera (where it is unseen),
    # not leave it wherever it was last (here 2 m straight ahead)
    world.place_drone(5.0, 3.0, CFG.height)
    depth = world.depth(s)
    # nothing above the horizon: the upper half is at the clip range
    np.testing.assert_allclose(depth[: DEPTH_H // 2], CFG.depth_max, atol=1e-3)
    # below it, each row sees the floor 1 m down: planar depth h / (tan(angle below horizon)), which for the
    # pixel's vertical extent lies between the values at its top and bottom edges (clipped to the range)
    tan_v = math.tan(math.radians(CFG.hfov_deg / 2)) * DEPTH_H / DEPTH_W
    for i in range(DEPTH_H // 2, DEPTH_H):
        top, bottom = 1 - 2 * i / DEPTH_H, 1 - 2 * (i + 1) / DEPTH_H  # NDC y of the row's edges
        far = CFG.depth_max if top >= 0 else min(CFG.height / (tan_v * -top), CFG.depth_max)
        near = min(CFG.height / (tan_v * -bottom), CFG.depth_max)
        row = depth[i]
        assert np.all(row >= near - 0.02) and np.all(row <= far + 0.02), (i, row[0], near, far)
        assert np.ptp(row) < 0.02  # a flat floor is the same planar depth across the row
    assert depth[-1].max() < 2.0  # the floor really is there at the bottom
    # tilted at full pitch and roll the camera is still inside its own sphere: nothing nearer than the floor
    tilted = level(5.0, 1.0, pitch=CFG.max_tilt, roll=CFG.max_tilt)
    assert world.depth(tilted).min() > 1.0


def test_horizontal_field_of_view(world):
    """Two thin walls 3 m ahead of the camera whose inner edges are at +40 deg (right) and -20 deg (left)."""
    cam_y = 1.0 + World.CAMERA_FORWARD_OFFSET
    d = 3.0
    right_deg, left_deg = 40.0, 20.0
    e_right, e_left = d * math.tan(math.radians(right_deg)), d * math.tan(math.radians(left_deg))
    half = 0.005  # 1 cm thick, so the walls' end faces hardly show
    world.load(
        obstacles(
            box(5.0 + e_right + 3.0, cam_y + d + half, 3.0, half),  # heading +y: right is +x
            box(5.0 - e_left - 3.0, cam_y + d + half, 3.0, half),
        )
    )
    s = level(5.0, 1.0)
    world.place_drone(s.x, s.y, s.z)
    row = world.depth(s)[5]  # above the horizon, below the walls' tops
    tan_half = math.tan(math.radians(CFG.hfov_deg / 2))
    # pinhole: a ray at angle a from the axis lands at (1 + tan a / tan(hfov / 2)) / 2 * W pixels from the left
    u_right = (1 + math.tan(math.radians(right_deg)) / tan_half) / 2 * DEPTH_W
    u_left = (1 - math.tan(math.radians(left_deg)) / tan_half) / 2 * DEPTH_W
    wall = row < d + 0.05
    open_ = row > CFG.depth_max - 0.01
    assert np.all(wall | open_)
    first_right = int(np.argmax(wall[DEPTH_W // 2 :])) + DEPTH_W // 2
    last_left = DEPTH_W // 2 - 1 - int(np.argmax(wall[: DEPTH_W // 2][::-1]))
    # image column 0 is the left of the view: the right wall shows in the right-hand columns
    assert abs(first_right - u_right) <= 1.0
    assert abs((last_left + 1) - u_left) <= 1.0
    assert abs(open_.sum() - (u_right - u_left)) <= 1.0
    np.testing.assert_allclose(row[wall], d, atol=0.02)


def test_ultrasonic_ranges_from_the_frame_edge(world):
    left, front, right = 1.3, 2.2, 0.7  # drone centre to each wall's face
    x0, y0 = 5.0, 2.0
    world.load(
        obstacles(
            box(x0 - left - 0.05, y0, 0.05, 1.0),  # heading +y: left is -x
            box(x0, y0 + front + 0.05, 0.5, 0.05),
            box(x0 + right + 0.05, y0, 0.05, 1.0),
        )
    )
    r = CFG.drone_radius
    us = world.ultrasonic(level(x0, y0))
    np.testing.assert_allclose(us, [left - r, front - r, right - r], atol=0.01)
    # turned to heading +x: forward sees the right-hand wall, left sees the front one, right (-y) sees nothing
    us = world.ultrasonic(level(x0, y0, yaw=0.0))
    np.testing.assert_allclose(us, [front - r, right - r, CFG.ultrasonic_max], atol=0.01)


def test_ultrasonic_reports_max_range_when_nothing_is_in_range(world):
    x0, y0 = 5.0, 2.0
    beyond = CFG.drone_radius + CFG.ultrasonic_max + 0.3
    world.load(
        obstacles(
            box(x0 - beyond - 0.05, y0, 0.05, 1.0),
            box(x0, y0 + beyond + 0.05, 0.5, 0.05),
            box(x0 + beyond + 0.05, y0, 0.05, 1.0),
        )
    )
    np.testing.assert_allclose(world.ultrasonic(level(x0, y0)), [CFG.ultrasonic_max] * 3)


def test_two_hot_binning():
    lo, hi, n = -1.2, 1.2, N_BINS
    centres = np.linspace(lo, hi, n)
    # a value on a bin centre is one-hot
    for k in (0, 7, n - 1):
        out = two_hot(np.array([centres[k]]), lo, hi)[0]
        assert out[k] == pytest.approx(1.0, abs=1e-6) and out.sum() == pytest.approx(1.0, abs=1e-6)
    # halfway between two centres splits 0.5 / 0.5
    out = two_hot(np.array([(centres[3] + centres[4]) / 2]), lo, hi)[0]
    assert out[3] == pytest.approx(0.5, abs=1e-6) and out[4] == pytest.approx(0.5, abs=1e-6)
    assert np.count_nonzero(out) == 2
    # a quarter of the way: 0.75 / 0.25
    out = two_hot(np.array([0.75 * centres[10] + 0.25 * centres[11]]), lo, hi)[0]
    assert (out[10], out[11]) == pytest.approx((0.75, 0.25), abs=1e-6)
    # clipping beyond the range
    np.testing.assert_allclose(two_hot(np.array([-50.0, 50.0]), lo, hi), np.eye(n)[[0, n - 1]], atol=1e-6)
    # weights sum to 1, are non-negative, touch at most two adjacent bins, and decode back to the value
    values = np.random.default_rng(0).uniform(lo, hi, 500)
    out = two_hot(values, lo, hi)
    assert out.shape == (500, n) and out.min() >= 0.0
    np.testing.assert_allclose(out.sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(out @ centres, values, atol=1e-5)
    nz = [np.flatnonzero(r) for r in out]
    assert all(len(z) <= 2 and (len(z) < 2 or z[1] - z[0] == 1) for z in nz)


def test_goal_angle_is_measured_from_the_heading_positive_right():
    goal = (5.0, 11.0)
    assert goal_angle(level(5.0, -1.0), goal) == pytest.approx(0.0, abs=1e-12)
    # at (8, 5) heading +y, the goal is 3 m to the left and 6 m ahead
    assert goal_angle(level(8.0, 5.0), goal) == pytest.approx(-math.atan2(3.0, 6.0), abs=1e-12)
    assert goal_angle(level(2.0, 5.0), goal) == pytest.approx(math.atan2(3.0, 6.0), abs=1e-12)
    # goal straight behind
    assert abs(goal_angle(level(5.0, 12.0), goal)) == pytest.approx(math.pi, abs=1e-12)


def test_sensor_scalars_decode_from_the_features(world):
    world.load(obstacles(box(5.0, 4.25, 0.5, 0.05)))  # face 2.2 m ahead of (5, 2)
    sensors = Sensors(world, CFG)
    s = level(5.0, 2.0, vx=0.3, vy=0.5)  # heading +y: forward 0.5, right 0.3
    obs = sensors.observe(s)
    f = obs["features"].reshape(6, N_BINS)
    vr, us = CFG.vel_range, CFG.ultrasonic_max
    assert decode(f[0], -vr, vr) == pytest.approx(0.5, abs=1e-5)
    assert decode(f[1], -vr, vr) == pytest.approx(0.3, abs=1e-5)
    assert decode(f[2], 0.0, us) == pytest.approx(us, abs=1e-5)  # nothing to the left
    assert decode(f[3], 0.0, us) == pytest.approx(2.2 - CFG.drone_radius, abs=0.01)
    assert decode(f[4], 0.0, us) == pytest.approx(us, abs=1e-5)
    assert decode(f[5], -math.pi, math.pi) == pytest.approx(0.0, abs=1e-5)  # (5, 2) -> goal (5, 11) ahead


def test_observation_layout(scenes):
    env = NavigationEnv(CFG, scenes[:3], render=True)
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(5):
            obs, *_ = env.step(np.array([1.0, 0.3], np.float32))
        assert set(obs) == {"depth", "features"}
        assert obs["depth"].shape == (DEPTH_H, DEPTH_W) == (30, 45)
        assert obs["depth"].min() >= 0.0 and obs["depth"].max() <= 1.0
        assert obs["features"].shape == (N_FEATURES,) == (120,)
        groups = obs["features"].reshape(6, N_BINS)
        np.testing.assert_allclose(groups.sum(axis=1), 1.0, atol=1e-5)
        assert groups.min() >= 0.0
    finally:
        env.close()


def test_contact_detection_agrees_with_analytic_clearance(world, scenes):
    r = CFG.drone_radius
    # 1) hand-made points at exactly known clearance from a rotated wall and a bucket
    yaw, hx, hy = 0.7, 1.5, 0.05
    geom = obstacles(box(4.0, 5.0, hx, hy, yaw=yaw), bucket(7.5, 3.0))
    world.load(geom)
    c, s = math.cos(yaw), math.sin(yaw)
    for gap in (-0.05, -0.02, 0.02, 0.05, 0.3):
        d = r + gap
        pts = [
            (4.0 + 0.3 * c - (hy + d) * s, 5.0 + 0.3 * s + (hy + d) * c),  # off the wall's long face
            (4.0 + (hx + d) * c - 0.0 * s, 5.0 + (hx + d) * s),  # off its end
            (7.5 + (scen.BUCKET_RADIUS + d) * math.cos(1.1), 3.0 + (scen.BUCKET_RADIUS + d) * math.sin(1.1)),
        ]
        for px, py in pts:
            assert float(geom.clearance(px, py)) == pytest.approx(d, abs=1e-9)
            assert world.in_contact(px, py, CFG.height) == (gap < 0), (gap, px, py)
    # 2) random points in a real scene (rotated walls, buckets, side walls)
    geom = scenes[3].geometry(ScenarioConfig(), CFG)
    world.load(geom)
    rng = np.random.default_rng(1)
    px, py = rng.uniform(-0.3, 10.3, 3000), rng.uniform(0.0, 10.0, 3000)
    clear = geom.clearance(px, py)
    hits = np.array([world.in_contact(x, y, CFG.height) for x, y in zip(px, py, strict=True)])
    inside, outside = clear < r - 0.01, clear > r + 0.01
    assert inside.sum() > 50 and outside.sum() > 1000  # both cases are exercised
    assert np.all(hits[inside])
    assert not np.any(hits[outside])


def test_obstacles_clearance_of_a_box_corner_and_inside():
    geom = obstacles(box(0.0, 0.0, 1.0, 0.5))
    assert float(geom.clearance(1.3, 0.9)) == pytest.approx(0.5, abs=1e-12)  # 3-4-5 from the corner (1, .5)
    assert float(geom.clearance(0.2, 0.1)) == 0.0  # inside
    assert float(geom.clearance(0.0, 2.0)) == pytest.approx(1.5, abs=1e-12)


# --- 3. env -------------------------------------------------------------------------------------------------


def test_reward_formula_at_hand_computed_velocities():
    goal = CFG.goal
    assert base_reward(0.0, 0.2, 5.0, -1.0, goal) == pytest.approx(5 + 20 * 0.2 - 50 * 0.04)  # 7.0
    assert base_reward(0.0, 0.2, 5.0, -1.0, goal) == pytest.approx(7.0)
    assert base_reward(0.0, 0.0, 5.0, -1.0, goal) == pytest.approx(5.0)
    assert base_reward(0.0, -1.0, 5.0, -1.0, goal) == 0.0  # 5 - 20 - 50 < 0: floored at 0
    assert base_reward(0.2, 0.0, 5.0, -1.0, goal) == pytest.approx(3.0)  # sideways: no progress, 50 v^2 = 2
    # off the centre line: (2, 7) -> goal (5, 11) is the direction (0.6, 0.8); 0.2 m/s along it
    assert base_reward(0.12, 0.16, 2.0, 7.0, goal) == pytest.approx(7.0)
    # fast toward the goal is penalised by the speed term: 5 + 20 - 50 = -25 -> 0
    assert base_reward(0.0, 1.0, 5.0, -1.0, goal) == 0.0


def test_mixed_reward():
    assert mixed_reward(7.0, 0) == 7.0
    assert mixed_reward(7.0, 1) == pytest.approx(2.0)  # b = 5
    assert mixed_reward(7.0, 1, dataclasses.replace(CFG, intervention_penalty=2.5)) == pytest.approx(4.5)


def hand_reward(state: DroneState, goal=CFG.goal) -> float:
    dx, dy = goal[0] - state.x, goal[1] - state.y
    v_d = (state.vx * dx + state.vy * dy) / math.hypot(dx, dy)
    return max(5 + 20 * v_d - 50 * (state.vx**2 + state.vy**2), 0.0)


def test_env_step_reward_matches_the_formula(scenes):
    env = NavigationEnv(CFG, [scen.Scenario(0, 0, ())], render=False)
    try:
        env.reset(seed=0)
        for a in ([0.3, 0.0], [0.3, 0.2], [-0.5, 0.0], [0.0, 0.0]):
            for _ in range(5):
                _, r, *_ = env.step(np.array(a, np.float32))
                assert r == pytest.approx(hand_reward(env.privileged().state), abs=1e-9)
    finally:
        env.close()


def test_collision_ends_the_episode_with_the_penalty():
    # a 3 m wall across the start line: its face at y = 0.45, 1.45 m ahead of the start (5, -1)
    scene = scen.Scenario(0, 0, ((scen.WALL_3M, 5.0, 0.5, 0.0),))
    env = NavigationEnv(CFG, [scene], render=False)
    try:
        env.reset(seed=0)
        geom = env.geometry
        for _ in range(200):
            # pitch 0.2 settles near 0.33 m/s, slow enough that the base reward at impact is positive
            _, r, terminated, truncated, info = env.step(np.array([0.2, 0.0], np.float32))
            if terminated or truncated:
                break
            assert not info["collision"]
        state = env.privileged().state
        assert terminated and not truncated
        assert info["collision"] and not info["success"]
        base = hand_reward(state)
        assert base > 1.0
        assert r == pytest.approx(base - 25.0, abs=1e-9)
        # it stopped at the wall: within the contact-check spacing (<= 3 cm) of touching it
        assert float(geom.clearance(state.x, state.y)) < CFG.drone_radius + 0.01
        assert state.y == pytest.approx(0.45 - CFG.drone_radius, abs=0.03)
    finally:
        env.close()


def test_time_limit_truncates():
    cfg = dataclasses.replace(CFG, max_steps=5)
    env = NavigationEnv(cfg, [scen.Scenario(0, 0, ())], render=False)
    try:
        env.reset(seed=0)
        for k in range(1, 6):
            _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
            assert not terminated
            assert truncated == (k == 5)
            assert info["step"] == k
    finally:
        env.close()


def test_success_at_the_goal_line_terminates():
    env = NavigationEnv(CFG, [scen.Scenario(0, 0, ())], render=False)
    try:
        env.reset(seed=0)
        prev_y = env.privileged().state.y
        for _ in range(300):
            _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
            y = env.privileged().state.y
            if terminated or truncated:
                break
            assert y < CFG.goal_y and not info["success"]
            prev_y = y
        assert terminated and not truncated
        assert info["success"] and not info["collision"]
        assert y >= CFG.goal_y > prev_y
        # 12 m at no more than the 1.16 m/s terminal speed takes at least 104 steps
        assert info["step"] >= math.floor(12.0 / terminal_speed(CFG.max_tilt) / CFG.dt)
    finally:
        env.close()


def test_privileged_state_is_not_in_the_observation(scenes):
    env = NavigationEnv(CFG, scenes[:2], render=False)
    try:
        obs, info = env.reset(seed=0)
        assert set(obs) == {"depth", "features"}
        assert set(env.observation_space.spaces) == {"depth", "features"}
        obs, *_ = env.step(np.ones(2, np.float32))
        assert set(obs) == {"depth", "features"}
        # privileged() is a copy: changing it does not move the drone
        priv = env.privileged()
        priv.state.x += 3.0
        assert env.privileged().state.x != priv.state.x
    finally:
        env.close()


def test_gymnasium_api_conformance(scenes):
    from gymnasium.utils.env_checker import check_env

    env = NavigationEnv(CFG, scenes[:3], render=True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warnings either
            check_env(env, skip_render_check=True)
        obs, info = env.reset(seed=123)
        assert env.observation_space.contains(obs)
        assert isinstance(info, dict)
        out = env.step(env.action_space.sample())
        assert len(out) == 5
        obs, r, terminated, truncated, info = out
        assert env.observation_space.contains(obs)
        assert isinstance(r, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
    finally:
        env.close()


def rollout(env: NavigationEnv, seed: int, n: int = 30) -> tuple[list, list, int]:
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames, rewards = [obs], []
    for _ in range(n):
        obs, r, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        frames.append(obs)
        rewards.append(r)
        if terminated or truncated:
            break
    return frames, rewards, info["scenario"]


def test_same_seed_same_trajectory(scenes):
    a = NavigationEnv(CFG, scenes[:5], render=True)
    b = NavigationEnv(CFG, scenes[:5], render=True)
    try:
        fa, ra, sa = rollout(a, 7)
        fb, rb, sb = rollout(b, 7)
        assert sa == sb and ra == rb and len(fa) == len(fb)
        for x, y in zip(fa, fb, strict=True):
            np.testing.assert_array_equal(x["depth"], y["depth"])
            np.testing.assert_array_equal(x["features"], y["features"])
        # scene choice follows the seed: several seeds pick more than one scene
        picks = {a.reset(seed=s)[1]["scenario"] for s in range(12)}
        assert len(picks) > 1
    finally:
        a.close()
        b.close()


def test_reset_does_not_depend_on_the_previous_episode():
    """The first observation after reset(seed) is the same for a fresh env and one that has flown before
    (the drone's collision sphere, left where the last episode ended, must not show in the ultrasonic)."""
    cfg = dataclasses.replace(CFG, max_steps=25)
    scene = [scen.Scenario(0, 0, ())]
    a, b = NavigationEnv(cfg, scene, render=True), NavigationEnv(cfg, scene, render=True)
    try:
        a.reset(seed=0)
        for _ in range(25):  # ends about 1.8 m ahead of the start, inside the front ultrasonic's range
            a.step(np.array([1.0, 0.0], np.float32))
        oa, _ = a.reset(seed=1)
        ob, _ = b.reset(seed=1)
        np.testing.assert_array_equal(oa["features"], ob["features"])
        np.testing.assert_array_equal(oa["depth"], ob["depth"])
        front = decode(oa["features"].reshape(6, N_BINS)[3], 0.0, CFG.ultrasonic_max)
        assert front == pytest.approx(CFG.ultrasonic_max, abs=1e-5)  # nothing ahead in an empty scene
    finally:
        a.close()
        b.close()


def test_observation_delay_returns_the_frame_from_k_steps_earlier(scenes):
    k = 3
    plain = NavigationEnv(CFG, scenes[:1], render=True)
    late = NavigationEnv(dataclasses.replace(CFG, obs_delay_steps=k), scenes[:1], render=True)
    try:
        p0, _ = plain.reset(seed=0)
        l0, _ = late.reset(seed=0)
        fresh = [p0]
        actions = [np.array([1.0, 0.5 * (-1) ** (t // 4)], np.float32) for t in range(15)]
        for t, a in enumerate(actions, start=1):
            po, pr, *_ = plain.step(a)
            lo, lr, *_ = late.step(a)
            fresh.append(po)
            assert lr == pr  # only the observation is delayed, not the dynamics or the reward
            want = fresh[max(t - k, 0)]
            np.testing.assert_array_equal(lo["features"], want["features"])
            np.testing.assert_array_equal(lo["depth"], want["depth"])
        # and the delayed one really differs from the fresh one while the drone accelerates
        assert not np.array_equal(lo["features"], po["features"])
    finally:
        plain.close()
        late.close()


# --- 4. scenarios ----------------------------------------------------------------------------------------


def test_scenarios_are_deterministic(scenes):
    again = scen.generate(ScenarioConfig(), SimConfig(), ExpertConfig())
    assert scen.content_hash(again) == scen.content_hash(scenes)
    # a fresh computation by the internal generator, bypassing both the in-process and the disk cache, with
    # configs equal in value but different objects
    fresh = scen._generate(ScenarioConfig(), SimConfig(), ExpertConfig())
    assert fresh is not scenes
    assert scen.content_hash(fresh) == scen.content_hash(scenes)
    assert fresh == scenes
    # the hash depends on the content: another base seed gives other scenes
    other = scen._generate(
        dataclasses.replace(ScenarioConfig(), n_scenes=3, base_seed=7), SimConfig(), ExpertConfig()
    )
    assert scen.content_hash(other) != scen.content_hash(scenes[:3])


def test_hundred_scenes_split_eighty_ten_ten(scenes):
    assert len(scenes) == 100
    assert [s.index for s in scenes] == list(range(100))
    seeds = [s.seed for s in scenes]
    assert seeds == sorted(set(seeds))  # distinct generator attempts, in order
    train, test = scen.split(scenes)  # the paper's 90 training scenes less the 10 held out for validation
    assert len(train) == 80 and len(test) == 10
    assert [s.index for s in train] == list(range(80)) and [s.index for s in test] == list(range(90, 100))


def test_every_scene_has_a_path(scenes):
    sim, ecfg, scfg = SimConfig(), ExpertConfig(), ScenarioConfig()
    for s in scenes:
        assert scen.has_path(scen.occupancy(s.geometry(scfg, sim), sim, ecfg), sim, ecfg), s.index


def test_obstacle_kinds_sizes_and_placement(scenes):
    scfg = ScenarioConfig()
    kinds_seen = set()
    for s in scenes:
        assert scfg.min_obstacles <= len(s.obstacles) <= scfg.max_obstacles
        for kind, x, y, yaw in s.obstacles:
            assert kind in (scen.WALL_1M, scen.WALL_3M, scen.BUCKET)
            assert scfg.place_x[0] <= x <= scfg.place_x[1] and scfg.place_y[0] <= y <= scfg.place_y[1]
            assert 0.0 <= yaw <= math.pi + 5e-4  # rounded to the millimetre(-radian)
            kinds_seen.add(kind)
        g = s.geometry(scfg, CFG)
        assert len(g) == len(s.obstacles) + 2  # plus the two side walls
        for i in range(len(g)):
            k = int(g.kind[i])
            if k == scen.WALL_1M:  # 1 m wide x 3 m tall, thin
                assert (2 * g.hx[i], 2 * g.hy[i], g.height[i], g.radius[i]) == pytest.approx(
                    (1.0, 0.1, 3.0, 0)
                )
            elif k == scen.WALL_3M:  # 3 m wide x 3 m tall
                assert (2 * g.hx[i], 2 * g.hy[i], g.height[i], g.radius[i]) == pytest.approx(
                    (3.0, 0.1, 3.0, 0)
                )
            elif k == scen.BUCKET:  # 0.7 m diameter x 1.5 m tall
                assert (2 * g.radius[i], g.height[i], g.hx[i]) == pytest.approx((0.7, 1.5, 0.0))
            else:
                assert k == scen.SIDE_WALL
                inner = g.x[i] + (g.hx[i] if g.x[i] < 5 else -g.hx[i])
                assert inner == pytest.approx(0.0 if g.x[i] < 5 else 10.0)
    assert kinds_seen == {scen.WALL_1M, scen.WALL_3M, scen.BUCKET}


def _path(obstacles_: tuple) -> bool:
    sim, ecfg, scfg = SimConfig(), ExpertConfig(), ScenarioConfig()
    geom = scen.Scenario(0, 0, obstacles_).geometry(scfg, sim)
    return scen.has_path(scen.occupancy(geom, sim, ecfg), sim, ecfg)


def test_a_wall_across_the_arena_has_no_path():
    w = scen.WALL_3M
    # four 3 m walls at y = 5 covering x in [-0.5, 10]
    assert not _path(tuple((w, x, 5.0, 0.0) for x in (1.0, 3.5, 6.0, 8.5)))
    # remove one: a 2 m gap opens
    assert _path(tuple((w, x, 5.0, 0.0) for x in (1.0, 3.5, 8.5)))
    assert _path(())
    # a gap narrower than the drone plus its inflation (0.38 + 2 x 0.15) is closed; a 1 m gap is open
    for gap, open_ in ((0.5, False), (1.0, True)):
        walls = ((w, 1.0, 5.0, 0.0), (w, 3.5, 5.0, 0.0), (w, 6.5 + gap, 5.0, 0.0), (w, 9.0 + gap, 5.0, 0.0))
        assert _path(walls) == open_, gap


def test_ranges_at_any_angle_agree_with_the_ultrasonic_rays_and_a_wall_behind(world):
    x0, y0, back = 5.0, 2.0, 1.1  # heading +y: a wall 1.1 m behind the drone's centre
    world.load(obstacles(box(x0, y0 - back - 0.05, 1.0, 0.05)))
    ring = world.ranges(level(x0, y0), (math.pi, -math.pi / 2, 0.0, math.pi / 2))
    np.testing.assert_allclose(ring[0], back - CFG.drone_radius, atol=0.01)  # behind: the ultrasonics miss it
    np.testing.assert_allclose(ring[1:], world.ultrasonic(level(x0, y0)))


def test_route_goal_feature_points_along_the_planned_route_not_at_the_goal(scenes):
    from iarl.expert.planner import plan_for

    scene = scenes[0]
    goal_env = NavigationEnv(cfg=SimConfig(), scenes=[scene], render=False)
    route_env = NavigationEnv(cfg=SimConfig(goal_feature="route"), scenes=[scene], render=False)
    plan = plan_for(scene, SimConfig(), ExpertConfig(), ScenarioConfig())
    differ = 0
    for env in (goal_env, route_env):
        env.reset(seed=0, options={"scene": scene})
    for x, y in [(2.0, 1.0), (5.0, 3.0), (8.0, 6.0), (3.5, 8.5)]:
        s = level(x, y)
        dx, dy = plan.direction(x, y)
        route = route_env.sensors.scalars(s)[5]
        assert route == pytest.approx(goal_angle(s, (x + dx, y + dy)), abs=1e-9)
        assert goal_env.sensors.scalars(s)[5] == pytest.approx(goal_angle(s, CFG.goal), abs=1e-9)
        differ += abs(route - goal_angle(s, CFG.goal)) > 0.05
    assert differ >= 1  # somewhere in the scene the route bends away from the straight line to the goal
    for env in (goal_env, route_env):
        env.close()
    with pytest.raises(ValueError, match="goal_feature"):
        NavigationEnv(cfg=SimConfig(goal_feature="compass"), scenes=[scene], render=False)


def test_the_compiled_inner_loops_and_mpc_compute_what_their_python_source_does() -> None:
    """numba compiles `dynamics.integrate` and the MPC's solve (iarl/sim/dynamics.py): run against their own
    Python source (`py_func`) on random states and commands, they agree to rounding."""
    from iarl.expert import mpc as mpc_module
    from iarl.sim import dynamics
    from iarl.sim.drone import pack_state

    rng = np.random.default_rng(3)
    drone = Drone()
    for _ in range(20):
        start = rng.normal(0.0, 0.5, dynamics.STATE_SIZE)
        pitch, roll = rng.uniform(-0.5, 0.5, 2)
        compiled, source = start.copy(), start.copy()
        dynamics.integrate(compiled, pitch, roll, drone.substeps, drone.h, drone.params)
        dynamics.integrate.py_func(source, pitch, roll, drone.substeps, drone.h, drone.params)
        np.testing.assert_allclose(compiled, source, rtol=1e-12, atol=1e-12)
        assert not np.allclose(compiled, start)  # it did move
        state = DroneState(*rng.normal(0.0, 0.5, 12))
        targets = np.array([state.x, state.y]) + rng.normal(0.0, 0.3, (3, 2)).cumsum(axis=0)
        args = (pack_state(state), targets, 3, 0.5, drone.cfg.max_tilt, ExpertConfig().mpc_input_weight)
        args += (drone.substeps, drone.h, drone.params)
        np.testing.assert_allclose(
            mpc_module._commands(*args), mpc_module._commands.py_func(*args), atol=1e-9
        )


def test_a_new_set_point_reaches_the_compiled_loops() -> None:
    """The SITL vehicle changes its height and heading set points by assigning `drone.cfg`: the compiled
    loops then hold the new height."""
    drone = Drone()
    drone.reset(0.0, 0.0)
    drone.cfg = dataclasses.replace(drone.cfg, height=drone.cfg.height + 1.0)
    for _ in range(80):
        drone.step(0.0, 0.0)
    assert drone.s.z == pytest.approx(drone.cfg.height, abs=0.05)
