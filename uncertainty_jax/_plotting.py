"""Figures (matplotlib is an optional extra: ``pip install .[plot]``)."""

from __future__ import annotations

import numpy as np


def corridor_figure(moments, times, path):
    """Write the 1σ cross-track corridor (Fig. 2) and its time history (Fig. 3) to a PNG.

    **Arguments:** ``moments`` for one plan (K times), ``times`` (K,), ``path`` of the PNG.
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

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    ax1.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax1.plot(centre[:, 0], centre[:, 1], "C0", lw=1.5, label="mean path")
    for sign in (-1, 1):
        edge = centre + sign * std[:, None] * normal
        ax1.plot(edge[:, 0], edge[:, 1], "C0", lw=2.5, alpha=0.8,
                 label="±1σ cross-track" if sign > 0 else None)
    ax1.set_aspect("equal")
    ax1.set_xlabel("X (m)")
    ax1.set_ylabel("Y (m)")
    ax1.set_title("Plan (48) with its 1σ corridor (cf. Fig. 2)")
    ax1.legend(loc="upper left")
    ax1.grid(alpha=0.3)

    ax2.fill_between(times, mean[:, 4] - std, mean[:, 4] + std, color="C0", alpha=0.25,
                     label="mean ± 1σ")
    ax2.plot(times, mean[:, 4], "C0", label="mean cross-track error")
    ax2.plot(times, std, "C1", label="std of cross-track error")
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("cross-track error (m)")
    ax2.set_title("Cross-track error statistics (cf. Fig. 3)")
    ax2.legend(loc="lower left")
    ax2.grid(alpha=0.3)
    fig.savefig(path, dpi=130)
    plt.close(fig)
