"""The 100 navigation scenes of paper section 5.1, generated from seeds.

Three obstacle kinds (1 m x 3 m walls, 3 m x 3 m walls, buckets 0.7 m x 1.5 m) with random count, position and
heading. A scene with no collision-free path from the start to the goal line on the planner's inflated grid is
dropped and generation moves on, so 100 valid scenes always result. Values are rounded to the millimetre so a
scene is bit-identical on every machine (numpy's PCG64 stream is platform-independent).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
from dataclasses import dataclass

import numpy as np

from iarl.config import ExpertConfig, ScenarioConfig, SimConfig, cache_dir

# obstacle kinds; 0 is "no obstacle" in G's features, SIDE_WALL the arena's side walls
WALL_1M, WALL_3M, BUCKET, SIDE_WALL = 1, 2, 3, 4
KIND_NAMES = {WALL_1M: "wall_1m", WALL_3M: "wall_3m", BUCKET: "bucket", SIDE_WALL: "side_wall"}
WALL_HEIGHT = 3.0
BUCKET_RADIUS = 0.35
BUCKET_HEIGHT = 1.5
SIDE_WALL_THICKNESS = 0.2
SIDE_WALL_SPAN = (-2.0, 12.0)  # y extent of the side walls
_GENERATOR_VERSION = 1  # bump when the generation procedure changes, to invalidate disk caches


@dataclass(frozen=True)
class Obstacles:
    """Obstacles in the plane (every obstacle is taller than the 1 m flight height, so 2-D is exact).

    Boxes have half extents (hx, hy) in their own frame rotated by `yaw`; buckets are circles of `radius`.
    """

    kind: np.ndarray  # int (N,)
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    hx: np.ndarray  # 0 for buckets
    hy: np.ndarray
    radius: np.ndarray  # 0 for boxes
    height: np.ndarray

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def closest_points(
        self, px: np.ndarray | float, py: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest point on each obstacle to each query point, and the (signed for circles) surface distance.

        Broadcasts query points of shape (...,) against obstacles (N,), returning arrays of shape (..., N).
        A point inside a box has distance 0.
        """
        px = np.asarray(px, dtype=np.float64)[..., None]
        py = np.asarray(py, dtype=np.float64)[..., None]
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx, dy = px - self.x, py - self.y
        # box: clamp in the box frame
        lx = np.clip(dx * c + dy * s, -self.hx, self.hx)
        ly = np.clip(-dx * s + dy * c, -self.hy, self.hy)
        bx = self.x + lx * c - ly * s
        by = self.y + lx * s + ly * c
        # circle: project onto the rim
        norm = np.maximum(np.hypot(dx, dy), 1e-9)
        cx = self.x + dx / norm * self.radius
        cy = self.y + dy / norm * self.radius
        is_circle = self.radius > 0
        qx = np.where(is_circle, cx, bx)
        qy = np.where(is_circle, cy, by)
        dist = np.where(is_circle, np.maximum(norm - self.radius, 0.0), np.hypot(px - bx, py - by))
        return qx, qy, dist

    def clearance(self, px: np.ndarray | float, py: np.ndarray | float) -> np.ndarray:
        """Distance from each point to the nearest obstacle surface."""
        return self.closest_points(px, py)[2].min(axis=-1)


@dataclass(frozen=True)
class Scenario:
    index: int  # 0..99; 0..79 train, 80..89 validation, 90..99 test (`subset`)
    seed: int  # the generator attempt that produced it
    obstacles: tuple[tuple[int, float, float, float], ...]  # (kind, x, y, yaw) of the random obstacles

    def geometry(self, scfg: ScenarioConfig | None = None, sim: SimConfig | None = None) -> Obstacles:
        return _geometry(self.obstacles, scfg or ScenarioConfig(), sim or SimConfig())

    def to_dict(self) -> dict:
        return {
            "index": self.index,
            "seed": self.seed,
            "obstacles": [
                {"kind": KIND_NAMES[k], "x": x, "y": y, "yaw": yaw} for k, x, y, yaw in self.obstacles
            ],
        }


def _geometry(obstacles: tuple, scfg: ScenarioConfig, sim: SimConfig) -> Obstacles:
    rows = []
    for kind, x, y, yaw in obstacles:
        if kind == BUCKET:
            rows.append((kind, x, y, yaw, 0.0, 0.0, BUCKET_RADIUS, BUCKET_HEIGHT))
        else:
            width = 1.0 if kind == WALL_1M else 3.0
            rows.append((kind, x, y, yaw, width / 2, scfg.wall_thickness / 2, 0.0, WALL_HEIGHT))
    y0, y1 = SIDE_WALL_SPAN
    half_t = SIDE_WALL_THICKNESS / 2
    for wx in (sim.arena_x[0] - half_t, sim.arena_x[1] + half_t):
        rows.append((SIDE_WALL, wx, (y0 + y1) / 2, 0.0, half_t, (y1 - y0) / 2, 0.0, WALL_HEIGHT))
    cols = list(zip(*rows, strict=True))
    return Obstacles(
        kind=np.array(cols[0], dtype=np.int64),
        **{
            name: np.array(col, dtype=np.float64)
            for name, col in zip(("x", "y", "yaw", "hx", "hy", "radius", "height"), cols[1:], strict=True)
        },
    )


def _random_obstacles(rng: np.random.Generator, scfg: ScenarioConfig) -> tuple:
    count = int(rng.integers(scfg.min_obstacles, scfg.max_obstacles + 1))
    kinds = rng.integers(WALL_1M, BUCKET + 1, size=count)
    xs = rng.uniform(*scfg.place_x, size=count)
    ys = rng.uniform(*scfg.place_y, size=count)
    yaws = rng.uniform(0.0, np.pi, size=count)
    return tuple(
        (int(k), round(float(x), 3), round(float(y), 3), round(float(a), 3))
        for k, x, y, a in zip(kinds, xs, ys, yaws, strict=True)
    )


def grid_axes(sim: SimConfig, ecfg: ExpertConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre coordinates of the planner's grid (x over the arena, y over the start-to-goal span)."""
    n = ecfg.grid
    x0, x1 = sim.arena_x
    y0, y1 = ecfg.grid_y
    xs = x0 + (np.arange(n) + 0.5) * (x1 - x0) / n
    ys = y0 + (np.arange(n) + 0.5) * (y1 - y0) / n
    return xs, ys


def occupancy(geom: Obstacles, sim: SimConfig, ecfg: ExpertConfig) -> np.ndarray:
    """Boolean (nx, ny) grid: True where a drone centre would be within radius + margin of an obstacle."""
    xs, ys = grid_axes(sim, ecfg)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return geom.clearance(gx, gy) < sim.drone_radius + ecfg.inflate_margin


def has_path(occ: np.ndarray, sim: SimConfig, ecfg: ExpertConfig) -> bool:
    """A free 8-connected path from the start cell to a cell on the goal line exists."""
    from scipy import ndimage

    xs, ys = grid_axes(sim, ecfg)
    labels, _ = ndimage.label(~occ, structure=np.ones((3, 3), dtype=bool))
    si = int(np.argmin(np.abs(xs - sim.start[0])))
    sj = int(np.argmin(np.abs(ys - sim.start[1])))
    if labels[si, sj] == 0:
        return False
    goal_rows = ys >= sim.goal_y
    return bool(np.any(labels[:, goal_rows] == labels[si, sj]))


@functools.lru_cache(maxsize=4)
def generate(
    scfg: ScenarioConfig | None = None, sim: SimConfig | None = None, ecfg: ExpertConfig | None = None
) -> tuple[Scenario, ...]:
    """The `n_scenes` valid scenes; attempts whose scene has no path are dropped.

    Generation takes several seconds (the path check rasterises every candidate), and every process of a
    cluster needs the scenes, so the result is cached on disk as JSON, keyed by the configs that shape it.
    """
    scfg, sim, ecfg = scfg or ScenarioConfig(), sim or SimConfig(), ecfg or ExpertConfig()
    key = hashlib.sha256(repr((scfg, sim, ecfg, _GENERATOR_VERSION)).encode()).hexdigest()[:16]
    path = cache_dir() / f"scenarios-{key}.json"
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        rows = json.loads(path.read_text())
        return tuple(
            Scenario(r["index"], r["seed"], tuple((int(k), x, y, a) for k, x, y, a in r["obstacles"]))
            for r in rows
        )
    scenes = _generate(scfg, sim, ecfg)
    with contextlib.suppress(OSError):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(
            json.dumps([{"index": s.index, "seed": s.seed, "obstacles": s.obstacles} for s in scenes])
        )
        os.replace(tmp, path)
    return scenes


def _generate(scfg: ScenarioConfig, sim: SimConfig, ecfg: ExpertConfig) -> tuple[Scenario, ...]:
    scenes: list[Scenario] = []
    attempt = 0
    while len(scenes) < scfg.n_scenes:
        rng = np.random.default_rng([scfg.base_seed, attempt])
        obstacles = _random_obstacles(rng, scfg)
        if has_path(occupancy(_geometry(obstacles, scfg, sim), sim, ecfg), sim, ecfg):
            scenes.append(Scenario(index=len(scenes), seed=attempt, obstacles=obstacles))
        attempt += 1
    return tuple(scenes)


SPLITS = ("train", "validation", "test")


def split(
    scenes: tuple[Scenario, ...], scfg: ScenarioConfig | None = None
) -> tuple[tuple[Scenario, ...], tuple[Scenario, ...]]:
    """The scenes actors fly (the first `n_train - n_validation`) and the paper's test scenes (the last
    `n_scenes - n_train`); the validation scenes between them are neither (`subset`)."""
    return subset(scenes, "train", scfg), subset(scenes, "test", scfg)


def subset(
    scenes: tuple[Scenario, ...], name: str, scfg: ScenarioConfig | None = None
) -> tuple[Scenario, ...]:
    """One split by name: `train` (flown by actors: 0..79), `validation` (held out from the paper's 90 training
    scenes for every choice: 80..89) or `test` (the paper's 10: 90..99, flown for the report)."""
    scfg = scfg or ScenarioConfig()
    n_fly = scfg.n_train - scfg.n_validation
    if not 0 <= n_fly <= scfg.n_train:
        raise ValueError(f"n_validation {scfg.n_validation} does not fit in {scfg.n_train} training scenes")
    parts = {
        "train": scenes[:n_fly],
        "validation": scenes[n_fly : scfg.n_train],
        "test": scenes[scfg.n_train :],
    }
    if name not in parts:
        raise ValueError(f"unknown scene split {name!r}: choose one of {', '.join(SPLITS)}")
    return parts[name]


def content_hash(scenes: tuple[Scenario, ...]) -> str:
    blob = json.dumps([s.to_dict() for s in scenes], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()
