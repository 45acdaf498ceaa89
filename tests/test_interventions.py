"""`iarl.interventions`: the geometry of a take-over's nearest obstacle, and pi_ref's line through G counted
step by step (the diagnostic of docs/results.md, "What holds IARL's intervention rate")."""

from __future__ import annotations

import math

import numpy as np

from iarl.interventions import LineStats, _nearest, fly
from iarl.sim import scenarios as scen
from iarl.sim.drone import DroneState


def _one_bucket(x: float, y: float) -> scen.Obstacles:
    a = lambda v: np.array([v], dtype=np.float64)  # noqa: E731
    return scen.Obstacles(
        kind=np.array([scen.BUCKET]),
        x=a(x),
        y=a(y),
        yaw=a(0.0),
        hx=a(0.0),
        hy=a(0.0),
        radius=a(0.2),
        height=a(1.0),
    )


def test_the_nearest_obstacles_bearing_is_in_the_body_frame_right_positive() -> None:
    heading_north = DroneState(x=0.0, y=0.0, yaw=math.pi / 2)  # yaw from world +x: facing +y
    dist, bearing, wall = _nearest(heading_north, _one_bucket(0.0, 2.0), scen.SIDE_WALL)
    assert abs(dist - 1.8) < 1e-9
    assert abs(bearing) < 1e-6 and not wall  # straight ahead
    _, bearing, _ = _nearest(heading_north, _one_bucket(1.0, 0.0), scen.SIDE_WALL)
    assert abs(bearing - 90.0) < 1e-6  # +x is to the right of a drone facing +y
    _, bearing, _ = _nearest(heading_north, _one_bucket(-1.0, -1.0), scen.SIDE_WALL)
    assert abs(bearing + 135.0) < 1e-6  # behind, to the left


def test_summary_counts_onsets_inside_the_camera_field_of_view() -> None:
    s = LineStats(steps=10, interventions=4, clearance=[0.5, 1.0, 2.0, 0.8])
    s.onset_clearance, s.onset_bearing_deg, s.onset_side_wall = [0.5, 0.8], [10.0, -60.0], [False, True]
    out = s.summary(hfov_deg=87.0)
    assert out["ir"] == 0.4 and out["onsets"] == 2
    assert out["onsets_nearest_in_camera_fov"] == 0.5  # 10 deg is inside +-43.5, -60 is not
    assert out["onsets_nearest_is_side_wall"] == 0.5
    assert out["steps_under_0.9m"] == 0.5 and out["steps_under_0.6m"] == 0.25


def test_pi_ref_through_g_is_counted_on_every_step(default_gate) -> None:
    out = fly(None, [0])
    assert out["policy"].steps == 0  # no weights: pi_ref only
    ref = out["pi_ref"]
    assert ref.episodes == 1 and ref.collisions == 0 and ref.steps > 50
    assert len(ref.clearance) == ref.steps and min(ref.clearance) > 0.0
    assert len(ref.onset_bearing_deg) == len(ref.onset_clearance) <= ref.interventions
