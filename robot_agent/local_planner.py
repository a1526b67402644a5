"""Subgoals from the robot's own sensing: a rolling occupancy grid, Dijkstra, line of sight.

The NMPC is a local method: its only pull toward the goal is the cost, so a wall across the
straight line (a doorway's wall, a cup, an obstacle in a random field) is a local minimum. This
planner gives it a subgoal on the way to the goal instead, from nothing but this robot's scans and
odometry (no map, no communication):

    scan, pose -> OccupancyGrid.integrate (rolling window in the odometry frame, evidence per cell
               with decay) -> cost grid (lethal near occupied cells, a soft cost farther out)
               -> Dijkstra from the robot to the goal (or, goal outside the window, to the border
                  cell that minimizes path + straight distance to the goal: unknown is free)
               -> subgoal: the farthest point of the path within `planner_lookahead` in line of sight

Decisions a reader would otherwise question:
- Evidence, not hit counts: +1 per hit, -planner_miss per ray passing through a cell (the last
  cells before the hit are not cleared, so grazing rays do not erase walls), clamped, decaying
  toward 0 with time constant planner_memory_s. A cell is occupied above planner_occupied, which
  takes a few consecutive updates: another robot moving at 0.22 m/s does not stay in a cell long
  enough to become a wall, and the rays that pass through its old cells clear them. A robot that
  stands still (parked at its goal, waiting) becomes an obstacle after about a second, as it should.
- When the straight line to the goal is free in the grid, the subgoal is the goal itself: the
  behaviour in open scenes is unchanged, and robot-robot encounters are left to the right-hand
  rule of the controller (robots moving toward each other are not confirmed in the grid).
- Hysteresis: the previous path is kept while it stays free and costs at most
  (1 + planner_hysteresis) times the new best plus 0.3 m, so the subgoal does not flip between
  the two sides of an obstacle.
- No path (the robot boxed in): no subgoal, the controller heads for the goal as without planner.
- A goal or pose of any finite size costs what a near one does: lines are sampled only inside the
  window (line_free), cell indices are clipped, and a goal beyond the window is reached through
  the border search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from robot_agent.observation import Pose, Scan

PlannerKind = Literal["grid", "none"]
MAX_WINDOW_CELLS = 1000  # a side: 1e6 cells; the default is 80 (8 m at 0.1 m)
_SQRT2 = math.sqrt(2.0)
_NEIGHBOURS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, _SQRT2), (1, -1, _SQRT2))  # each undirected edge once


@dataclass(frozen=True)
class LocalPlannerSettings:
    """The local planner of robot_agent.local_planner (subgoals for the NMPC from the robot's own scans)."""

    planner: PlannerKind = "grid"
    """Subgoals from an occupancy grid, or none (the paper's).
    "grid": an occupancy grid of the robot's own scans, searched by Dijkstra; "none": straight for the goal."""
    planner_period: int = 4
    """Control steps between two planner updates.
    An update integrates the grid and searches it."""
    planner_window: float = 8.0
    """Side of the square rolling window, m.
    The window is centred near the robot."""
    planner_resolution: float = 0.1
    """Grid cell size, m."""
    planner_memory_s: float = 30.0
    """Decay time of an unseen cell's evidence, s.
    Toward unknown."""
    planner_miss: float = 0.7
    """Evidence a ray removes from a cell it passes.
    A hit adds 1."""
    planner_occupied: float = 2.5
    """Evidence above which a cell is an obstacle.
    It takes a few consecutive hits, so a robot passing by does not become a wall."""
    planner_lethal: float = 0.2
    """Distance to an obstacle of an untraversable cell, m.
    A cell closer than this to an occupied cell is not traversable (robot radius + margin)."""
    planner_soft: float = 0.6
    """Distance where the soft cost reaches 0, m.
    Beyond planner_lethal; it keeps paths centred."""
    planner_soft_weight: float = 3.0
    """Soft cost per metre at the lethal distance.
    It decays linearly to 0 at planner_soft."""
    planner_sight: float = 0.35
    """Clearance of the line of sight to a subgoal, m.
    From occupied cell centres.
    delta plus the barrier's approach margin and half a cell's diagonal; with less, a robot aimed
    past a door's edge stalled at that edge."""
    planner_lookahead: float = 2.0
    """Farthest distance along the path to the subgoal, m."""
    planner_right_bias: float = 0.25
    """Cost per metre of path left of the robot-goal line.
    Full 0.5 m left of it; 0: off.
    Of two about equal ways round an obstacle the search takes the right one, as the controller's
    right-hand rule does, so two robots meeting head-on both plan to pass on their right."""
    planner_hysteresis: float = 0.15
    """Cost margin by which a new path must beat the kept one.
    Relative, plus 0.3 m."""
    planner_after_command: bool = False
    """Plan after the command: less latency (opt-in).
    On a new scan; false updates it before the solve.
    As learning is: its search is then off the control latency, and a step steers by the subgoal
    planned on the scan before (a tick later in the ideal world)."""

    def __post_init__(self) -> None:
        if self.planner not in ("grid", "none"):
            raise ValueError(f"planner must be 'grid' or 'none', got {self.planner!r}")
        if self.planner_period < 1 or not (
            self.planner_resolution > 0 and self.planner_window >= 10 * self.planner_resolution
        ):
            raise ValueError("planner_period >= 1, planner_resolution > 0, planner_window >= 10 cells")
        if self.planner_window > MAX_WINDOW_CELLS * self.planner_resolution:
            raise ValueError(f"planner_window is at most {MAX_WINDOW_CELLS} cells of planner_resolution a side")
        if not (self.planner_memory_s > 0 and self.planner_miss >= 0 and self.planner_occupied > 0):
            raise ValueError("planner_memory_s > 0, planner_miss >= 0, planner_occupied > 0")
        if self.planner_right_bias < 0:
            raise ValueError("planner_right_bias must be >= 0")
        if not (
            0 <= self.planner_lethal <= self.planner_soft and self.planner_sight >= 0 and self.planner_lookahead > 0
        ):
            raise ValueError("0 <= planner_lethal <= planner_soft, planner_sight >= 0, planner_lookahead > 0")


class OccupancyGrid:
    """A square rolling window of evidence in the odometry frame; cell (i, j) is x index i, y index j."""

    EVIDENCE_MIN, EVIDENCE_MAX = -2.0, 6.0

    def __init__(self, settings: LocalPlannerSettings = LocalPlannerSettings()):
        self.s = settings
        self.res = settings.planner_resolution
        self.n = int(round(settings.planner_window / self.res))
        self.evidence = np.zeros((self.n, self.n), dtype=np.float32)
        self.seen = np.zeros((self.n, self.n), dtype=bool)
        self.origin_index = np.zeros(2, dtype=np.int64)  # global cell index of local cell (0, 0)
        self.stamp: float | None = None

    # -- geometry --------------------------------------------------------------------------------
    @property
    def origin(self) -> np.ndarray:
        """Odometry-frame coordinates of the lower-left corner of cell (0, 0)."""
        return self.origin_index * self.res

    def cell_of(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) points -> (N, 2) local cell indices (possibly outside 0..n-1)."""
        return _cell_index(np.asarray(points, dtype=np.float64), self.res) - self.origin_index

    def centre_of(self, cells: np.ndarray) -> np.ndarray:
        return (np.asarray(cells, dtype=np.float64) + self.origin_index + 0.5) * self.res

    def inside(self, cells: np.ndarray) -> np.ndarray:
        return ((cells >= 0) & (cells < self.n)).all(axis=-1)  # the method: no np.all wrapper per call

    def recentre(self, x: float, y: float) -> None:
        """Shift the window (whole cells, forgetting what falls out) so (x, y) is near its centre."""
        want = _cell_index(np.array([x, y], dtype=np.float64), self.res) - self.n // 2
        shift = want - self.origin_index
        if self.stamp is not None and np.all(np.abs(shift) <= self.n // 8):
            return
        if self.stamp is None or np.any(np.abs(shift) >= self.n):
            self.evidence[:] = 0.0
            self.seen[:] = False
        else:
            self.evidence = _shifted(self.evidence, shift, 0.0)
            self.seen = _shifted(self.seen, shift, False)
        self.origin_index = want

    # -- marking ---------------------------------------------------------------------------------
    def integrate(self, scan: Scan, pose: Pose) -> None:
        """Decay, then clear the cells the rays pass through and add a hit at each return."""
        if self.stamp is None:
            self.recentre(pose.x, pose.y)
        elif scan.stamp > self.stamp:
            self.evidence *= math.exp(-(scan.stamp - self.stamp) / self.s.planner_memory_s)
        self.recentre(pose.x, pose.y)
        self.stamp = scan.stamp if self.stamp is None else max(self.stamp, scan.stamp)
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        angles = scan.angles + pose.theta
        valid = ~np.isnan(ranges) & (ranges >= scan.range_min)  # -inf (too close) and NaN say nothing
        hit = valid & np.isfinite(ranges) & (ranges <= scan.range_max)
        reach = np.where(hit, ranges, scan.range_max)[valid]
        directions = np.stack([np.cos(angles[valid]), np.sin(angles[valid])], axis=1)
        origin = np.array([pose.x, pose.y])
        # Free space: points every half cell along each ray, stopping 1.5 cells short of its return.
        step = 0.5 * self.res
        free_end = np.where(hit[valid], reach - 1.5 * self.res, np.minimum(reach, 0.75 * self.s.planner_window))
        d = np.arange(step, max(float(free_end.max(initial=0.0)), step) + step, step)
        mask = d[None, :] <= free_end[:, None]
        # x and y each as one outer product (an (R, D, 2) broadcast and its mask took 5x as long)
        free = self._mask_of_xy(
            origin[0] + np.multiply.outer(directions[:, 0], d)[mask],
            origin[1] + np.multiply.outer(directions[:, 1], d)[mask],
        )
        hits = self._mask_of(origin + directions[hit[valid]] * reach[hit[valid], None])
        evidence = self.evidence.reshape(-1)  # views: the updates land in the grid
        seen = self.seen.reshape(-1)
        evidence[free & ~hits] -= self.s.planner_miss  # a cell with a return in this scan is not cleared by it
        evidence[hits] += 1.0
        seen[free | hits] = True
        np.clip(self.evidence, self.EVIDENCE_MIN, self.EVIDENCE_MAX, out=self.evidence)

    def _mask_of(self, points: np.ndarray) -> np.ndarray:
        """Flat boolean mask of the window's cells that contain at least one of the points (N, 2)."""
        return self._mask_of_xy(points[:, 0], points[:, 1])

    def _mask_of_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """_mask_of for the points' x and y apart: the same cells (cell_of's arithmetic per axis)."""
        i = _cell_index(x, self.res) - self.origin_index[0]
        j = _cell_index(y, self.res) - self.origin_index[1]
        inside = (i >= 0) & (i < self.n) & (j >= 0) & (j < self.n)
        mask = np.zeros(self.n * self.n, dtype=bool)
        mask[i[inside] * self.n + j[inside]] = True
        return mask

    def occupied(self) -> np.ndarray:
        return self.evidence > self.s.planner_occupied

    def evidence_at(self, points: np.ndarray) -> np.ndarray:
        """Per point (N, 2): the evidence of its cell, 0 (unknown) outside the window."""
        cells = self.cell_of(points)
        inside = self.inside(cells)
        i, j = np.clip(cells[:, 0], 0, self.n - 1), np.clip(cells[:, 1], 0, self.n - 1)
        return np.where(inside, self.evidence[i, j], 0.0)

    def clearance(self) -> np.ndarray:
        """Distance, m, from each cell centre to the nearest occupied cell centre (inf if none)."""
        occupied = self.occupied()
        if not occupied.any():
            return np.full((self.n, self.n), np.inf)
        return ndimage.distance_transform_edt(~occupied) * self.res


_CELL_LIMIT = 2.0**60  # cell indices are clipped here: a pose of 1e30 m must not overflow int64


def _cell_index(points: np.ndarray, res: float) -> np.ndarray:
    """Global cell indices of points (any finite coordinates), clipped to +-_CELL_LIMIT."""
    with np.errstate(over="ignore"):  # +-inf is clipped
        return np.clip(np.floor(points / res), -_CELL_LIMIT, _CELL_LIMIT).astype(np.int64)


def _shifted(array: np.ndarray, shift: np.ndarray, fill) -> np.ndarray:
    """array re-indexed so new[i, j] = old[i + shift0, j + shift1], fill where that is outside."""
    out = np.full_like(array, fill)
    n0, n1 = array.shape
    s0, s1 = int(shift[0]), int(shift[1])
    src0, dst0 = (slice(s0, n0), slice(0, n0 - s0)) if s0 >= 0 else (slice(0, n0 + s0), slice(-s0, n0))
    src1, dst1 = (slice(s1, n1), slice(0, n1 - s1)) if s1 >= 0 else (slice(0, n1 + s1), slice(-s1, n1))
    out[dst0, dst1] = array[src0, src1]
    return out


@dataclass(frozen=True)
class Plan:
    """One planner answer: where the NMPC should head, and the path behind it (odometry frame)."""

    subgoal: np.ndarray | None  # (2,), None = no path: head for the goal
    path: np.ndarray  # (N, 2) robot -> goal (or window border), empty without a path
    direct: bool  # the straight line to the goal is free: subgoal is the goal


def search(
    cost: np.ndarray, start: tuple[int, int], targets: np.ndarray, target_extra: np.ndarray, res: float
) -> tuple[np.ndarray, float] | None:
    """Dijkstra on an 8-connected grid: cheapest path from start to any target cell, counting each
    target's extra cost (m). cost[i, j] = multiplier per metre (inf = not traversable).

    Returns (path cells (N, 2) start first, total cost in m), or None if no target is reachable.
    """
    n0, n1 = cost.shape
    sources, targets_of, lengths, indptr = _edges(n0, n1)
    flat_cost = np.asarray(cost, dtype=np.float64).ravel()
    # Every edge of the grid, untraversable ones at inf weight: Dijkstra never relaxes through
    # those, so the distances and predecessors are those of the graph without them, and the
    # graph's layout (indptr) is the same at every call (docs/decisions.md, "The planner's tick").
    weights = flat_cost[sources]
    weights += flat_cost[targets_of]
    weights *= 0.5
    weights *= lengths
    weights *= res
    np.maximum(weights, 1e-9, out=weights)
    graph = csr_matrix((weights, targets_of, indptr), shape=(n0 * n1, n0 * n1), copy=False)
    source = start[0] * n1 + start[1]
    distances, predecessors = dijkstra(graph, directed=True, indices=source, return_predecessors=True)
    flat = targets[:, 0] * n1 + targets[:, 1]
    totals = distances[flat] + target_extra
    if not len(totals) or not np.isfinite(totals).any():
        return None
    best = int(np.argmin(totals))
    node = int(flat[best])
    path = [node]
    while node != source:
        node = int(predecessors[node])
        if node < 0:
            return None
        path.append(node)
    path.reverse()
    cells = np.column_stack(np.unravel_index(np.array(path), (n0, n1)))
    return cells, float(totals[best])


@lru_cache(maxsize=4)
def _edges(n0: int, n1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every directed edge of the 8-connected n0 x n1 grid, (sources, targets, lengths in cells,
    and the CSR row pointer of that layout), by source then target: both directions of each
    _NEIGHBOURS edge, so a directed search needs no transpose, which scipy's undirected one built
    at every call (the search took 1.9 ms, then 1.4; the same paths and totals, bit for bit:
    tests/test_local_planner.py, and 876 searches of the bench sequences; docs/decisions.md,
    "The planner's tick")."""
    index = np.arange(n0 * n1).reshape(n0, n1)
    sources, targets, lengths = [], [], []
    for di, dj, length in _NEIGHBOURS:
        a = index[max(0, -di) : n0 - max(0, di), max(0, -dj) : n1 - max(0, dj)].ravel()
        b = index[max(0, di) : n0 + min(0, di), max(0, dj) : n1 + min(0, dj)].ravel()
        sources += [a, b]
        targets += [b, a]
        lengths += [np.full(a.size, length)] * 2
    sources, targets, lengths = (np.concatenate(x) for x in (sources, targets, lengths))
    order = np.lexsort((targets, sources))
    sources, targets, lengths = sources[order], targets[order], lengths[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(sources, minlength=n0 * n1))])
    edges = sources, targets, lengths, indptr
    for array in edges:
        array.flags.writeable = False  # shared by every search on this grid size
    return edges


@lru_cache(maxsize=4)
def _border_cells(n: int) -> np.ndarray:
    """The cells on the border of an n x n window, each once, sorted (read-only: shared)."""
    edge = np.arange(n)
    cells = np.unique(
        np.vstack(
            [
                np.column_stack([edge, np.zeros(n, int)]),
                np.column_stack([edge, np.full(n, n - 1)]),
                np.column_stack([np.zeros(n, int), edge]),
                np.column_stack([np.full(n, n - 1), edge]),
            ]
        ),
        axis=0,
    )
    cells.flags.writeable = False
    return cells


class LocalPlanner:
    """The grid, the search and the subgoal with hysteresis; `step(scan, pose, goal) -> Plan`."""

    def __init__(self, settings: LocalPlannerSettings = LocalPlannerSettings()):
        self.s = settings
        self.grid = OccupancyGrid(settings)
        _edges(self.grid.n, self.grid.n)  # the search's graph layout, built now rather than in a control tick
        self._path: np.ndarray | None = None  # kept path, odometry frame
        self._goal: np.ndarray | None = None
        self._count = 0
        self.last: Plan = Plan(None, np.zeros((0, 2)), True)
        self.clear: np.ndarray | None = None  # clearance of the last update, m

    def reset(self) -> None:
        self._path = None
        self._count = 0

    def step(self, scan: Scan, pose: Pose, goal: tuple[float, ...]) -> Plan:
        """Every planner_period calls: integrate the scan and plan; in between: the last answer."""
        goal_xy = np.array(goal[:2], dtype=np.float64)
        if self._goal is None or not np.allclose(goal_xy, self._goal):
            self._goal = goal_xy
            self._path = None
            self._count = 0
        if self._count % self.s.planner_period == 0:
            self.grid.integrate(scan, pose)
            self.last = self.plan(np.array([pose.x, pose.y]), goal_xy)
        self._count += 1
        return self.last

    # -- planning on the current grid ----------------------------------------------------------
    def plan(self, robot: np.ndarray, goal: np.ndarray) -> Plan:
        s, grid = self.s, self.grid
        self.clear = clearance = grid.clearance()
        if self.line_free(robot, goal, clearance):
            self._path = None
            return Plan(goal.copy(), np.array([robot, goal]), True)
        cost = self._cost(clearance)
        if s.planner_right_bias > 0:  # the right-hand rule in the search: passing on the left costs more
            direction = (goal - robot) / max(float(np.hypot(*(goal - robot))), 1e-9)
            x, y = self._centre_coordinates()
            offset = direction[0] * (y[None, :] - robot[1]) - direction[1] * (x[:, None] - robot[0])
            cost += s.planner_right_bias * np.clip(offset / 0.5, 0.0, 1.0)
        start = tuple(int(c) for c in grid.cell_of(robot[None])[0])
        if not grid.inside(np.array(start)):
            return Plan(None, np.zeros((0, 2)), False)
        # Leaving a lethal cell is allowed (the robot may be nearer a wall than planner_lethal).
        cost[start] = max(1.0, float(np.nan_to_num(cost[start], posinf=1.0)))
        targets, extra = self._targets(goal, cost)
        found = search(cost, start, targets, extra, grid.res) if len(targets) else None
        if found is None:
            self._path = None
            return Plan(None, np.zeros((0, 2)), False)
        cells, total = found
        new_path = np.vstack(
            [robot, grid.centre_of(cells[1:]), goal if _goal_in(grid, goal) else grid.centre_of(cells[-1:])]
        )
        path = new_path
        kept = self._kept_path(robot, goal, cost, clearance)
        if kept is not None and kept[1] <= total * (1 + s.planner_hysteresis) + 0.3:
            path = kept[0]
        self._path = path
        return Plan(self._subgoal(robot, path, clearance), path, False)

    def _centre_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """Odometry-frame x of the window's cell centres by i, and y by j (centre_of per axis)."""
        cells = np.arange(self.grid.n, dtype=np.float64)
        origin = self.grid.origin_index
        return (cells + origin[0] + 0.5) * self.grid.res, (cells + origin[1] + 0.5) * self.grid.res

    def _cost(self, clearance: np.ndarray) -> np.ndarray:
        s = self.s
        soft = np.clip((s.planner_soft - clearance) / max(s.planner_soft - s.planner_lethal, 1e-9), 0.0, 1.0)
        cost = 1.0 + s.planner_soft_weight * soft
        cost[~self.grid.seen] += 0.2  # unknown: free, slightly dearer than seen free space
        cost[clearance < s.planner_lethal] = np.inf
        return cost

    def _targets(self, goal: np.ndarray, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cells where a path may end and the extra cost from there to the goal (straight, m)."""
        grid = self.grid
        n = grid.n
        if _goal_in(grid, goal):
            cell = grid.cell_of(goal[None])[0]
            r = int(math.ceil(0.3 / grid.res))
            ii, jj = np.meshgrid(
                np.arange(cell[0] - r, cell[0] + r + 1), np.arange(cell[1] - r, cell[1] + r + 1), indexing="ij"
            )
            cells = np.column_stack([ii.ravel(), jj.ravel()])
        else:
            cells = _border_cells(n)
        cells = cells[grid.inside(cells)]
        cells = cells[np.isfinite(cost[cells[:, 0], cells[:, 1]])]
        extra = np.hypot(*(grid.centre_of(cells) - goal).T) if len(cells) else np.zeros(0)
        return cells, extra

    def _kept_path(self, robot, goal, cost, clearance) -> tuple[np.ndarray, float] | None:
        """The previous path from the point nearest the robot on, and its cost now; None if blocked."""
        path = self._path
        if path is None or len(path) < 2 or not self._ends_at_target(path[-1], goal):
            return None
        nearest = int(np.argmin(np.hypot(*(path - robot).T)))
        if math.dist(path[nearest], robot) > 0.5:
            return None
        rest = np.vstack([robot, path[nearest + 1 :]]) if nearest + 1 < len(path) else np.array([robot, path[-1]])
        cells = self.grid.cell_of(rest[1:])
        inside = self.grid.inside(cells)
        multipliers = np.where(
            inside, cost[np.clip(cells[:, 0], 0, self.grid.n - 1), np.clip(cells[:, 1], 0, self.grid.n - 1)], 1.0
        )
        if not np.all(np.isfinite(multipliers)):
            return None
        if not self.line_free(robot, rest[1], clearance, self.s.planner_lethal):
            return None
        lengths = np.hypot(*np.diff(rest, axis=0).T)
        total = float(np.sum(lengths * multipliers)) + math.dist(rest[-1], goal)
        return rest, total

    def _ends_at_target(self, end: np.ndarray, goal: np.ndarray) -> bool:
        """Whether a path's end is still where a search may end: the goal (inside the window), or a
        border cell (goal outside). The window moves with the robot, and a kept path whose end had
        become an inside cell was priced as if straight on from there were free: one robot stood
        on that end for 40 s (robust random_field_dense/001 under tb3_burger)."""
        if _goal_in(self.grid, goal):
            return math.dist(end, goal) < 1e-9
        cell = self.grid.cell_of(end[None])[0]
        return bool(self.grid.inside(cell) and (min(cell) == 0 or max(cell) == self.grid.n - 1))

    def _subgoal(self, robot: np.ndarray, path: np.ndarray, clearance: np.ndarray) -> np.ndarray:
        """The farthest path point within planner_lookahead (along the path) in line of sight with
        planner_sight to spare; if that is not 0.5 m along, the farthest with planner_lethal."""
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        candidates = np.nonzero(along <= self.s.planner_lookahead)[0][1:][::-1]
        best = min(1, len(path) - 1)
        for keep in (self.s.planner_sight, self.s.planner_lethal):
            visible = next((int(k) for k in candidates if self.line_free(robot, path[k], clearance, keep)), None)
            if visible is not None and (along[visible] >= 0.5 or keep == self.s.planner_lethal):
                best = max(best, visible)
                break
        return path[best].copy()

    def line_free(self, a: np.ndarray, b: np.ndarray, clearance: np.ndarray, keep: float | None = None) -> bool:
        """Whether the segment a-b keeps `keep` (default planner_sight) from every occupied cell
        inside the window (outside it nothing is known: free). Within that distance of a the robot
        itself may be nearer a wall than that, so there the segment need only keep planner_lethal,
        or a's own clearance (less half a cell's diagonal) where that is less: it may leave a wall
        but not close on one past planner_lethal. a's own clearance alone refused safe lines
        0.3 m from a block's corner (standard corridor4/000 with "lm"). Skipping
        those cells let a robot 0.32 m from a door post's end see a line of sight 0.14 m past it
        (the planner_lethal pass of _subgoal), aim into the post's barrier and stand there for 21 s
        (robust doorway/000/p0 with optimizer "lm"; tests/data/doorway_post_grid.npz)."""
        keep = self.s.planner_sight if keep is None else keep
        res, n, origin = self.grid.res, self.grid.n, self.grid.origin_index
        # a and b as floats: the same arithmetic as on arrays, without numpy's per-call cost
        ax, ay = float(a[0]), float(a[1])
        bx, by = _within(ax, ay, float(b[0]), float(b[1]), _FAR)
        count = max(2, int(math.ceil(math.dist((ax, ay), (bx, by)) / (0.5 * res))) + 1)
        # The samples a + k / (count - 1) * (b - a) that fall in the window, and only those: a goal
        # 1e6 m away must not make 2e7 points (outside the window nothing is known: free).
        lo = (float(origin[0]) * res, float(origin[1]) * res)
        span = _clip_to_box(ax, ay, bx, by, lo, (lo[0] + n * res, lo[1] + n * res))
        if span is None:
            return True
        k = np.arange(math.floor(span[0] * (count - 1)), math.ceil(span[1] * (count - 1)) + 1)
        a_xy = np.array([ax, ay])
        points = a_xy + (k * (1.0 / (count - 1)))[:, None] * (np.array([bx, by]) - a_xy)
        floor = np.where(
            np.hypot(*(points - a_xy).T) > keep,
            keep,
            min(keep, self.s.planner_lethal, self._clearance_at(ax, ay, clearance) - _HALF_CELL * res),
        )
        cells = self.grid.cell_of(points)
        inside = self.grid.inside(cells)
        cells, floor = cells[inside], floor[inside]
        return bool((clearance[cells[:, 0], cells[:, 1]] >= floor).all()) if len(cells) else True

    def _clearance_at(self, x: float, y: float, clearance: np.ndarray) -> float:
        """The grid's clearance at a point; inf outside the window (nothing known there)."""
        i = _cell_index_of(x, self.grid.res) - int(self.grid.origin_index[0])
        j = _cell_index_of(y, self.grid.res) - int(self.grid.origin_index[1])
        n = self.grid.n
        return float(clearance[i, j]) if 0 <= i < n and 0 <= j < n else math.inf


_HALF_CELL = 0.5 * math.sqrt(2.0)  # cells: half a cell's diagonal, the grid clearance's resolution
_FAR = 1e6  # m: a line's far end beyond this is brought in along the line (its cells in the window are the same)


def _cell_index_of(coordinate: float, res: float) -> int:
    """_cell_index of one coordinate, a finite float: floor(coordinate / res), clipped the same."""
    return math.floor(min(max(coordinate / res, -_CELL_LIMIT), _CELL_LIMIT))


def _within(ax: float, ay: float, bx: float, by: float, far: float) -> tuple[float, float]:
    """b, or the point `far` from a toward b if b is farther (no overflow for any finite a, b)."""
    hx, hy = bx / 2 - ax / 2, by / 2 - ay / 2  # (b - a) / 2 cannot overflow
    scale = max(abs(hx), abs(hy))
    if 2 * scale <= far:
        return bx, by
    dx, dy = hx / scale, hy / scale
    norm = float(np.hypot(dx, dy))
    return ax + dx / norm * far, ay + dy / norm * far


def _clip_to_box(
    ax: float, ay: float, bx: float, by: float, lo: tuple[float, float], hi: tuple[float, float]
) -> tuple[float, float] | None:
    """Parameters t0 <= t1 in [0, 1] of the part of segment a-b inside the box lo..hi (Liang-Barsky),
    widened by about 1 m so rounding never drops a border sample; None if the segment misses the box.
    Python floats: a division's overflow is +-inf, a valid bound here."""
    a, d = (ax, ay), (bx - ax, by - ay)
    t0, t1 = 0.0, 1.0
    for k in range(2):
        if d[k] == 0.0:
            if not lo[k] <= a[k] <= hi[k]:
                return None
            continue
        u0, u1 = sorted(((lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]))
        t0, t1 = max(t0, u0), min(t1, u1)
        if t0 > t1:
            return None
    margin = 1.0 / max(float(np.hypot(d[0], d[1])), 1e-12)  # about 1 m of slack along the segment
    return max(0.0, t0 - margin), min(1.0, t1 + margin)


def _goal_in(grid: OccupancyGrid, goal: np.ndarray) -> bool:
    return bool(grid.inside(grid.cell_of(goal[None]))[0])
