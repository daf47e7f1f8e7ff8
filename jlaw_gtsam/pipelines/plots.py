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


#: validation metrics drawn by `plot_training_curves`: (metric, label)
VAL_CURVES = (
    ("one_step_ratio", "one-step / identity"),
    ("rollout_ratio_16", "rollout 16 / hold-first"),
    ("block_after_16", "block after 16 / hold"),
    ("probe_r2_agent_xy", "probe R2 agent xy"),
    ("probe_r2_block_xy", "probe R2 block xy"),
)


def plot_training_curves(train_curve, val_curve, path: str, title: str = "world model training") -> None:
    """Training losses and validation metrics (one line per validation recording) against training CPU seconds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_tr, ax_ratio, ax_r2) = plt.subplots(1, 3, figsize=(16, 4.5))
    if train_curve:
        t = np.array([r["cpu_s"] for r in train_curve]) / 60.0
        for key, label in (("loss", "total"), ("pred", "prediction (mean over horizons)"), ("h1", "horizon 1")):
            ax_tr.semilogy(t, [max(r[key], 1e-9) for r in train_curve], label=label)
        ax_tr.semilogy(t, [max(r["sigreg"], 1e-9) for r in train_curve], ":", label="SIGReg (unweighted)")
    ax_tr.set_xlabel("training CPU minutes")
    ax_tr.set_title("training loss")
    names = list(val_curve[-1]["val"]) if val_curve else []
    styles = ("-o", "--s", ":^", "-.v")
    for i, name in enumerate(names):
        rows = [r for r in val_curve if name in r["val"]]
        t = np.array([r["cpu_s"] for r in rows]) / 60.0
        for j, (key, label) in enumerate(VAL_CURVES):
            vals = np.array([r["val"][name].get(key, np.nan) for r in rows], dtype=float)
            if np.all(~np.isfinite(vals)):
                continue
            ax = ax_ratio if "r2" not in key else ax_r2
            ax.plot(t, vals, styles[i % len(styles)], color=plt.get_cmap("tab10")(j), ms=3, label=f"{label} ({name})")
    ax_ratio.axhline(1.0, color="gray", lw=0.8)
    ax_ratio.set_yscale("log")
    ax_ratio.set_xlabel("training CPU minutes")
    ax_ratio.set_title("validation: error ratios (1 = no better than holding)")
    ax_r2.set_ylim(-0.2, 1.05)
    ax_r2.set_xlabel("training CPU minutes")
    ax_r2.set_title("validation: probe R2 (episode split)")
    for ax in (ax_tr, ax_ratio, ax_r2):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
