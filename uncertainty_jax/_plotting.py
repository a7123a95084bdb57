"""Figures (matplotlib is an optional extra: ``pip install .[plot]``).

The functions return the figure or draw on a given axis and never close anything, so a
notebook shows them inline; a script saves the figure (``fig.savefig``) and closes it.
"""

from __future__ import annotations

import numpy as np


def plot_obstacles(ax, obstacles, *, color="C3", label="obstacle", **kwargs):
    """Draw obstacles (any :class:`Obstacle`) on a matplotlib axis: a region as its
    closed outline, filled lightly, a wall as a thick line. Returns ``ax``."""
    for j, ob in enumerate(obstacles):
        pts = np.asarray(ob.boundary(), np.float64)
        name = label if j == 0 else None
        if ob.closed:
            ax.fill(pts[:, 0], pts[:, 1], color=color, alpha=0.35, lw=0)
            pts = np.concatenate([pts, pts[:1]])
            ax.plot(pts[:, 0], pts[:, 1], color=color, lw=2, label=name, **kwargs)
        else:
            ax.plot(pts[:, 0], pts[:, 1], color=color, lw=3, label=name, **kwargs)
    return ax


def plot_corridor(moments, times, *, samples=None, obstacles=(), title=None,
                  figsize=(10, 4.5)):
    """The 1σ cross-track corridor in the plane (Fig. 2) and the cross-track statistics
    in time (Fig. 3), side by side. Returns the matplotlib ``Figure``.

    **Arguments:** ``moments`` for one plan at K times (:class:`Moments`), ``times``
    (K,); optionally Monte Carlo ``samples`` at the same times (:class:`Samples`: up to
    100 paths are drawn and their cross-track statistics overlaid), ``obstacles`` to draw,
    a ``title`` for the plane view and the ``figsize`` in inches.
    """
    import matplotlib.pyplot as plt

    ref = np.asarray(moments.reference)
    mean = np.asarray(moments.mean)
    if ref.ndim != 2 or mean.shape != (ref.shape[0], 6):
        raise ValueError("moments must be for one plan: mean (K, 6), reference (K, 3); got "
                         f"mean {mean.shape}, reference {ref.shape}")
    times = np.asarray(times, np.float64)
    if times.shape != (ref.shape[0],):
        raise ValueError(f"times must have shape ({ref.shape[0]},), got {times.shape}")
    std = np.sqrt(np.maximum(np.asarray(moments.cov)[:, 4, 4], 0.0))
    psi = ref[:, 2]
    normal = np.stack([-np.sin(psi), np.cos(psi)], -1)  # local +y in the global frame
    along = np.stack([np.cos(psi), np.sin(psi)], -1)
    centre = ref[:, :2] + mean[:, 3:4] * along + mean[:, 4:5] * normal

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=figsize, constrained_layout=True)
    ax1.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax1.plot(centre[:, 0], centre[:, 1], "C0", lw=1.5, label="mean path")
    for sign in (-1, 1):
        edge = centre + sign * std[:, None] * normal
        ax1.plot(edge[:, 0], edge[:, 1], "C0", lw=2.5, alpha=0.8,
                 label="±1σ cross-track" if sign > 0 else None)
    if samples is not None:
        pose = np.asarray(samples.pose)
        for i in range(min(100, pose.shape[0])):
            ax1.plot(pose[i, :, 0], pose[i, :, 1], color="0.6", lw=0.4, alpha=0.5,
                     label="Monte Carlo paths" if i == 0 else None, zorder=0)
    plot_obstacles(ax1, obstacles)
    ax1.set_aspect("equal")
    ax1.set_xlabel("X (m)")
    ax1.set_ylabel("Y (m)")
    ax1.set_title(title or "Plan with its 1σ corridor (cf. Fig. 2)")
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)

    ax2.fill_between(times, mean[:, 4] - std, mean[:, 4] + std, color="C0", alpha=0.25,
                     label="mean ± 1σ")
    ax2.plot(times, mean[:, 4], "C0", label="mean cross-track error")
    ax2.plot(times, std, "C1", label="std of cross-track error")
    if samples is not None:
        local = np.asarray(samples.local)[..., 4]
        n = local.shape[0]
        ax2.plot(times, local.mean(0), "C0:", lw=1.5, label=f"mean, Monte Carlo ({n} runs)")
        ax2.plot(times, local.std(0, ddof=1), "C1:", lw=1.5,
                 label=f"std, Monte Carlo ({n} runs)")
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("cross-track error (m)")
    ax2.set_title("Cross-track error statistics (cf. Fig. 3)")
    ax2.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2, fontsize=8)
    ax2.grid(alpha=0.3)
    return fig
