"""Classical pose-graph SLAM against J-LAW on the test scenes: ATE (Umeyama), RPE (1 frame) and latent RMSE.

Odometry only (dead reckoning), the classical pose graph (prior + odometry + loop closures at the GT
revisits with noisy measured relative poses; this is also the pose-only row of Table IV), and J-LAW
coupled (alternating, fixed and IRLS coupling, and joint LM) on the same graph plus the latent terms; the
``/heldout-sigma`` rows use the coupling sigma of h on a train scene left out of its fit (leave one
scene out) instead of its train RMS; the ``/scene-h-oracle`` rows are **oracle** rows: h(x) fine-tuned on the
window's observed frames with their ground-truth poses (see `jlaw_gtsam.pipelines.se3`).
"""

from __future__ import annotations

from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.experiments.wildgs import run_sweep, save_fig, setup_line
from jlaw_gtsam.pipelines.se3 import summarize

TITLE = "WildGS-style pose-graph SLAM comparison (ATE / RPE / latent RMSE)"
METHODS = (
    "odometry",
    "pose-only",
    "alternating",
    "alternating+irls",
    "joint",
    "joint-lbfgs",
    "alternating-lbfgs",
    "alternating+irls-lbfgs",
    "alternating/heldout-sigma",
    "alternating+irls/heldout-sigma",
    "joint/heldout-sigma",
    "pose-only/scene-h-oracle",
    "alternating/scene-h-oracle",
)
LABELS = {
    "odometry": "odometry only",
    "pose-only": "classical pose graph + loops",
    "alternating": "J-LAW coupled (alternating)",
    "alternating+irls": "J-LAW coupled (alt.+IRLS)",
    "joint": "J-LAW coupled (joint LM)",
    "joint-lbfgs": "J-LAW coupled (joint L-BFGS)",
    "alternating-lbfgs": "J-LAW coupled (alternating, L-BFGS blocks)",
    "alternating+irls-lbfgs": "J-LAW coupled (alt.+IRLS, L-BFGS blocks)",
    "alternating/heldout-sigma": "J-LAW coupled (alternating), held-out coupling sigma",
    "alternating+irls/heldout-sigma": "J-LAW coupled (alt.+IRLS), held-out coupling sigma",
    "joint/heldout-sigma": "J-LAW coupled (joint LM), held-out coupling sigma",
    "pose-only/scene-h-oracle": "oracle: pose graph, z = h_scene(x), h fit on the window's GT poses",
    "alternating/scene-h-oracle": "oracle: J-LAW coupled, h fit on the window's GT poses",
}
METRICS = ("ate", "rpe_trans", "rpe_rot_deg", "pose_rmse", "latent_rmse", "loops")


def run(quick: bool = False, seed: int = 0, say=None, *, settings=None) -> dict:
    res = run_sweep(quick, seed, say, heldout=True, settings=settings)
    rows = [r for r in res["rows"] if r["method"] in METHODS]
    summary = sorted(summarize(rows, METRICS, METHODS), key=lambda s: (s["H"], METHODS.index(s["method"])))
    for s in summary:
        s["label"] = LABELS[s["method"]]
    return {"rows": rows, "summary": summary, "config": res["config"]}


def markdown(result: dict) -> str:
    cols = ["H", "label", "ate", "ate_std", "rpe_trans", "rpe_rot_deg", "pose_rmse", "latent_rmse", "loops", "scenes"]
    return (
        f"## {TITLE}\n\n{setup_line(result)}\n\nATE: translation RMSE after Umeyama alignment (rigid) [m]; "
        f"RPE: 1-frame relative pose error, translation RMSE [m] and rotation RMSE [deg].\n\n"
        + markdown_table(result["summary"], cols, ".5f")
        + "\n"
    )


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    styles = ("k:", "k--", "o-", "^-", "s-", "s-.", "o-.", "^-.", "o:", "^:", "s:", "c--", "d-")
    for m, style in zip(METHODS, styles):
        sel = [s for s in result["summary"] if s["method"] == m]
        for ax, key, label in ((axes[0], "ate", "ATE [m]"), (axes[1], "latent_rmse", "latent RMSE (hidden)")):
            ax.errorbar(
                [s["H"] for s in sel],
                [s[key] for s in sel],
                yerr=[s[key + "_std"] for s in sel],
                fmt=style,
                capsize=3,
                label=LABELS[m],
            )
            ax.set_xlabel("H [frames]")
            ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    save_fig(fig, path)
