"""Support polygon: the convex hull of the contact points on the floor, and distances to it.

Sign convention: a positive signed distance is inside the polygon (distance to the nearest
edge), a negative one outside (minus the distance to the polygon). Degenerate supports
are handled as the sets they are: one point (a toe), a segment (two points or collinear
points, e.g. the toe line of both feet), none (flight: ``-inf``).

A frame has at most a few sole points, so the hull is built in plain Python floats
(Andrew's monotone chain): about 10x faster than numpy or Qhull at this size.
"""

from __future__ import annotations

import math

import numpy as np


def convex_hull_2d(points, eps: float = 1e-12) -> list:
    """Vertices of the convex hull of ``(N, 2)`` points, counter-clockwise, as ``[(x, y), ...]``.

    One vertex for coincident points, two (the extremes) for collinear ones, none for none.
    """
    # Points closer than 1 nm are one point: a near-duplicate makes a tiny edge whose cross
    # products fall under eps and pops true hull vertices.
    pts = sorted(set(map(tuple, np.round(np.asarray(points, dtype=np.float64).reshape(-1, 2), 9).tolist())))
    if len(pts) <= 2:
        return pts

    def half(seq):
        chain = []
        for p in seq:
            while len(chain) >= 2:
                (ax, ay), (bx, by) = chain[-2], chain[-1]
                if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) > eps:
                    break
                chain.pop()
            chain.append(p)
        return chain

    lower, upper = half(pts), half(pts[::-1])
    hull = lower[:-1] + upper[:-1]
    return hull if len(hull) >= 2 else [pts[0], pts[-1]]


def _segment_distance(px, py, ax, ay, bx, by) -> float:
    ex, ey = bx - ax, by - ay
    den = ex * ex + ey * ey
    s = 0.0 if den <= 0 else min(1.0, max(0.0, ((px - ax) * ex + (py - ay) * ey) / den))
    return math.hypot(ax + s * ex - px, ay + s * ey - py)


def signed_distance(point, hull) -> float:
    """Signed distance of ``point (2,)`` to the convex polygon ``hull`` (CCW vertices), m."""
    px, py = float(point[0]), float(point[1])
    K = len(hull)
    if K == 0 or not (math.isfinite(px) and math.isfinite(py)):
        return float("-inf")
    if K == 1:
        return -math.hypot(px - hull[0][0], py - hull[0][1])
    if K == 2:
        return -_segment_distance(px, py, *hull[0], *hull[1])
    inside = math.inf
    outside = math.inf
    out = False
    for i in range(K):
        ax, ay = hull[i]
        bx, by = hull[(i + 1) % K]
        ex, ey = bx - ax, by - ay
        d = (ex * (py - ay) - ey * (px - ax)) / math.hypot(ex, ey)  # > 0 left of the edge = inside (CCW)
        if d < 0:
            out = True
        inside = min(inside, d)
        outside = min(outside, _segment_distance(px, py, ax, ay, bx, by))
    return -outside if out else inside


def support_margins(points: np.ndarray, mask: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Signed distance of ``query[t]`` to the hull of the masked points of frame ``t``.

    Args:
        points: ``(T, N, 2)`` candidate support points, m.
        mask: ``(T, N)`` which of them touch.
        query: ``(T, 2)`` points to test (the ZMP), m.

    Returns:
        ``(T,)`` m; ``-inf`` where no point touches or the query is not finite.
    """
    out = np.full(len(query), -np.inf)
    for t in range(len(query)):
        if mask[t].any():
            out[t] = signed_distance(query[t], convex_hull_2d(points[t][mask[t]]))
    return out
