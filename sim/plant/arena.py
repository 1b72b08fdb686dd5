"""The arena of the plant: walls and obstacles as static pymunk shapes, and the floor's friction map.

World frame, metres. `size_m = (w, h)` puts walls around the rectangle [-w/2, w/2] x [-h/2, h/2]
centred on the origin (their inner faces are its edges; None: open floor). Obstacles are static
convex polygons or circles. Friction patches are polygons (any simple polygon) with their own
mu; where patches overlap the last one listed wins; outside every patch the floor has the
plant's friction_mu.
"""

from __future__ import annotations

from dataclasses import dataclass

import pymunk

__all__ = ["WALL_RADIUS_M", "build_arena", "FrictionMap", "point_in_polygon"]

WALL_RADIUS_M = 0.02
CONTACT_FRICTION = 0.4      # chassis against walls / obstacles (pymunk shape friction)
CONTACT_ELASTICITY = 0.0    # bumps are inelastic: no energy comes back from a wall


def build_arena(space: pymunk.Space, arena) -> list[pymunk.Shape]:
    """Add walls and obstacles of a firmware.config.ArenaConfig to `space`; returns the shapes."""
    body = space.static_body
    shapes: list[pymunk.Shape] = []
    if arena.size_m is not None:
        # segment centre lines one radius outside, so the inner faces are the arena's edges
        hx = arena.size_m[0] / 2.0 + WALL_RADIUS_M
        hy = arena.size_m[1] / 2.0 + WALL_RADIUS_M
        corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
        for a, b in zip(corners, corners[1:] + corners[:1]):
            shapes.append(pymunk.Segment(body, a, b, WALL_RADIUS_M))
    for ob in arena.obstacles:
        if ob.polygon_m is not None:
            shapes.append(pymunk.Poly(body, [tuple(p) for p in ob.polygon_m]))
        else:
            shapes.append(pymunk.Circle(body, ob.circle.radius_m, tuple(ob.circle.center_m)))
    for s in shapes:
        s.friction = CONTACT_FRICTION
        s.elasticity = CONTACT_ELASTICITY
    if shapes:
        space.add(*shapes)
    return shapes


def point_in_polygon(x: float, y: float, poly) -> bool:
    """Even-odd ray casting; points exactly on an edge may fall either way."""
    inside = False
    n = len(poly)
    x1, y1 = poly[n - 1]
    for i in range(n):
        x2, y2 = poly[i]
        if (y1 > y) != (y2 > y):
            if x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
        x1, y1 = x2, y2
    return inside


@dataclass(frozen=True)
class _Patch:
    poly: tuple[tuple[float, float], ...]
    mu: float
    xmin: float
    xmax: float
    ymin: float
    ymax: float


class FrictionMap:
    """Floor friction mu at a world point: the default, or that of the last patch containing it."""

    def __init__(self, default_mu: float, patches=()):
        self.default_mu = float(default_mu)
        ps = []
        for p in patches:
            poly = tuple((float(a), float(b)) for a, b in p.polygon_m)
            xs = [a for a, _ in poly]
            ys = [b for _, b in poly]
            ps.append(_Patch(poly, float(p.friction_mu), min(xs), max(xs), min(ys), max(ys)))
        self.patches: tuple[_Patch, ...] = tuple(reversed(ps))  # last listed is checked first

    def __bool__(self) -> bool:
        return bool(self.patches)

    def mu_at(self, x: float, y: float) -> float:
        for p in self.patches:
            if p.xmin <= x <= p.xmax and p.ymin <= y <= p.ymax and point_in_polygon(x, y, p.poly):
                return p.mu
        return self.default_mu
