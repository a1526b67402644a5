"""Vectorized 2-D LiDAR ray casting of many robots at once, in closed form per primitive.

Rays of every robot are cast in one batch. Each (robot, primitive) pair within range_max
contributes only the rays inside the angular window the primitive covers as seen from that
robot (an edge: the sweep between its end points; a circle: bearing +- asin(r / d)); those rays
are tested in closed form and folded into the ranges with one np.minimum.at. So the cost grows
with the rays that can hit something, not with rays x primitives.
"""

from __future__ import annotations

import numpy as np


def ray_angles(rays: int) -> np.ndarray:
    """Beam angles relative to the heading: angle_min = 0, angle_increment = 2 pi / rays."""
    return np.arange(rays) * (2 * np.pi / rays)


def cast_rays(
    origins: np.ndarray,
    headings: np.ndarray,
    rays: int,
    range_max: float,
    circles: np.ndarray,
    edges: np.ndarray,
    exclude_circle: np.ndarray | None = None,
) -> np.ndarray:
    """(N, rays) distance to the first hit along each ray, +inf where nothing is within range_max.

    origins (N, 2), headings (N,), circles (C, 3) = cx cy r, edges (M, 4) = x1 y1 x2 y2;
    exclude_circle (N,) is the index of each robot's own body in circles (-1 for none).
    A ray starting inside a circle reads 0.
    """
    origins = np.asarray(origins, float).reshape(-1, 2)
    headings = np.asarray(headings, float).reshape(-1)
    ranges = np.full((len(origins), rays), np.inf)
    flat = ranges.reshape(-1)
    for index, t in (
        _edge_hits(origins, headings, rays, range_max, np.asarray(edges, float).reshape(-1, 4)),
        _circle_hits(origins, headings, rays, range_max, np.asarray(circles, float).reshape(-1, 3), exclude_circle),
    ):
        np.minimum.at(flat, index, t)
    ranges[ranges > range_max] = np.inf
    return ranges


def _window_rays(robot, start, width, rays):
    """Expand each (robot, angular window [start, start + width]) into the ray indices inside it.

    Returns (pair, flat index robot * rays + k, beam angle relative to the heading); one ray of
    margin on each side, since the exact test below rejects the rays that miss.
    """
    inc = 2 * np.pi / rays
    first = np.floor(start / inc).astype(int) - 1
    last = np.ceil((start + width) / inc).astype(int) + 1
    count = np.clip(last - first + 1, 0, rays)
    pair = np.repeat(np.arange(len(robot)), count)
    offset = np.arange(len(pair)) - np.repeat(np.cumsum(count) - count, count)
    k = (first[pair] + offset) % rays
    return pair, robot[pair] * rays + k, k * inc


_NONE = (np.zeros(0, int), np.zeros(0))


def _edge_hits(origins, headings, rays, range_max, edges):
    """Ray o + t d meets segment p + s e where t = (q x e) / (d x e), s = (q x d) / (d x e), q = p - o."""
    if not len(edges):
        return _NONE
    ax = edges[None, :, 0] - origins[:, 0:1]  # (N, M) end points relative to each origin
    ay = edges[None, :, 1] - origins[:, 1:2]
    bx = edges[None, :, 2] - origins[:, 0:1]
    by = edges[None, :, 3] - origins[:, 1:2]
    ex, ey = bx - ax, by - ay
    # distance from the origin to the segment: no ray can hit an edge beyond range_max
    s0 = np.clip(-(ax * ex + ay * ey) / np.maximum(ex * ex + ey * ey, 1e-18), 0.0, 1.0)
    near = np.hypot(ax + s0 * ex, ay + s0 * ey) <= range_max
    robot, edge = np.nonzero(near)
    if not len(robot):
        return _NONE
    ax, ay, ex, ey = ax[robot, edge], ay[robot, edge], ex[robot, edge], ey[robot, edge]
    bearing_a = np.arctan2(ay, ax) - headings[robot]
    sweep = np.arctan2(ax * (ay + ey) - ay * (ax + ex), ax * (ax + ex) + ay * (ay + ey))  # angle a -> b
    start = np.where(sweep >= 0, bearing_a, bearing_a + sweep)
    pair, index, beam = _window_rays(robot, start, np.abs(sweep), rays)
    angle = headings[robot[pair]] + beam
    dx, dy = np.cos(angle), np.sin(angle)
    qx, qy, ex, ey = ax[pair], ay[pair], ex[pair], ey[pair]
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qx * ey - qy * ex) / den
        s = (qx * dy - qy * dx) / den
    hit = (np.abs(den) > 1e-12) & (t >= 0) & (s >= 0) & (s <= 1)
    return index[hit], t[hit]


def _circle_hits(origins, headings, rays, range_max, circles, exclude_circle):
    """Ray o + t d meets circle |x - c| = r at t = b - sqrt(b^2 - c), b = d.(c - o), c = |c - o|^2 - r^2."""
    if not len(circles):
        return _NONE
    cx = circles[None, :, 0] - origins[:, 0:1]  # (N, C) centre relative to the origin
    cy = circles[None, :, 1] - origins[:, 1:2]
    r = np.broadcast_to(circles[None, :, 2], cx.shape)
    d = np.hypot(cx, cy)
    candidate = d - r <= range_max
    if exclude_circle is not None:
        own = np.asarray(exclude_circle)
        rows = np.flatnonzero(own >= 0)
        candidate[rows, own[rows]] = False
    robot, circle = np.nonzero(candidate)
    if not len(robot):
        return _NONE
    cx, cy, r, d = cx[robot, circle], cy[robot, circle], r[robot, circle], d[robot, circle]
    inside = d <= r
    half_width = np.where(inside, np.pi, np.arcsin(np.clip(r / np.maximum(d, 1e-12), 0.0, 1.0)))
    bearing = np.arctan2(cy, cx) - headings[robot]
    pair, index, beam = _window_rays(robot, bearing - half_width, 2 * half_width, rays)
    angle = headings[robot[pair]] + beam
    b = cx[pair] * np.cos(angle) + cy[pair] * np.sin(angle)
    disc = b * b - (d[pair] ** 2 - r[pair] ** 2)
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    inside = inside[pair]
    t = np.where(inside, 0.0, t)
    hit = inside | ((disc >= 0) & (t >= 0))
    return index[hit], t[hit]
