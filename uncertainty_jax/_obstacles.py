"""Obstacles in the global plane, and the geometry that both the analytic risk and the
Monte Carlo counting use.

Each obstacle is reduced to **edges** (directed segments ``a → a + L·u`` with unit
normal ``n``) and a **region** (an intersection of half-planes ``nₖ·p <= cₖ``):

- a :class:`Polygon` has its edges with outward normals, and the polygon as its region;
  a path touches it when it starts inside or crosses an edge inwards;
- a :class:`Segment` is one edge that can be crossed from either side; its region, for
  the per-time estimators, is the half-strip behind it as seen from the reference
  (see :mod:`._risk`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks


def _points(x, name, count):
    arr = _checks.as_float_array(x, name, (count, 2) if count else (None, 2))
    _checks.check_finite(arr, name)
    return arr


@functools.partial(_checks.register_validated_pytree, fields=["start", "end"])
@dataclasses.dataclass(frozen=True)
class Segment:
    """A wall: the closed segment from ``start`` to ``end`` (each (2,), global X, Y in
    metres). The vehicle is a point in configuration space, as in the paper; touching the
    segment from either side is a collision. A pytree (differentiable in its ends)."""

    start: jax.Array
    end: jax.Array

    def __post_init__(self):
        if not all(_checks.is_arraylike(v) for v in (self.start, self.end)):
            return
        start = _checks.as_float_array(self.start, "start", (2,))
        end = _checks.as_float_array(self.end, "end", (2,))
        _checks.check_finite(start, "start")
        _checks.check_finite(end, "end")
        if _checks.is_concrete(start, end):
            length = float(np.hypot(*(np.asarray(end, float) - np.asarray(start, float))))
            scale = max(float(np.abs(np.asarray(start)).max()),
                        float(np.abs(np.asarray(end)).max()), 1.0)
            if length <= 1e3 * float(jnp.finfo(start.dtype).eps) * scale:
                raise ValueError(f"a Segment needs distinct ends; start {np.asarray(start)} "
                                 f"and end {np.asarray(end)} have length {length:.3g}")
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "end", end)


@functools.partial(_checks.register_validated_pytree, fields=["vertices"])
@dataclasses.dataclass(frozen=True)
class Polygon:
    """A convex polygon, ``vertices`` (V, 2) with V >= 3, global X, Y in metres.

    Either orientation is accepted: a clockwise list is reversed to counter-clockwise at
    construction. Collinear consecutive vertices are allowed; a polygon that is not convex,
    or has (near-)zero area, is refused. The region is closed: touching the boundary is a
    collision. A pytree (differentiable in its vertices).
    """

    vertices: jax.Array

    def __post_init__(self):
        if not _checks.is_arraylike(self.vertices):
            return
        v = _points(self.vertices, "vertices", None)
        if v.shape[0] < 3:
            raise ValueError(f"a Polygon needs at least 3 vertices, got {v.shape[0]}")
        if _checks.is_concrete(v):
            p = np.asarray(v, np.float64)
            edge = np.roll(p, -1, axis=0) - p
            cross = edge[:, 0] * np.roll(edge, -1, axis=0)[:, 1] \
                - edge[:, 1] * np.roll(edge, -1, axis=0)[:, 0]
            area = 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1)
                                      - np.roll(p[:, 0], -1) * p[:, 1]))
            scale = float(np.max(np.linalg.norm(edge, axis=1)))
            tol = 1e3 * float(jnp.finfo(v.dtype).eps) * max(scale, 1e-300) ** 2
            if abs(area) <= tol or np.any(np.linalg.norm(edge, axis=1) <= np.sqrt(tol)):
                raise ValueError(f"a Polygon needs non-zero area and distinct consecutive "
                                 f"vertices; got area {area:.3g}")
            sign = np.sign(area)
            if np.any(sign * cross < -tol):
                raise ValueError("a Polygon must be convex (its vertices turn both ways)")
            if sign < 0:
                v = v[::-1]
        object.__setattr__(self, "vertices", v)


def edges(obstacle):
    """``(a, u, n, length)``, each (E, 2) or (E,): start, unit direction, unit normal and
    length of every edge. Polygon normals point outwards (vertices are CCW); a segment's
    normal is its left normal."""
    if isinstance(obstacle, Segment):
        a, b = obstacle.start[None], obstacle.end[None]
    else:
        a = obstacle.vertices
        b = jnp.roll(a, -1, axis=0)
    d = b - a
    length = jnp.sqrt(jnp.sum(d * d, axis=-1))
    u = d / length[:, None]
    n_left = jnp.stack([-u[:, 1], u[:, 0]], axis=-1)
    n = n_left if isinstance(obstacle, Segment) else -n_left
    return a, u, n, length


def check_obstacles(obstacles):
    """A non-empty list/tuple of Segment/Polygon (a single one is wrapped)."""
    if isinstance(obstacles, (Segment, Polygon)):
        obstacles = [obstacles]
    if not isinstance(obstacles, (list, tuple)) or not obstacles:
        raise TypeError("obstacles must be a non-empty list of uncertainty_jax.Segment / "
                        f"Polygon, got {obstacles!r}")
    for i, ob in enumerate(obstacles):
        if not isinstance(ob, (Segment, Polygon)):
            raise TypeError(f"obstacles[{i}] must be a Segment or a Polygon, got "
                            f"{type(ob).__name__}")
    return list(obstacles)


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def polyline_hits(points, obstacles):
    """Whether each polyline touches any obstacle: ``points`` (..., K, 2) → (...) bool.

    Consecutive points are joined by straight pieces; a piece touches an edge when the
    two closed segments intersect (tangency and endpoints included). A polyline starting
    inside a polygon touches it. Used to count Monte Carlo paths; shares :func:`edges`
    with the analytic estimators.
    """
    return _polyline_hits(jnp.asarray(points), check_obstacles(obstacles))


@jax.jit
def _polyline_hits(points, obstacles):
    p0, p1 = points[..., :-1, None, :], points[..., 1:, None, :]
    hit = jnp.zeros(points.shape[:-2], bool)
    for ob in obstacles:
        a, u, n, length = edges(ob)
        b = a + length[:, None] * u
        d = p1 - p0
        e = b - a
        # Orientation tests of the two segments against each other (closed segments).
        o1 = _cross2(e, p0 - a)
        o2 = _cross2(e, p1 - a)
        o3 = _cross2(d, a - p0)
        o4 = _cross2(d, b - p0)
        proper = (o1 * o2 <= 0) & (o3 * o4 <= 0)
        # Collinear pieces overlap only if their projections on the edge do.
        collinear = (o1 == 0) & (o2 == 0)
        s0 = jnp.sum((p0 - a) * u, -1)
        s1 = jnp.sum((p1 - a) * u, -1)
        overlap = (jnp.maximum(s0, s1) >= 0) & (jnp.minimum(s0, s1) <= length)
        cross = jnp.where(collinear, overlap, proper)
        hit = hit | jnp.any(cross, axis=(-1, -2))
        if isinstance(ob, Polygon):
            inside = jnp.all(jnp.sum((points[..., 0, None, :] - a) * n, -1) <= 0, -1)
            hit = hit | inside
    return hit
