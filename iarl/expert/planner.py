"""Cost-to-go planner of the reference policy (supplement, "Details of The Expert Simulation").

A 300 x 300 grid over the arena, obstacles inflated by the drone's radius plus a margin, 8-neighbour moves
costing the distance between cell centres, Dijkstra from the goal line for the cost-to-go of every cell.

Deviation: a move also costs more the closer it passes to an obstacle (a costmap inflation layer): up to
`clearance_weight` times its length at zero gap, falling quadratically to nothing at `preferred_gap`. The
paper's expert paid distance only, so its shortest paths graze every obstacle they pass; here that is inside
the safety pilot's take-over zone (predicted gap < 0.30 m), and G then took over from pi_ref itself 38% of
the time on the test scenes. An expert that intervenes on its own line would make "imitate the expert" and
"avoid being taken over" pull apart. With the soft cost the line keeps about `preferred_gap` where there is
room and still threads gaps that are narrower.
Each cell's successor is its neighbour on the shortest path (lowest neighbour cost plus move length), so
following successors descends the cost-to-go. Cells inside inflated obstacles (a driver can push the drone
there) lead to the nearest reachable free cell, so the expert always knows a way out.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from iarl.config import ExpertConfig, ScenarioConfig, SimConfig
from iarl.sim import scenarios as scen

NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def _span(d: int, n: int) -> tuple[slice, slice]:
    """Source and destination index ranges for a shift by d along an axis of length n."""
    return slice(max(0, -d), n - max(0, d)), slice(max(0, d), n - max(0, -d))


def _move_factor(factor: np.ndarray | None, shape: tuple[int, int], di: int, dj: int) -> np.ndarray | float:
    """Per-cell multiplier of the move from each cell to its (di, dj) neighbour: the mean of both ends."""
    if factor is None:
        return 1.0
    padded = np.pad(factor, 1, mode="edge")
    nx, ny = shape
    return 0.5 * (factor + padded[1 + di : 1 + di + nx, 1 + dj : 1 + dj + ny])


def cost_to_go(
    free: np.ndarray, goal: np.ndarray, cell: tuple[float, float], factor: np.ndarray | None = None
) -> np.ndarray:
    """Dijkstra cost from every cell to the nearest goal cell over free cells; inf if unreachable.

    `free`, `goal`: boolean (nx, ny); `cell`: the cell size (dx, dy) in metres; `factor`: optional (nx, ny)
    cost per metre (>= 1) of each cell, a move costing its length times the mean of its two ends' factors.
    """
    nx, ny = free.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, weights = [], [], []
    for di, dj in NEIGHBOURS:
        src_i, dst_i = _span(di, nx)
        src_j, dst_j = _span(dj, ny)
        both = free[src_i, src_j] & free[dst_i, dst_j]
        src = idx[src_i, src_j][both]
        rows.append(src)
        cols.append(src + di * ny + dj)
        move = np.broadcast_to(_move_factor(factor, free.shape, di, dj), free.shape)[src_i, src_j][both]
        weights.append(move * math.hypot(di * cell[0], dj * cell[1]))
    graph = coo_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(nx * ny, nx * ny)
    ).tocsr()
    sources = idx[goal & free]
    if sources.size == 0:
        return np.full((nx, ny), np.inf)
    dist = dijkstra(graph, directed=True, indices=sources, min_only=True)
    return dist.reshape(nx, ny)


def successors(cost: np.ndarray, cell: tuple[float, float], factor: np.ndarray | None = None) -> np.ndarray:
    """Flat index of each cell's shortest-path successor; goal cells and dead ends point to themselves.

    `factor` must be the one `cost` was computed with, so the successor is the neighbour on the path."""
    nx, ny = cost.shape
    padded = np.pad(cost, 1, constant_values=np.inf)
    best = np.full_like(cost, np.inf)
    base = np.arange(nx * ny).reshape(nx, ny)
    succ = base.copy()
    for di, dj in NEIGHBOURS:
        neighbour = padded[1 + di : 1 + di + nx, 1 + dj : 1 + dj + ny] + _move_factor(
            factor, cost.shape, di, dj
        ) * math.hypot(di * cell[0], dj * cell[1])
        better = neighbour < best - 1e-12
        best = np.where(better, neighbour, best)
        succ = np.where(better, base + di * ny + dj, succ)
    # goal cells and cells with no finite way out stay put
    succ = np.where((cost == 0.0) | ~np.isfinite(best), base, succ)
    return succ.reshape(-1)


class Plan:
    """One scene's cost-to-go field, successor map and the escape map for blocked cells."""

    def __init__(self, geom: scen.Obstacles, sim: SimConfig, ecfg: ExpertConfig) -> None:
        self.sim, self.ecfg = sim, ecfg
        self.xs, self.ys = scen.grid_axes(sim, ecfg)
        self.cell = (float(self.xs[1] - self.xs[0]), float(self.ys[1] - self.ys[0]))
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="ij")
        centre_clearance = geom.clearance(gx, gy)
        occ = centre_clearance < sim.drone_radius + ecfg.inflate_margin  # exactly scen.occupancy
        gap = centre_clearance - sim.drone_radius  # frame-to-obstacle gap at each cell centre
        closeness = np.clip(1.0 - gap / ecfg.preferred_gap, 0.0, 1.0) if ecfg.preferred_gap > 0 else 0.0 * gap
        self.factor = 1.0 + ecfg.clearance_weight * closeness**2  # cost per metre of each cell
        goal = np.broadcast_to(self.ys >= sim.goal_y, occ.shape)
        self.cost = cost_to_go(~occ, goal, self.cell, self.factor)
        self.succ = successors(self.cost, self.cell, self.factor)
        reachable = np.isfinite(self.cost)
        # blocked or unreachable cells: go to the nearest reachable cell
        _, (ei, ej) = ndimage.distance_transform_edt(~reachable, sampling=self.cell, return_indices=True)
        escape = (ei * occ.shape[1] + ej).reshape(-1)
        self.succ = np.where(reachable.reshape(-1), self.succ, escape)
        self.reachable = reachable

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        n = self.ecfg.grid
        i = int((x - self.sim.arena_x[0]) / self.cell[0])
        j = int((y - self.ecfg.grid_y[0]) / self.cell[1])
        return min(max(i, 0), n - 1), min(max(j, 0), n - 1)

    def centre(self, flat: int) -> tuple[float, float]:
        i, j = divmod(int(flat), self.ecfg.grid)
        return float(self.xs[i]), float(self.ys[j])

    def direction(self, x: float, y: float, lookahead_cells: int = 10) -> tuple[float, float]:
        """Unit direction from (x, y) toward the point `lookahead_cells` successors down the cost-to-go.

        Aiming a few cells ahead instead of at the next cell smooths the 8-direction zig-zag of grid paths.
        """
        i, j = self.cell_of(x, y)
        flat = i * self.ecfg.grid + j
        for _ in range(lookahead_cells):
            nxt = int(self.succ[flat])
            if nxt == flat:
                break
            flat = nxt
        tx, ty = self.centre(flat)
        if self.cost.reshape(-1)[flat] == 0.0 and (tx, ty) == self.centre(i * self.ecfg.grid + j):
            return 0.0, 1.0  # on the goal line: keep flying toward +y
        dx, dy = tx - x, ty - y
        norm = math.hypot(dx, dy)
        if norm < 1e-6:
            return 0.0, 1.0
        return dx / norm, dy / norm

    def targets(self, x: float, y: float, n: int, spacing: float) -> list[tuple[float, float]]:
        """The next `n` planned positions, `spacing` metres apart along the descent from (x, y)."""
        out = []
        px, py = x, y
        for _ in range(n):
            dx, dy = self.direction(px, py)
            px, py = px + dx * spacing, py + dy * spacing
            out.append((px, py))
        return out

    def cost_at(self, x: float, y: float) -> float:
        i, j = self.cell_of(x, y)
        return float(self.cost[i, j])


@functools.lru_cache(maxsize=128)
def plan_for(
    scene: scen.Scenario,
    sim: SimConfig | None = None,
    ecfg: ExpertConfig | None = None,
    scfg: ScenarioConfig | None = None,
) -> Plan:
    """The scene's plan, computed once per process (about 0.2 s) and cached."""
    sim, ecfg = sim or SimConfig(), ecfg or ExpertConfig()
    return Plan(scene.geometry(scfg, sim), sim, ecfg)
