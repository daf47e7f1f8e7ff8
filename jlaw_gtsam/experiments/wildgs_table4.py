"""Table IV: endpoint latent drift ||z_T - z*_T|| against H for pose-only, alternating J-LAW and open-loop."""

from __future__ import annotations

from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.experiments.wildgs import per_horizon_mean, run_sweep, save_fig, setup_line
from jlaw_gtsam.pipelines.se3 import summarize

TITLE = "WildGS-style endpoint latent drift against trajectory length (Table IV)"
METHODS = ("pose-only", "alternating", "open-loop", "alternating/heldout-sigma", "alternating/scene-h-oracle")


def run(quick: bool = False, seed: int = 0, say=None, *, settings=None) -> dict:
    res = run_sweep(quick, seed, say, heldout=True, settings=settings)
    rows = [r for r in res["rows"] if r["method"] in METHODS]
    summary = summarize(rows, ("endpoint_error", "latent_rmse"), METHODS)
    return {
        "rows": rows,
        "summary": summary,
        "mean_over_H": per_horizon_mean(summary, "endpoint_error", METHODS),
        "config": res["config"],
    }


def markdown(result: dict) -> str:
    wide = []
    for H in sorted({s["H"] for s in result["summary"]}):
        r = {"H": H}
        for s in result["summary"]:
            if s["H"] == H:
                r[s["method"]] = s["endpoint_error"]
        wide.append(r)
    r = {"H": "mean over H"}
    for s in result["mean_over_H"]:
        r[s["method"]] = s["endpoint_error"]
    wide.append(r)
    return (
        f"## {TITLE}\n\n{setup_line(result)}\n\nEndpoint error, mean over test scenes. alternating/scene-h-oracle: "
        "**oracle**, J-LAW with h(x) fine-tuned on the window's observed frames and their ground-truth poses; "
        "alternating/heldout-sigma: J-LAW with the coupling sigma of h measured on a train scene left "
        "out of its fit.\n\n" + markdown_table(wide, ["H", *METHODS]) + "\n"
    )


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for m, style in zip(METHODS, ("s--", "o-", "^:", "o:", "d-")):
        sel = [s for s in result["summary"] if s["method"] == m]
        ax.errorbar(
            [s["H"] for s in sel],
            [s["endpoint_error"] for s in sel],
            yerr=[s["endpoint_error_std"] for s in sel],
            fmt=style,
            capsize=3,
            label=m,
        )
    ax.set_xlabel("H [frames]")
    ax.set_ylabel("endpoint latent error")
    ax.legend()
    save_fig(fig, path)
