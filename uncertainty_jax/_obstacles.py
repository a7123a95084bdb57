"""Obstacles in the global plane: the :class:`Obstacle` interface, the shipped shapes,
and the geometry that both the analytic risk and the Monte Carlo counting use.

An obstacle tells the rest of the library two things (:class:`Obstacle`):

- ``closed``: whether it is a **region** (a convex polygon: touching it, or starting
  inside it, is a collision; paths are counted crossing its edges inwards) or a **wall**
  (one segment, crossable from either side, with no inside);
- ``boundary()``: its vertices, (V, 2) counter-clockwise for a region, the two ends
  (2, 2) for a wall.

From these, :func:`edges` gives the directed edges ``a → a + L·u`` with unit normals
``n`` (outward for a region), which the estimators (``_crossings``, ``_estimators``), the
Monte Carlo counting (:func:`polyline_hits`) and the plots use. A new shape implements
``boundary`` and ``closed`` (here, or in a user's own code) and nothing else changes:
:class:`Circle` is a region through its circumscribed regular polygon.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._jit import jit


class Obstacle(abc.ABC):
    """What the estimators, the Monte Carlo and the plots need of an obstacle.

    Subclasses are frozen dataclasses registered as pytrees (their array fields are the
    leaves, so the risk is differentiable in them), and implement:

    - ``closed`` (class attribute): True for a convex region, False for a wall;
    - ``boundary()``: a region's vertices (V, 2), V >= 3, counter-clockwise and convex;
      or a wall's two ends (2, 2). Built from the leaves with ``jax.numpy``, so that it
      traces.
    """

    closed: ClassVar[bool]

    @abc.abstractmethod
    def boundary(self) -> jax.Array:
        """The vertices (V, 2) of a region (CCW), or the two ends (2, 2) of a wall."""


def _points(x, name, count):
    arr = _checks.as_float_array(x, name, (count, 2) if count else (None, 2))
    _checks.check_finite(arr, name)
    return arr


@functools.partial(_checks.register_validated_pytree, fields=["start", "end"])
@dataclasses.dataclass(frozen=True)
class Segment(Obstacle):
    """A wall: the closed segment from ``start`` to ``end`` (each (2,), global X, Y in
    metres). The vehicle is a point in configuration space, as in the paper; touching the
    segment from either side is a collision. A pytree (differentiable in its ends)."""

    start: jax.Array
    end: jax.Array
    closed: ClassVar[bool] = False

    def boundary(self) -> jax.Array:
        """The two ends, (2, 2)."""
        return jnp.stack([self.start, self.end])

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
class Polygon(Obstacle):
    """A convex polygon, ``vertices`` (V, 2) with V >= 3, global X, Y in metres.

    Either orientation is accepted: a clockwise list is reversed to counter-clockwise at
    construction. Collinear consecutive vertices are allowed; a polygon that is not convex,
    or has (near-)zero area, is refused. The region is closed: touching the boundary is a
    collision. A pytree (differentiable in its vertices).
    """

    vertices: jax.Array
    closed: ClassVar[bool] = True

    def boundary(self) -> jax.Array:
        """The vertices, (V, 2), counter-clockwise."""
        return self.vertices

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


@functools.partial(_checks.register_validated_pytree, fields=["center", "radius"],
                   meta=["num_sides"])
@dataclasses.dataclass(frozen=True)
class Circle(Obstacle):
    """A disc of ``radius`` (metres, > 0) about ``center`` (2,), global X, Y.

    A region, represented by its circumscribed regular polygon of ``num_sides`` sides
    (static, >= 3; default 32): that polygon contains the disc, so the risk is on the
    safe side, by at most ``radius·(1/cos(π/num_sides) − 1)`` in distance (0.5 % of the
    radius at 32 sides). A pytree, differentiable in ``center`` and ``radius``.
    """

    center: jax.Array
    radius: jax.Array
    num_sides: int = 32
    closed: ClassVar[bool] = True

    def boundary(self) -> jax.Array:
        """The circumscribed polygon's vertices, (num_sides, 2), counter-clockwise."""
        k = np.arange(self.num_sides)
        angle = (2.0 * k + 1.0) * math.pi / self.num_sides
        dtype = jnp.result_type(self.center, self.radius)
        unit = jnp.asarray(np.stack([np.cos(angle), np.sin(angle)], -1), dtype)
        reach = self.radius / math.cos(math.pi / self.num_sides)
        return self.center + reach * unit

    def __post_init__(self):
        if isinstance(self.num_sides, bool) or not isinstance(self.num_sides,
                                                               (int, np.integer)) \
                or self.num_sides < 3:
            raise ValueError(f"num_sides must be an int >= 3, got {self.num_sides!r}")
        object.__setattr__(self, "num_sides", int(self.num_sides))
        if not all(_checks.is_arraylike(v) for v in (self.center, self.radius)):
            return
        center = _checks.as_float_array(self.center, "center", (2,))
        _checks.check_finite(center, "center")
        radius = _checks.as_float_array(self.radius, "radius", ())
        _checks.check_finite(radius, "radius")
        if _checks.is_concrete(radius) and not float(radius) > 0:
            raise ValueError(f"radius must be positive, got {float(radius)!r}")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "radius", radius)


def edges(obstacle):
    """``(a, u, n, length)``, each (E, 2) or (E,): start, unit direction, unit normal and
    length of every edge. A region's normals point outwards (its vertices are CCW); a
    wall's normal is its left normal."""
    pts = obstacle.boundary()
    if obstacle.closed:
        a, b = pts, jnp.roll(pts, -1, axis=0)
    else:
        a, b = pts[:1], pts[1:]
    d = b - a
    length = jnp.sqrt(jnp.sum(d * d, axis=-1))
    u = d / length[:, None]
    n_left = jnp.stack([-u[:, 1], u[:, 0]], axis=-1)
    n = -n_left if obstacle.closed else n_left
    return a, u, n, length


def check_obstacles(obstacles):
    """A non-empty list/tuple of :class:`Obstacle` (a single one is wrapped)."""
    if isinstance(obstacles, Obstacle):
        obstacles = [obstacles]
    if not isinstance(obstacles, (list, tuple)) or not obstacles:
        raise TypeError("obstacles must be a non-empty list of uncertainty_jax obstacles "
                        f"(Segment, Polygon, Circle), got {obstacles!r}")
    for i, ob in enumerate(obstacles):
        if not isinstance(ob, Obstacle):
            raise TypeError(f"obstacles[{i}] must be an uncertainty_jax.Obstacle (Segment, "
                            f"Polygon, Circle), got {type(ob).__name__}")
    return list(obstacles)


def cast_obstacles(obstacles, dtype):
    """Every array leaf of every obstacle as ``dtype``."""
    return [jax.tree.map(lambda x: jnp.asarray(x, dtype), ob) for ob in obstacles]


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


@jit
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
        if ob.closed:
            inside = jnp.all(jnp.sum((points[..., 0, None, :] - a) * n, -1) <= 0, -1)
            hit = hit | inside
    return hit
