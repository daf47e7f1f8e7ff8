"""Issue 9's "curve that proves it": the substep phase 1b's held-out cells against its CPU budget.

    for M in 10 20 40 60; do
      python experiments/world_model_refit_predictor.py --checkpoint jlaw_gtsam/assets/pusht_ckpt \
          --train train_a.h5 train_b.h5 train_s0.h5 train_s1.h5 --latents Z_train.npy \
          --fresh --substeps --zero-init --hidden 256 --rollout 20 --batch 128 --first-start --minutes $M \
          --eval test_goal.h5 test_jab.h5 val_spline.h5 val_train.h5 --json budget_$M.json
    done
    python experiments/world_model_budget_curve.py budget_*.json \
        --reference 30=docs/results/world-model/substeps-s1.json --json curve.json --plot curve.png

Why: every lever of docs/world_model.md was measured at the 60-minute bound, and the one cell left (test_jab's
16-step rollout) asks whether more compute (issue 9's GPU route) would close it. These runs keep the shipped
encoder and train only the recipe's own raw-step predictor again (the refit script: `fit_predictor`, the
shipped phase 1b's settings), each with its full warm-up and cosine schedule at its budget, so a point is a
finished run at that budget, not a snapshot of a longer one. This file only gathers their scores: the refit
JSONs (``{"refit": ..., "scores": {recording: evaluate_world_model's dict}}``) and, with ``--reference
MINUTES=EVAL.json``, a `jlaw eval-model --json` list as the point of a checkpoint trained elsewhere (the
shipped one: its recipe's phase 1b of 30 CPU minutes on the same encoder). It prints the table, writes the
rows as JSON and draws the cells against the budget with the issue's 0.1 / 0.7 targets.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from jlaw_gtsam.eval.world_model import TARGETS, target_met

#: (metric, plot title, issue-9 bound): the bounds come from eval.world_model.TARGETS, not a second copy
CELLS = tuple(
    (k, title, TARGETS[k][1])
    for k, title in (
        ("one_step_ratio", "one-step / identity"),
        ("rollout_ratio_16", "16-step / hold-first"),
        ("block_after_16", "block after 16 / hold"),
    )
)


def scores_of(path: Path) -> tuple[dict, dict[str, dict]]:
    """(the refit record or {}, {recording name: scores}) of a refit JSON or a `jlaw eval-model --json` list."""
    data = json.loads(Path(path).read_text())
    if isinstance(data, list):  # jlaw eval-model --json
        return {}, {Path(r["recording"]).name: r for r in data}
    if not isinstance(data, dict) or "scores" not in data:
        raise SystemExit(f"{path}: neither a refit JSON (refit, scores) nor a `jlaw eval-model --json` list")
    return data.get("refit", {}), {Path(k).name: v for k, v in data["scores"].items()}


def row(label: str, minutes: float, refit: dict, scores: dict[str, dict]) -> dict:
    cells = {rec: {k: float(s[k]) for k, _, _ in CELLS if k in s} for rec, s in sorted(scores.items())}
    met = sum(
        bool(target_met(k, cells[rec].get(k)))
        for rec in ("test_goal.h5", "test_jab.h5")
        if rec in cells
        for k, _, _ in CELLS
    )  # of the six rollout cells; the probes are the encoder's and the same at every budget
    return {
        "label": label,
        "minutes": float(minutes),
        "steps": refit.get("steps"),
        "cpu_seconds": refit.get("cpu_seconds"),
        "cells": cells,
        "rollout_cells_met": met,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="refit JSONs (world_model_refit_predictor.py --json)")
    ap.add_argument("--reference", action="append", default=[], metavar="MINUTES=EVAL.json")
    ap.add_argument("--json", type=Path, help="write the rows here")
    ap.add_argument("--plot", type=Path, help="draw the cells against the budget (PNG)")
    args = ap.parse_args(argv)
    rows = []
    for p in args.runs:
        refit, scores = scores_of(p)
        if "minutes" not in refit:
            raise SystemExit(f"{p}: no refit.minutes (give a checkpoint's scores as --reference MINUTES=FILE)")
        rows.append(row(p.stem, refit["minutes"], refit, scores))
    for ref in args.reference:
        minutes, _, path = ref.partition("=")
        try:
            m = float(minutes)
        except ValueError:
            raise SystemExit(f"--reference wants MINUTES=EVAL.json, got {ref!r}") from None
        rows.append(row(Path(path).stem + " (reference)", m, *scores_of(Path(path))))
    rows.sort(key=lambda r: (r["minutes"], r["label"]))
    recs = sorted({rec for r in rows for rec in r["cells"]})
    print("| run | CPU min | steps | " + " | ".join(recs) + " | rollout cells met (of 6) |")
    print("|---|---|---|" + "---|" * len(recs) + "---|")
    for r in rows:
        c = [" / ".join(f"{r['cells'].get(rec, {}).get(k, float('nan')):.3f}" for k, _, _ in CELLS) for rec in recs]
        steps = f"{r['steps']:,}" if r["steps"] else "—"
        print(f"| {r['label']} | {r['minutes']:g} | {steps} | " + " | ".join(c) + f" | {r['rollout_cells_met']} |")
    if args.json:
        args.json.write_text(json.dumps({"cells": [k for k, _, _ in CELLS], "rows": rows}, indent=1))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(CELLS), figsize=(4.2 * len(CELLS), 3.4))
        for ax, (k, title, target) in zip(axes, CELLS):
            for rec in recs:  # every run a dot, the line through the mean at each budget (seeds share one)
                pts = [(r["minutes"], r["cells"][rec][k]) for r in rows if k in r["cells"].get(rec, {})]
                budgets = sorted({m for m, _ in pts})
                means = [sum(v for m, v in pts if m == b) / sum(m == b for m, _ in pts) for b in budgets]
                (line,) = ax.plot(budgets, means, label=rec.removesuffix(".h5"))
                ax.scatter(*zip(*pts), color=line.get_color(), s=14)
            ax.axhline(target, color="k", ls="--", lw=0.8)
            ax.set(title=title, xlabel="phase 1b CPU minutes")
            ax.set_xticks(sorted({r["minutes"] for r in rows}))
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
