"""Scenarios of the fidelity benchmark: vehicles, plans and obstacles placed against each
plan's reference path (so that the geometry reads as "a wall 0.3 m outside the turn")."""

from __future__ import annotations

import numpy as np


def coupled_vehicle():
    """A fully actuated vehicle (surge, sway and yaw each driven) with coupled linear
    damping: sway and yaw exchange momentum, as in a hull with a keel. Its LQR gains are
    designed like the towing tank's (Q = I₆, R = 0.01 I₃ at ν_r = [0.3, 0, 0]); its
    noise is W_ν = 10⁻² I₃, so that its corridor is as wide as the towing tank's."""
    import jax.numpy as jnp

    import uncertainty_jax as uj

    a = jnp.asarray([[-0.08, 0.0, 0.0], [0.0, -0.35, 0.12], [0.0, 0.09, -0.45]])
    b = jnp.asarray([[0.07, 0.0, 0.0], [0.0, 0.05, 0.01], [0.0, 0.0, 0.12]])
    gains = uj.design_gains(a, b, jnp.eye(6), 0.01 * jnp.eye(3), jnp.asarray([0.3, 0.0, 0.0]))
    return uj.Vehicle(a, b, 1e-2 * jnp.eye(3), gains, jnp.linalg.inv(b))


PLANS = {
    # name: (vehicle, velocities, durations)
    "paper (0.3 m/s, 0.25 rad/s)": ("towing tank", [[0.3, 0, 0], [0.3, 0, 0.25], [0.3, 0, 0]],
                                    [10.0, 10.0, 10.0]),
    "tight (0.2 m/s, 0.35 rad/s)": ("towing tank", [[0.2, 0, 0], [0.2, 0, 0.35], [0.2, 0, 0]],
                                    [8.0, 7.0, 8.0]),
    "fast (0.5 m/s, 0.15 rad/s)": ("towing tank", [[0.5, 0, 0], [0.5, 0, 0.15], [0.5, 0, 0]],
                                   [8.0, 8.0, 6.0]),
    "coupled (0.4 m/s, -0.3 rad/s)": ("coupled", [[0.4, 0, 0], [0.4, 0, -0.3], [0.4, 0, 0]],
                                      [8.0, 7.0, 8.0]),
}


def reference_pose(velocities, durations, t):
    """The exact reference pose at time ``t`` (numpy, closed form of (5))."""
    pose = np.zeros(3)
    left = float(t)
    for (u, v, r), dur in zip(np.asarray(velocities, float), np.asarray(durations, float)):
        tau = min(left, dur)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        if abs(r) < 1e-12:
            dx, dy = u * tau, v * tau
        else:
            dx = (u * np.sin(r * tau) - v * (1 - np.cos(r * tau))) / r
            dy = (u * (1 - np.cos(r * tau)) + v * np.sin(r * tau)) / r
        pose = pose + np.array([c * dx - s * dy, s * dx + c * dy, r * tau])
        left -= tau
        if left <= 0:
            break
    return pose


def wall_beside(plan, t, offset, length, along=0.0):
    """A wall parallel to the reference heading at time ``t``, ``offset`` metres to its
    left (negative: right), centred ``along`` metres ahead."""
    x, y, psi = reference_pose(*plan, t)
    h = np.array([np.cos(psi), np.sin(psi)])
    left = np.array([-h[1], h[0]])
    mid = np.array([x, y]) + offset * left + along * h
    return ("segment", list(mid - 0.5 * length * h), list(mid + 0.5 * length * h))


def box_beside(plan, t, offset, depth, width):
    """A rectangle whose near side is ``offset`` metres to the left (negative: right) of
    the reference at time ``t``, ``width`` along the heading and ``depth`` away from it."""
    x, y, psi = reference_pose(*plan, t)
    h = np.array([np.cos(psi), np.sin(psi)])
    left = np.array([-h[1], h[0]]) * np.sign(offset)
    base = np.array([x, y]) + abs(offset) * left
    pts = [base - 0.5 * width * h, base + 0.5 * width * h,
           base + 0.5 * width * h + depth * left, base - 0.5 * width * h + depth * left]
    return ("polygon", [list(p) for p in pts])


def scenarios():
    """name → (plan name, obstacles)."""
    p = {k: (v[1], v[2]) for k, v in PLANS.items()}
    paper, tight, fast, coupled = (p[k] for k in PLANS)
    names = list(PLANS)
    return {
        "paper: wall X=4.45 beyond the turn": (names[0], [("segment", [4.45, 1.0], [4.45, 3.4])]),
        "paper: wall outside mid-turn": (names[0], [wall_beside(paper, 15.0, -0.30, 1.5)]),
        "paper: wall inside mid-turn": (names[0], [wall_beside(paper, 15.0, 0.20, 1.2)]),
        "paper: triangle inside the turn": (names[0], [("polygon", [[3.65, 0.95], [4.22, 1.25],
                                                                    [3.65, 1.55]])]),
        "paper: wall along the last leg": (names[0], [wall_beside(paper, 25.0, -0.25, 3.0)]),
        "paper: two obstacles": (names[0], [("segment", [4.45, 1.0], [4.45, 3.4]),
                                            ("polygon", [[3.55, 0.9], [4.12, 1.2],
                                                         [3.55, 1.5]])]),
        "tight: wall outside the turn": (names[1], [wall_beside(tight, 12.0, -0.42, 1.0)]),
        "tight: box inside the turn": (names[1], [box_beside(tight, 11.5, 0.12, 0.3, 0.4)]),
        "fast: wall along the first leg": (names[2], [wall_beside(fast, 5.0, 0.15, 3.0)]),
        "fast: box outside the turn": (names[2], [box_beside(fast, 12.0, -0.20, 0.4, 1.0)]),
        "coupled: wall outside the turn": (names[3], [wall_beside(coupled, 11.5, 0.20, 1.5)]),
        "coupled: wall inside the turn": (names[3], [wall_beside(coupled, 11.5, -0.16, 1.2)]),
        "coupled: box along the last leg": (names[3], [box_beside(coupled, 19.0, 0.17, 0.3,
                                                                  1.5)]),
    }


def make_vehicle(name):
    import uncertainty_jax as uj

    return uj.towing_tank() if name == "towing tank" else coupled_vehicle()


def to_library(obstacles):
    import uncertainty_jax as uj

    return [uj.Segment(o[1], o[2]) if o[0] == "segment" else uj.Polygon(o[1])
            for o in obstacles]
