"""Plane polygons of the site (obstacles, ground patches): containment, distance, convexity, triangles.

Vertices are `(x, y)` pairs in the site frame, counter-clockwise and not closed, as
`runtime.spec` delivers them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vertices = Sequence[tuple[float, float]]


def contains(vertices: Vertices, x: float, y: float) -> bool:
    """Whether (x, y) lies inside the polygon (even-odd rule; points on an edge may go either way)."""
    inside = False
    n = len(vertices)
    for i in range(n):
        x0, y0 = vertices[i]
        x1, y1 = vertices[(i + 1) % n]
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside


def distance(vertices: Vertices, x: float, y: float) -> float:
    """Distance from (x, y) to the polygon's boundary (0 on it; also positive inside)."""
    best = math.inf
    n = len(vertices)
    for i in range(n):
        x0, y0 = vertices[i]
        x1, y1 = vertices[(i + 1) % n]
        dx, dy = x1 - x0, y1 - y0
        length2 = dx * dx + dy * dy
        s = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((x - x0) * dx + (y - y0) * dy) / length2))
        best = min(best, math.hypot(x - (x0 + s * dx), y - (y0 + s * dy)))
    return best


def _cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def is_convex(vertices: Vertices) -> bool:
    """Whether a counter-clockwise polygon is convex (collinear vertices allowed)."""
    n = len(vertices)
    return all(_cross(vertices[i], vertices[(i + 1) % n], vertices[(i + 2) % n]) >= 0.0 for i in range(n))


def axis_aligned_box(vertices: Vertices) -> tuple[float, float, float, float] | None:
    """(xmin, xmax, ymin, ymax) when the polygon is an axis-aligned rectangle, else None."""
    if len(vertices) != 4:
        return None
    xs = sorted({x for x, _ in vertices})
    ys = sorted({y for _, y in vertices})
    if len(xs) != 2 or len(ys) != 2:
        return None
    corners = {(x, y) for x in xs for y in ys}
    if set(vertices) != corners:
        return None
    return xs[0], xs[1], ys[0], ys[1]


def triangulate(vertices: Vertices) -> list[tuple[tuple[float, float], ...]]:
    """Ear clipping of a simple counter-clockwise polygon into counter-clockwise triangles."""
    remaining = list(vertices)
    triangles: list[tuple[tuple[float, float], ...]] = []
    while len(remaining) > 3:
        n = len(remaining)
        for i in range(n):
            a, b, c = remaining[i - 1], remaining[i], remaining[(i + 1) % n]
            if _cross(a, b, c) <= 0.0:
                continue  # reflex or degenerate corner: not an ear
            others = (p for p in remaining if p not in (a, b, c))
            if any(contains((a, b, c), px, py) for px, py in others):
                continue
            triangles.append((a, b, c))
            del remaining[i]
            break
        else:
            msg = f"polygon {list(vertices)} cannot be triangulated (is it simple?)"
            raise ValueError(msg)
    triangles.append(tuple(remaining))
    return triangles
