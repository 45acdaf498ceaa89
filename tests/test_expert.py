"""The expert (docs/architecture.md, "Roles": expert): cost-to-go planner, MPC, the intervention model G and the Expert interface.

Expected values are derived by hand or by an independent reference implementation, never copied from a run.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from sim_util import HEADING_Y, obstacles

from iarl.config import ExpertConfig, ScenarioConfig, SimConfig
from iarl.expert import gate, gate_fit
from iarl.expert.expert import Expert
from iarl.expert.mpc import MPC
from iarl.expert.pilot import SafetyPilot
from iarl.expert.planner import NEIGHBOURS, Plan, cost_to_go, plan_for, successors
from iarl.sim import scenarios as scen
from iarl.sim.drone import Drone, DroneState
from iarl.sim.env import NavigationEnv

SIM, ECFG, SCFG = SimConfig(), ExpertConfig(), ScenarioConfig()
R2 = math.sqrt(2.0)


# --- 5. planner ----------------------------------------------------------------------------------------------


def hand_grid() -> tuple[np.ndarray, np.ndarray]:
    """6 x 6, free[i, j] with i along x and j along y; goal is the row j = 5; a wall at j = 3 over i = 1..4
    leaves a one-cell gap at each side."""
    free = np.ones((6, 6), dtype=bool)
    free[1:5, 3] = False
    goal = np.zeros((6, 6), dtype=bool)
    goal[:, 5] = True
    return free, goal


def test_dijkstra_cost_to_go_on_a_hand_made_grid():
    free, goal = hand_grid()
    cost = cost_to_go(free, goal, (1.0, 1.0))
    inf = math.inf
    # worked by hand: straight moves cost 1, diagonal ones sqrt(2); the gaps are (0, 3) and (5, 3)
    expected = {
        (0, 5): 0.0,
        (3, 5): 0.0,
        (2, 4): 1.0,
        (0, 3): 2.0,  # up, up
        (5, 3): 2.0,
        (2, 3): inf,  # inside the wall
        (0, 2): 3.0,
        (1, 2): 2 + R2,  # diagonal into the gap (0, 3), then up twice
        (2, 2): 3 + R2,  # one step left to (1, 2)
        (3, 2): 3 + R2,  # by symmetry
        (4, 2): 2 + R2,
        (1, 1): 3 + R2,  # diagonal to (0, 2) or up to (1, 2): both 3 + sqrt 2
        (2, 1): 2 + 2 * R2,  # diagonal to (1, 2), diagonal into the gap, up twice
        (0, 0): 5.0,
        (1, 0): 4 + R2,
        (2, 0): 3 + 2 * R2,
        (3, 0): 3 + 2 * R2,
    }
    for (i, j), want in expected.items():
        assert cost[i, j] == pytest.approx(want, abs=1e-12), (i, j)


def test_dijkstra_marks_cells_cut_off_from_the_goal_unreachable():
    free = np.ones((4, 3), dtype=bool)
    free[:, 1] = False  # the middle row is solid
    goal = np.zeros_like(free)
    goal[:, 2] = True
    cost = cost_to_go(free, goal, (1.0, 1.0))
    assert np.all(np.isinf(cost[:, :2])) and np.all(cost[:, 2] == 0.0)
    assert np.all(np.isinf(cost_to_go(free, np.zeros_like(free), (1.0, 1.0))))  # no goal at all


def reference_dijkstra(
    free: np.ndarray, goal: np.ndarray, cell: tuple[float, float], factor: np.ndarray | None = None
) -> np.ndarray:
    """A textbook heap Dijkstra over free cells, multi-source from the goal cells; a move costs its length
    times the mean `factor` of its two cells."""
    nx, ny = free.shape
    dist = np.full((nx, ny), np.inf)
    heap = []
    for i, j in zip(*np.nonzero(goal & free), strict=True):
        dist[i, j] = 0.0
        heap.append((0.0, int(i), int(j)))
    heapq.heapify(heap)
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di, dj in NEIGHBOURS:
            a, b = i + di, j + dj
            if 0 <= a < nx and 0 <= b < ny and free[a, b]:
                move = 1.0 if factor is None else 0.5 * (factor[i, j] + factor[a, b])
                nd = d + move * math.hypot(di * cell[0], dj * cell[1])
                if nd < dist[a, b]:
                    dist[a, b] = nd
                    heapq.heappush(heap, (nd, a, b))
    return dist


def test_dijkstra_matches_a_reference_on_random_grids_with_rectangular_cells():
    rng = np.random.default_rng(3)
    for _ in range(5):
        free = rng.random((14, 11)) > 0.3
        goal = np.zeros_like(free)
        goal[:, -1] = True
        cell = (0.5, 0.8)
        np.testing.assert_allclose(
            cost_to_go(free, goal, cell), reference_dijkstra(free, goal, cell), atol=1e-9
        )
        factor = 1.0 + 3.0 * rng.random(free.shape)  # the planner's clearance cost per metre
        cost = cost_to_go(free, goal, cell, factor)
        np.testing.assert_allclose(cost, reference_dijkstra(free, goal, cell, factor), atol=1e-9)
        assert_successors_descend(cost, successors(cost, cell, factor), cell, factor)


def assert_successors_descend(
    cost: np.ndarray, succ: np.ndarray, cell: tuple[float, float], factor: np.ndarray | None = None
) -> None:
    nx, ny = cost.shape
    flat = np.flatnonzero(np.isfinite(cost.reshape(-1)) & (cost.reshape(-1) > 0))
    i, j = np.divmod(flat, ny)
    si, sj = np.divmod(succ[flat], ny)
    di, dj = si - i, sj - j
    assert np.all((np.abs(di) <= 1) & (np.abs(dj) <= 1) & ((di != 0) | (dj != 0)))  # a neighbour
    step = np.hypot(di * cell[0], dj * cell[1])
    if factor is not None:  # a move costs its length times the mean cost per metre of its two ends
        step = step * 0.5 * (factor[i, j] + factor[si, sj])
    # on a shortest path: the successor's cost plus the move is the cell's cost, so cost strictly falls
    np.testing.assert_allclose(cost[si, sj] + step, cost[i, j], atol=1e-9)
    assert np.all(cost[si, sj] < cost[i, j])
    goals = np.flatnonzero(cost.reshape(-1) == 0)
    assert np.all(succ[goals] == goals)


def test_successors_descend_the_cost_on_the_hand_grid():
    free, goal = hand_grid()
    cost = cost_to_go(free, goal, (1.0, 1.0))
    succ = successors(cost, (1.0, 1.0))
    assert_successors_descend(cost, succ, (1.0, 1.0))
    # (2, 1) must go diagonally to (1, 2) (the unique optimum 2 + 2 sqrt 2)
    assert divmod(int(succ[2 * 6 + 1]), 6) == (1, 2)


def test_successors_descend_on_a_real_plan_and_blocked_cells_escape(scenes):
    plan = plan_for(scenes[90], SIM, ECFG, SCFG)
    assert_successors_descend(plan.cost, plan.succ, plan.cell, plan.factor)
    blocked = np.flatnonzero(~plan.reachable.reshape(-1))
    assert blocked.size > 0
    assert np.all(plan.reachable.reshape(-1)[plan.succ[blocked]])  # each leads to a reachable cell


def test_direction_in_an_empty_scene_points_to_the_goal_line():
    plan = Plan(scen.Scenario(0, 0, ()).geometry(SCFG, SIM), SIM, ECFG)
    for x, y in ((5.0, -1.0), (2.0, 3.0), (8.0, 8.0)):
        dx, dy = plan.direction(x, y)
        assert math.hypot(dx, dy) == pytest.approx(1.0)
        assert dy > 0.99, (x, y, dx, dy)
    # the goal is the whole line y >= 11, so the cost-to-go is the straight-line distance to it
    assert plan.cost_at(5.0, -1.0) == pytest.approx(11.0 - (-1.0), abs=2 * plan.cell[1])


def test_following_the_plan_reaches_the_goal_with_clearance(scenes):
    spacing = ECFG.ref_speed * SIM.dt
    for index in (0, 45, 90, 99):
        scene = scenes[index]
        geom = scene.geometry(SCFG, SIM)
        plan = plan_for(scene, SIM, ECFG, SCFG)
        x, y = SIM.start
        length = 0.0
        for _ in range(3000):
            ((nx, ny_),) = plan.targets(x, y, 1, spacing)
            length += math.hypot(nx - x, ny_ - y)
            x, y = nx, ny_
            assert float(geom.clearance(x, y)) > SIM.drone_radius, (index, x, y)
            if y >= SIM.goal_y:
                break
        assert y >= SIM.goal_y, index
        assert length < 2.0 * (SIM.goal_y - SIM.start[1])  # no wandering


def test_soft_clearance_cost_keeps_the_preferred_gap_where_there_is_room():
    # one 3 m wall across the middle with 3.5 m of open arena either side: the distance-only path grazes
    # its end; the clearance cost keeps the line at least preferred_gap from it, reachability unchanged
    wall = obstacles((0, 5.0, 5.0, 0.0, 1.5, 0.05, 0.0, 3.0))
    spacing = ECFG.ref_speed * SIM.dt

    def min_gap(ecfg: ExpertConfig) -> tuple[float, Plan]:
        plan = Plan(wall, SIM, ecfg)
        x, y = SIM.start
        gap = math.inf
        for _ in range(3000):
            ((x, y),) = plan.targets(x, y, 1, spacing)
            gap = min(gap, float(wall.clearance(x, y)) - SIM.drone_radius)
            if y >= SIM.goal_y:
                break
        assert y >= SIM.goal_y
        return gap, plan

    distance_only, plain = min_gap(ExpertConfig(clearance_weight=0.0))
    soft, costed = min_gap(ECFG)
    assert distance_only < ECFG.pilot_take_over_clearance  # the paper's shortest path: inside the zone
    assert soft >= 0.85 * ECFG.preferred_gap  # the quadratic tail trades the last few cm against length
    assert soft > 2 * ECFG.pilot_take_over_clearance
    assert np.array_equal(plain.reachable, costed.reachable)


def test_the_safety_pilot_does_not_take_over_from_the_reference_policy(nav_env, scenes):
    # the expert's own line must not be what its pilot would intervene on (see iarl.expert.planner)
    expert = Expert(SIM, ECFG, SCFG, mode="never")
    steps = taken = 0
    for scene in scen.split(scenes, SCFG)[1][:4]:
        nav_env.reset(seed=0, options={"scene": scene})
        expert.reset(scene.index)
        pilot = SafetyPilot(SIM, ECFG)
        while True:
            priv = nav_env.privileged()
            taken += pilot.decide(priv.state, nav_env.geometry)
            steps += 1
            _, _, terminated, truncated, info = nav_env.step(expert.act(priv).a_ref)
            if terminated or truncated:
                break
        assert info["success"], scene.index
    assert taken <= 0.01 * steps, f"pilot took over on {taken} of {steps} steps"


# --- 6. MPC ----------------------------------------------------------------------------------------------------


def test_mpc_tracks_targets_moving_forward_at_0_3():
    mpc, drone = MPC(SIM, ECFG), Drone(SIM)
    drone.reset(5.0, 0.0)
    v = 0.3
    for k in range(30):  # 3 s; the reference point moves at 0.3 m/s along +y (forward)
        t = k * SIM.dt
        targets = np.array([[5.0, v * (t + SIM.dt * (j + 1))] for j in range(ECFG.mpc_horizon)])
        a = mpc.first_action(drone.s, targets)
        assert a.shape == (2,) and np.all(np.abs(a) <= 1.0)
        drone.step(float(a[0]) * SIM.max_tilt, float(a[1]) * SIM.max_tilt)
    assert drone.s.vy == pytest.approx(v, rel=0.10)
    assert abs(drone.s.x - 5.0) < 0.02 and abs(drone.s.vx) < 0.02
    assert drone.s.y == pytest.approx(v * 3.0, abs=0.1)  # and it kept up with the reference


def test_mpc_with_targets_relative_to_the_drone_as_the_expert_uses_it():
    mpc, drone = MPC(SIM, ECFG), Drone(SIM)
    drone.reset(5.2, 0.0)  # 0.2 m right of the x = 5 line
    for _ in range(30):
        targets = np.array([[5.0, drone.s.y + 0.03 * (j + 1)] for j in range(ECFG.mpc_horizon)])
        a = mpc.first_action(drone.s, targets)
        drone.step(float(a[0]) * SIM.max_tilt, float(a[1]) * SIM.max_tilt)
    assert drone.s.vy == pytest.approx(0.3, rel=0.10)
    assert abs(drone.s.x - 5.0) < 0.05  # came back to the line


def test_mpc_rolls_toward_lateral_targets():
    mpc = MPC(SIM, ECFG)
    rest = DroneState(x=5.0, y=2.0, z=SIM.height, yaw=HEADING_Y)
    right = np.array([[5.0 + 0.03 * (j + 1), 2.0] for j in range(3)])  # heading +y: right is +x
    a = mpc.first_action(rest, right)
    assert a[1] > 0.1 and abs(a[0]) < 0.05
    left = np.array([[5.0 - 0.03 * (j + 1), 2.0] for j in range(3)])
    a = mpc.first_action(rest, left)
    assert a[1] < -0.1 and abs(a[0]) < 0.05
    behind = np.array([[5.0, 2.0 - 0.03 * (j + 1)] for j in range(3)])
    a = mpc.first_action(rest, behind)
    assert a[0] < -0.1 and abs(a[1]) < 0.05


def test_mpc_output_is_always_within_bounds():
    mpc = MPC(SIM, ECFG)
    rng = np.random.default_rng(0)
    saw_saturation = False
    for _ in range(60):
        s = DroneState(
            x=rng.uniform(0, 10),
            y=rng.uniform(-1, 11),
            z=SIM.height,
            vx=rng.uniform(-1.2, 1.2),
            vy=rng.uniform(-1.2, 1.2),
            roll=rng.uniform(-0.1, 0.1),
            pitch=rng.uniform(-0.1, 0.1),
            yaw=HEADING_Y,
        )
        targets = np.array([s.x, s.y]) + rng.normal(0.0, 3.0, (3, 2))
        u = mpc.solve(s, targets)
        assert u.shape == (3, 2) and np.all(np.abs(u) <= 1.0)
        saw_saturation |= bool(np.any(np.abs(u) == 1.0))
    assert saw_saturation  # far targets do ask for more than full tilt: the clip is exercised
    far = mpc.first_action(
        DroneState(x=5.0, y=2.0, z=SIM.height, yaw=HEADING_Y), np.array([[15.0, 12.0]] * 3)
    )
    np.testing.assert_allclose(far, [1.0, 1.0])  # 10 m ahead and 10 m right: full pitch and roll


# --- 7. gate -------------------------------------------------------------------------------------------------


def test_gate_feature_layout_for_known_obstacles():
    assert gate.n_features() == 4 + 3 * 10 == 34
    geom = obstacles(
        (scen.WALL_1M, 5.0, 4.0, 0.0, 0.5, 0.05, 0.0, 3.0),  # closest point (5, 3.95): 2.95 m from (5, 1)
        (scen.BUCKET, 6.0, 3.0, 0.0, 0.0, 0.0, 0.35, 1.5),  # centre sqrt 5 away: surface at 1.886 m
    )
    # bucket's closest point: centre minus radius along the unit vector (1, 2) / sqrt 5 from the drone
    bx, by = 1.0 - 0.35 / math.sqrt(5), 2.0 - 0.70 / math.sqrt(5)  # relative to the drone
    wx, wy = 0.0, 2.95
    s = DroneState(x=5.0, y=1.0, z=1.0, vx=0.1, vy=0.4, roll=0.02, pitch=-0.03, yaw=HEADING_Y)
    f = gate.gate_features(s, geom)
    assert f.shape == (34,) and f.dtype == np.float32
    # heading +y: forward = world y, right = world x
    np.testing.assert_allclose(f[:4], [0.02, -0.03, 0.4, 0.1], atol=1e-6)
    np.testing.assert_allclose(f[4:7], [scen.BUCKET, by, bx], atol=1e-6)  # the nearer one first
    np.testing.assert_allclose(f[7:10], [scen.WALL_1M, wy, wx], atol=1e-6)
    assert np.all(np.isnan(f[10:]))  # eight missing obstacles
    # heading +x (yaw 0): forward = world x, right = -world y
    s0 = DroneState(x=5.0, y=1.0, z=1.0, vx=0.1, vy=0.4, yaw=0.0)
    f0 = gate.gate_features(s0, geom)
    np.testing.assert_allclose(f0[2:4], [0.1, -0.4], atol=1e-6)
    np.testing.assert_allclose(f0[4:10], [scen.BUCKET, bx, -by, scen.WALL_1M, wx, -wy], atol=1e-6)


def test_gate_features_keep_the_ten_nearest_in_order():
    ys = np.arange(12) * 0.5 + 2.0  # twelve buckets straight ahead, farther and farther
    geom = obstacles(*[(scen.BUCKET, 5.0, float(y), 0.0, 0.0, 0.0, 0.35, 1.5) for y in ys[::-1]])
    f = gate.gate_features(DroneState(x=5.0, y=0.0, z=1.0, yaw=HEADING_Y), geom)
    assert not np.any(np.isnan(f))
    obs = f[4:].reshape(10, 3)
    np.testing.assert_allclose(obs[:, 1], ys[:10] - 0.35, atol=1e-5)  # forward distance to each rim
    np.testing.assert_allclose(obs[:, 2], 0.0, atol=1e-5)


@pytest.fixture
def wall_ahead() -> scen.Obstacles:
    # a 3 m wall across at y = 3: its face toward the start is at y = 2.95
    return scen.Scenario(0, 0, ((scen.WALL_3M, 5.0, 3.0, 0.0),)).geometry(SCFG, SIM)


def state_at(y: float, vy: float = 0.0) -> DroneState:
    return DroneState(x=5.0, y=y, z=SIM.height, vy=vy, yaw=HEADING_Y)


FACE = 2.95
DANGER = state_at(1.5, vy=1.0)  # predicted gap 2.95 - (1.5 + 1.0 * 1 s) - 0.19 = 0.26 < 0.30
CLEAR = state_at(1.5)  # gap 1.26 > 0.60
MARGINAL = state_at(2.3)  # gap 0.46: between the take-over and the hand-back clearances


def test_safety_pilot_predicted_gap(wall_ahead):
    pilot = SafetyPilot(SIM, ECFG)
    horizon = ECFG.pilot_lookahead_s
    for y, vy in ((1.5, 1.0), (1.5, 0.0), (2.3, 0.0), (0.5, 0.6), (1.0, -0.5)):
        nearest_y = y + max(vy, 0.0) * horizon  # the closest approach over the horizon
        want = FACE - nearest_y - SIM.drone_radius
        assert pilot.predicted_gap(state_at(y, vy), wall_ahead) == pytest.approx(want, abs=1e-9)
    assert pilot.predicted_gap(DANGER, wall_ahead) < ECFG.pilot_take_over_clearance
    assert pilot.predicted_gap(CLEAR, wall_ahead) > ECFG.pilot_hand_back_clearance
    assert (
        ECFG.pilot_take_over_clearance
        < pilot.predicted_gap(MARGINAL, wall_ahead)
        < ECFG.pilot_hand_back_clearance
    )


def test_safety_pilot_takes_over_after_the_reaction_delay_and_holds(wall_ahead):
    pilot = SafetyPilot(SIM, ECFG)
    delay, hold = ECFG.pilot_reaction_steps, ECFG.pilot_min_hold_steps
    assert delay >= 1 and hold >= 2
    got = [pilot.decide(DANGER, wall_ahead) for _ in range(delay + 1)]
    assert got == [False] * delay + [True]  # reacts `delay` steps after it first saw the danger
    # now everything is clear at once; the pilot still keeps control for its minimum hold
    after = [pilot.decide(CLEAR, wall_ahead) for _ in range(hold + 5)]
    in_control = 1 + after.index(False)
    assert in_control >= hold
    assert in_control <= hold + 1  # and then hands back, being clear
    assert not any(after[after.index(False) :])


def test_safety_pilot_hysteresis(wall_ahead):
    pilot = SafetyPilot(SIM, ECFG)
    # a marginal gap never makes it take over
    assert not any(pilot.decide(MARGINAL, wall_ahead) for _ in range(20))
    for _ in range(ECFG.pilot_reaction_steps + 1):
        pilot.decide(DANGER, wall_ahead)
    assert pilot.in_control
    # once in control, a marginal gap is not clear enough to hand back, however long it lasts
    assert all(pilot.decide(MARGINAL, wall_ahead) for _ in range(20))
    # clear by the hand-back margin: it hands back
    assert not pilot.decide(CLEAR, wall_ahead)
    assert not any(pilot.decide(CLEAR, wall_ahead) for _ in range(10))


def test_safety_pilot_does_not_take_back_control_right_after_handing_back(wall_ahead):
    pilot = SafetyPilot(SIM, ECFG)
    for _ in range(ECFG.pilot_min_hold_steps + 3):  # a danger that lasts beyond the minimum hold
        pilot.decide(DANGER, wall_ahead)
    assert pilot.in_control
    got = [pilot.decide(CLEAR, wall_ahead) for _ in range(10)]
    assert got[0] is False  # clear: hands back
    assert not any(got)  # and stays out while it stays clear


def pairwise_auc(y: np.ndarray, p: np.ndarray) -> float:
    pos, neg = p[y > 0.5], p[y <= 0.5]
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return float((greater + 0.5 * ties) / (pos.size * neg.size))


@pytest.fixture(scope="module")
def fitted_gate(tmp_path_factory, scenes):
    import xgboost

    data = gate_fit.collect(3000, SIM, ECFG, SCFG)
    path = tmp_path_factory.mktemp("gate") / "gate.json"
    captured = {}
    real_train = xgboost.train

    def train(*args, **kwargs):
        captured["booster"] = real_train(*args, **kwargs)
        return captured["booster"]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(xgboost, "train", train)
        # one thread: on a busy 2-core machine XGBoost's two spinning threads run 10-50x slower
        mp.setattr(gate_fit.os, "cpu_count", lambda: 1)
        stats = gate_fit.fit(data, path)
    return data, path, stats, captured["booster"]


def test_gate_collect_ends_in_a_process_with_a_service_sigterm_handler():
    # `iarl up` fits the default gate after installing its SIGTERM handler (which only sets a flag); the
    # forked collection workers must still die when the pool is terminated early, or fitting hangs forever
    code = (
        "import signal; signal.signal(signal.SIGTERM, lambda *a: None)\n"
        "from iarl.expert.gate_fit import collect\n"
        "print(len(collect(1300, workers=2).y))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the process and any worker it forked
        proc.wait()
    assert proc.returncode == 0, err[-2000:]
    assert out.split()[-1] == "1300"


def test_gate_collect_gives_labelled_frames(fitted_gate):
    data, *_ = fitted_gate
    assert data.x.shape == (3000, gate.n_features()) and data.y.shape == (3000,)
    assert set(np.unique(data.y)) == {0.0, 1.0}
    assert 0.05 < data.y.mean() < 0.95  # the imperfect driver needs the pilot sometimes, not always
    assert np.all(np.diff(data.episode) >= 0) and len(np.unique(data.episode)) >= 5


def test_gate_fit_round_trips_through_its_json_file(fitted_gate):
    import xgboost

    data, path, stats, booster = fitted_gate
    with path.open() as fh:
        assert isinstance(json.load(fh), dict)  # XGBoost's own JSON format, not a pickle
    cut = np.quantile(np.unique(data.episode), 0.8)  # held out: the last 20% of episodes
    held = data.episode > cut
    assert stats["heldout_frames"] == int(held.sum()) > 0
    x, y = data.x[held], data.y[held]
    before = booster.predict(xgboost.DMatrix(x), iteration_range=(0, booster.best_iteration + 1))
    model = gate.GateModel(path)
    after = model.probs(x)
    np.testing.assert_allclose(after, before, atol=1e-6)
    assert model.prob(x[0]) == pytest.approx(float(before[0]), abs=1e-6)
    auc = pairwise_auc(y, after)
    assert auc > 0.9
    assert stats["heldout_auc"] == pytest.approx(auc, abs=1e-6)  # the saved model is the one reported
    eps = 1e-7
    logloss = -np.mean(y * np.log(after + eps) + (1 - y) * np.log(1 - after + eps))
    assert stats["heldout_logloss"] == pytest.approx(logloss, abs=1e-5)


def test_gate_model_missing_file(tmp_path):
    missing = tmp_path / "no-gate.json"
    with pytest.raises(FileNotFoundError, match=r"no-gate\.json.*iarl gate fit"):
        gate.GateModel(missing)


# --- 8. expert -----------------------------------------------------------------------------------------------


class FixedGate:
    """A stand-in for GateModel with a fixed intervention probability."""

    def __init__(self, p: float) -> None:
        self.p = p
        self.seen: list[np.ndarray] = []

    def prob(self, features: np.ndarray) -> float:
        self.seen.append(features)
        return self.p


@pytest.fixture
def nav_env(scenes):
    env = NavigationEnv(SIM, scen.split(scenes, SCFG)[1], SCFG, render=False)
    yield env
    env.close()


def drive(env: NavigationEnv, expert: Expert, steps: int, scene: scen.Scenario):
    env.reset(seed=0, options={"scene": scene})
    expert.reset(scene.index)
    for _ in range(steps):
        priv = env.privileged()
        d = expert.act(priv)
        yield priv, d
        _, _, terminated, truncated, _ = env.step(d.a_ref)
        if terminated or truncated:
            env.reset(seed=0, options={"scene": scene})


def test_expert_modes_always_and_never(nav_env, scenes):
    scene = scen.split(scenes, SCFG)[1][0]
    always, never = Expert(SIM, ECFG, SCFG, mode="always"), Expert(SIM, ECFG, SCFG, mode="never")
    for priv, d in drive(nav_env, always, 40, scene):
        assert d.g == 1 and d.p == 1.0
        assert d.a_ref.shape == (2,) and d.a_ref.dtype == np.float32 and np.all(np.abs(d.a_ref) <= 1.0)
        n = never.act(priv)
        assert n.g == 0 and n.p == 0.0
        np.testing.assert_array_equal(n.a_ref, d.a_ref)  # same reference policy, only g differs


def test_expert_rejects_bad_modes():
    with pytest.raises(ValueError, match="mode"):
        Expert(SIM, ECFG, SCFG, mode="sometimes")
    with pytest.raises(ValueError, match="gate"):
        Expert(SIM, ECFG, SCFG, gate=None, mode="gated")


def test_gated_expert_draws_g_from_bernoulli_p(nav_env, scenes):
    scene = scen.split(scenes, SCFG)[1][1]
    p = 0.3
    stub = FixedGate(p)
    expert = Expert(SIM, ECFG, SCFG, gate=stub, mode="gated", seed=5)
    n = 2500
    gs = []
    last = None
    for priv, d in drive(nav_env, expert, n, scene):
        assert d.p == p and d.g in (0, 1)
        gs.append(d.g)
        last = priv
    freq = float(np.mean(gs))
    assert abs(freq - p) < 4 * math.sqrt(p * (1 - p) / n)
    # draws are independent: runs of g are not longer than a Bernoulli process would give
    assert np.mean(np.array(gs[1:]) == np.array(gs[:-1])) == pytest.approx(p * p + (1 - p) ** 2, abs=0.05)
    # the gate saw the paper's features of the current state
    np.testing.assert_array_equal(stub.seen[-1], gate.gate_features(last.state, expert.geometry))
    for fixed, want in ((0.0, 0), (1.0, 1)):
        e = Expert(SIM, ECFG, SCFG, gate=FixedGate(fixed), mode="gated", seed=1)
        assert all(d.g == want for _, d in drive(nav_env, e, 30, scene))


def test_reference_policy_flies_test_scenes_to_the_goal(nav_env, scenes):
    expert = Expert(SIM, ECFG, SCFG, mode="never")
    for scene in scen.split(scenes, SCFG)[1][:3]:
        nav_env.reset(seed=0, options={"scene": scene})
        expert.reset(scene.index)
        min_clear = math.inf
        while True:
            d = expert.act(nav_env.privileged())
            _, _, terminated, truncated, info = nav_env.step(d.a_ref)
            s = nav_env.privileged().state
            min_clear = min(min_clear, float(nav_env.geometry.clearance(s.x, s.y)))
            if terminated or truncated:
                break
        assert info["success"] and not info["collision"], (scene.index, info)
        assert min_clear > SIM.drone_radius


def test_clearance_sweep_charges_a_closer_line_more_interventions(default_gate) -> None:
    from iarl.expert.check import clearance_sweep

    out = clearance_sweep(default_gate, gaps=(0.9, 0.4), scenes=[90, 93], workers=1)
    assert out[0.9]["episodes"] == out[0.4]["episodes"] == 2
    # the same competent pilot passing obstacles at 0.4 m instead of 0.9 m is taken over from far more often
    assert out[0.4]["ir"] > 2 * out[0.9]["ir"]


def test_an_onset_gate_learns_only_from_frames_the_drone_flew_itself() -> None:
    import dataclasses

    control = gate_fit.collect(1500, SIM, ECFG, SCFG, workers=1)
    onset = gate_fit.collect(1500, SIM, dataclasses.replace(ECFG, gate_labels="onset"), SCFG, workers=1)
    assert control.y.sum() > 0 and onset.y.sum() > 0
    # a take-over is one positive row in onset data; in control data it is every step the pilot holds (>= 5)
    assert onset.y.mean() < control.y.mean() / 3


class _OnceGate:
    """G that fires once (p = 1 on its first call), then never."""

    def __init__(self) -> None:
        self.calls = 0

    def prob(self, _features: np.ndarray) -> float:
        self.calls += 1
        return 1.0 if self.calls == 1 else 0.0


def test_the_gated_expert_keeps_control_for_its_hold_after_a_take_over(scenes) -> None:
    import dataclasses

    from iarl.sim.env import NavigationEnv

    ecfg = dataclasses.replace(ECFG, gate_hold_steps=4)
    expert = Expert(SIM, ecfg, SCFG, gate=_OnceGate(), mode="gated", seed=0)
    env = NavigationEnv(SIM, [scenes[0]], SCFG, render=False)
    env.reset(seed=0, options={"scene": scenes[0]})
    gs = []
    for _ in range(7):
        d = expert.act(env.privileged())
        gs.append(d.g)
        env.step(d.a_ref)
    env.close()
    assert gs == [1, 1, 1, 1, 0, 0, 0]  # one draw took over; the expert held 4 steps in all, then handed back
