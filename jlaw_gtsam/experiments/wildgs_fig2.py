"""Figure 2: latent RMSE and pose RMSE against H for joint, alternating (fixed coupling) and alternating+IRLS.

Each with the paper's solver (L-BFGS with strong Wolfe line search, per block for alternating) beside this
package's LM. Mean +- std over the test scenes. Pose RMSE is the translation RMSE against ground truth without alignment
(every estimate is anchored at the ground-truth first pose by the prior); pose-only (the classical pose graph)
and the latent-only graph are drawn as references.
"""

from __future__ import annotations

from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.experiments.wildgs import run_sweep, save_fig, setup_line
from jlaw_gtsam.pipelines.se3 import summarize

TITLE = "WildGS-style latent and pose RMSE against H (Figure 2)"
METHODS = (
    "joint",
    "joint-lbfgs",
    "alternating",
    "alternating-lbfgs",
    "alternating+irls",
    "alternating+irls-lbfgs",
    "alternating/scene-h-oracle",
)
REFERENCES = ("latent-fg+loops", "pose-only")


def run(quick: bool = False, seed: int = 0, say=None, *, settings=None) -> dict:
    res = run_sweep(quick, seed, say, settings=settings)
    rows = [r for r in res["rows"] if r["method"] in METHODS + REFERENCES]
    return {
        "rows": rows,
        "summary": summarize(rows, ("latent_rmse", "pose_rmse", "ate"), METHODS + REFERENCES),
        "config": res["config"],
    }


def markdown(result: dict) -> str:
    cols = ["H", "method", "latent_rmse", "latent_rmse_std", "pose_rmse", "pose_rmse_std", "ate", "scenes"]
    return f"## {TITLE}\n\n{setup_line(result)}\n\n" + markdown_table(result["summary"], cols) + "\n"


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    styles = {
        "joint": "s-",
        "joint-lbfgs": "s:",
        "alternating": "o-",
        "alternating-lbfgs": "o:",
        "alternating+irls": "^-",
        "alternating+irls-lbfgs": "^:",
        "alternating/scene-h-oracle": "d-",
        "latent-fg+loops": "k:",
        "pose-only": "k--",
    }
    for ax, key, label, refs in (
        (axes[0], "latent_rmse", "latent RMSE (hidden frames)", ("latent-fg+loops",)),
        (axes[1], "pose_rmse", "pose RMSE [m]", ("pose-only",)),
    ):
        for m in METHODS + refs:
            sel = [s for s in result["summary"] if s["method"] == m and key in s]
            if not sel:
                continue
            ax.errorbar(
                [s["H"] for s in sel],
                [s[key] for s in sel],
                yerr=[s[key + "_std"] for s in sel],
                fmt=styles[m],
                capsize=3,
                label=m,
                alpha=0.9,
            )
        ax.set_xlabel("H [frames]")
        ax.set_ylabel(label)
        ax.legend()
    save_fig(fig, path)
