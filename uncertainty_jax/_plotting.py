"""Figures (matplotlib is an optional extra: ``pip install .[plot]``)."""

from __future__ import annotations

import numpy as np


def corridor_figure(moments, times, path, *, samples=None, obstacles=(), title=None):
    """Write the 1σ cross-track corridor (Fig. 2) and its time history (Fig. 3) to a PNG.

    **Arguments:** ``moments`` for one plan (K times), ``times`` (K,), ``path`` of the PNG;
    optionally Monte Carlo ``samples`` at the same times (up to 100 paths are drawn and
    their cross-track statistics overlaid) and ``obstacles`` to draw.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = np.asarray(moments.reference)
    mean = np.asarray(moments.mean)
    std = np.sqrt(np.maximum(np.asarray(moments.cov)[:, 4, 4], 0.0))
    psi = ref[:, 2]
    normal = np.stack([-np.sin(psi), np.cos(psi)], -1)  # local +y in the global frame
    along = np.stack([np.cos(psi), np.sin(psi)], -1)
    centre = ref[:, :2] + mean[:, 3:4] * along + mean[:, 4:5] * normal

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5.4), constrained_layout=True)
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
    for j, ob in enumerate(obstacles):
        pts = (np.stack([np.asarray(ob.start), np.asarray(ob.end)])
               if hasattr(ob, "start") else np.asarray(ob.vertices))
        if not hasattr(ob, "start"):
            pts = np.concatenate([pts, pts[:1]])
        ax1.plot(pts[:, 0], pts[:, 1], "C3", lw=3, label="obstacle" if j == 0 else None)
    ax1.set_aspect("equal")
    ax1.set_xlabel("X (m)")
    ax1.set_ylabel("Y (m)")
    ax1.set_title(title or "Plan (48) with its 1σ corridor (cf. Fig. 2)")
    ax1.legend(loc="center left", fontsize=9)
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
    ax2.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=9)
    ax2.grid(alpha=0.3)
    fig.savefig(path, dpi=130)
    plt.close(fig)
