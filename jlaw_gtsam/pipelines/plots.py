"""Figures (matplotlib, headless). Kept out of the library's computation modules."""

from __future__ import annotations

import numpy as np

from jlaw_gtsam.core.io import atomic_path
from jlaw_gtsam.core.lie import dead_reckon


def plot_demo(result, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = result.recording
    colors = {r.method: plt.get_cmap("tab10")(i) for i, r in enumerate(result.rows)}
    fig, (ax_xy, ax_err) = plt.subplots(1, 2, figsize=(12, 5))
    ax_xy.plot(rec.poses[:, 0, 3], rec.poses[:, 1, 3], "k-", lw=2, label="ground truth")
    odo = dead_reckon(rec.poses[0], rec.odometry)
    ax_xy.plot(odo[:, 0, 3], odo[:, 1, 3], ":", color="gray", label="odometry")
    for r in result.rows:
        if r.poses is not None:
            ax_xy.plot(r.poses[:, 0, 3], r.poses[:, 1, 3], "-", lw=1, color=colors[r.method], label=r.method)
    ax_xy.set_aspect("equal")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_title("trajectories (top view)")
    ax_xy.legend(fontsize=8)
    t = np.arange(rec.length)
    for r in result.rows:
        ax_err.semilogy(
            t, np.linalg.norm(r.latents - rec.latents, axis=1) + 1e-6, color=colors[r.method], label=r.method
        )
    outage = np.nonzero(~rec.observed)[0]
    if len(outage):
        ax_err.axvspan(outage[0], outage[-1], color="orange", alpha=0.15, label="visual outage")
    ax_err.set_xlabel("step t")
    ax_err.set_ylabel("||z_t - z*_t||")
    ax_err.set_title("latent error over time")
    ax_err.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
