"""Table II: open-loop rollout against the latent-only factor graph (obs + pred, + latent loops at revisits).

Latent RMSE over the hidden frames and endpoint error against the frozen encoder's targets, mean over the
test scenes, for each horizon H (windows [0, H) of each test scene).
"""

from __future__ import annotations

from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.experiments.wildgs import run_sweep, save_fig, setup_line
from jlaw_gtsam.pipelines.se3 import summarize

TITLE = "WildGS-style latent-only graph correction (Table II)"
METHODS = ("open-loop", "latent-fg", "latent-fg+loops")
METRICS = ("latent_rmse", "latent_rmse_all", "endpoint_error", "loops")


def run(quick: bool = False, seed: int = 0, say=None, *, settings=None) -> dict:
    res = run_sweep(quick, seed, say, settings=settings)
    rows = [r for r in res["rows"] if r["method"] in METHODS]
    return {"rows": rows, "summary": summarize(rows, METRICS, METHODS), "config": res["config"]}


def markdown(result: dict) -> str:
    cols = [
        "H",
        "method",
        "latent_rmse",
        "latent_rmse_std",
        "latent_rmse_all",
        "endpoint_error",
        "endpoint_error_std",
        "loops",
        "scenes",
    ]
    return (
        f"## {TITLE}\n\n{setup_line(result)}\n\nlatent_rmse: hidden frames only; latent_rmse_all: every frame; "
        f"loops: mean number of revisit pairs used.\n\n" + markdown_table(result["summary"], cols) + "\n"
    )


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for m, style in zip(METHODS, ("s--", "o-", "^-")):
        sel = [s for s in result["summary"] if s["method"] == m]
        for ax, key in zip(axes, ("latent_rmse", "endpoint_error")):
            ax.errorbar(
                [s["H"] for s in sel],
                [s[key] for s in sel],
                yerr=[s[key + "_std"] for s in sel],
                fmt=style,
                capsize=3,
                label=m,
            )
            ax.set_xlabel("H [frames]")
            ax.set_ylabel(key.replace("_", " "))
            ax.legend()
    save_fig(fig, path)
