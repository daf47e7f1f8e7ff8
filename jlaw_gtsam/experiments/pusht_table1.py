"""Paper Table I on PushT: open-loop rollout vs factor-graph correction, with state-derived revisit loops.

Windows of 16 frames (frameskip 5) from held-out PushT episodes, every frame
observed (targets E(o_t) from the frozen encoder of the shipped checkpoint).
Methods: one-step prediction from observed inputs, open-loop rollout from
E(o_0), the latent factor graph (observations + transitions) without loops,
and with the state-derived revisit pairs of the window as Cauchy-robust loop
factors at the paper's two settings (w = 20, c = 0.5 and w = 0.1, c = 0.1;
sigma = weight_to_sigma(w, obs_sigma)), plus a diagnostic row with a plain
Gaussian loop of weight 20 (shows what the loops do when not down-weighted). The transition sigma is the RMS
one-step residual on train windows; the observation sigma is chosen on
validation windows (least masked RMSE over a small grid). Metrics against the
targets: latent RMSE, endpoint error, and the relative-revisit residual
``mean ||z_i - z_j||`` over the window's revisit pairs divided by the
targets' (reduction = 1 - ratio, over windows with at least one pair).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from jlaw_gtsam.core.parallel import map_windows
from jlaw_gtsam.core.settings import Settings
from jlaw_gtsam.eval.metrics import endpoint_error, latent_rmse, relative_residual
from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.pipelines.pusht import (
    load_model,
    one_step,
    prepare,
    pusht_weights,
    rollout,
    select_obs_sigma,
    solve_window,
    transition_residual_sigma,
)

TITLE = "PushT Table I: latent-rollout correction with state-derived revisit loops"
LOOP_SETTINGS = ((20.0, 0.5), (0.1, 0.1), (20.0, None))
METHODS = [
    "one-step prediction",
    "open-loop rollout",
    "FG, no loop factor",
    "FG, GT-state revisits (w=20, c=0.5)",
    "FG, GT-state revisits (w=0.1, c=0.1)",
    "FG, GT-state revisits (w=20, Gaussian; diagnostic)",
]


def window_metrics(item) -> dict:
    """All Table I methods on one window (runs in a worker: builds graphs from data + checkpoint path)."""
    ckpt, w, wd = item
    model = load_model(ckpt)
    obs = np.ones(w.length, bool)
    ests = {
        "one-step prediction": one_step(model, w.targets, w.actions),
        "open-loop rollout": rollout(model, w.targets[0], w.actions),
        "FG, no loop factor": solve_window(model, w, obs, pusht_weights(**wd))[0],
    }
    for (lw, c), name in zip(LOOP_SETTINGS, METHODS[3:]):
        wts = pusht_weights(**{**wd, "loop_weight": lw, "loop_cauchy": c})
        ests[name] = solve_window(model, w, obs, wts, loops=w.revisits)[0] if w.revisits else ests[METHODS[2]]
    ref_rel = relative_residual(w.targets, w.revisits) if w.revisits else float("nan")
    out = {}
    for name, z in ests.items():
        out[name] = {
            "latent_rmse": latent_rmse(z, w.targets),
            "endpoint_error": endpoint_error(z, w.targets),
            "rel": relative_residual(z, w.revisits) if w.revisits else float("nan"),
            "ref_rel": ref_rel,
        }
    return out


def run(
    quick: bool = False,
    seed: int = 0,
    say=None,
    *,
    settings: Settings | None = None,
    recording=None,
    checkpoint=None,
    max_test=-1,
    max_val=-1,
    data=None,
) -> dict:
    settings = settings or Settings()
    torch.set_num_threads(1)
    say = say or (lambda m: None)
    t0 = time.perf_counter()
    d = data or prepare(
        quick,
        seed,
        cache_dir=settings.cache_dir,
        recording=recording,
        checkpoint=checkpoint,
        say=say,
        max_test=max_test,
        max_val=max_val,
    )
    pred_sigma = transition_residual_sigma(d.model, d.train)
    obs_sigma, grid = select_obs_sigma(d.model, d.val, pred_sigma, seed=seed, say=say)
    wd = {"obs_sigma": obs_sigma, "pred_sigma": pred_sigma}
    say(
        f"pred sigma {pred_sigma:.4f} (train one-step RMS), obs sigma {obs_sigma:.4f} (val); {len(d.test)} test windows"
    )
    per = map_windows(window_metrics, [(d.model.path, w, wd) for w in d.test], workers=settings.workers)
    rows = []
    for name in METHODS:
        rm = np.array([p[name]["latent_rmse"] for p in per])
        ee = np.array([p[name]["endpoint_error"] for p in per])
        rel = np.array([p[name]["rel"] for p in per])
        ref = np.array([p[name]["ref_rel"] for p in per])
        has = np.isfinite(rel) & (ref > 0)
        red = float(1 - rel[has].sum() / ref[has].sum()) if has.any() else float("nan")
        nol = np.array([p[METHODS[2]]["rel"] for p in per])
        red_fg = float(1 - rel[has].sum() / nol[has].sum()) if has.any() else float("nan")
        rows.append(
            {
                "setting": "all observed",
                "method": name,
                "latent_rmse": float(rm.mean()),
                "endpoint_error": float(ee.mean()),
                "rel_residual": float(rel[has].mean()) if has.any() else float("nan"),
                "rel_reduction": red,
                "rel_reduction_vs_fg": red_fg,
                "windows": len(per),
                "windows_with_revisits": int(has.sum()),
            }
        )
    cfg = dict(d.config)
    cfg.update(
        {
            "pred_sigma": pred_sigma,
            "obs_sigma": obs_sigma,
            "obs_sigma_grid": grid,
            "loop_settings": [{"weight": w, "cauchy": c} for w, c in LOOP_SETTINGS],
            "seconds": time.perf_counter() - t0,
            "revisit_pairs_mean": float(np.mean([len(w.revisits) for w in d.test])),
        }
    )
    return {"rows": rows, "config": cfg}


def markdown(result: dict) -> str:
    pct = lambda v: None if v is None or v != v else f"{100 * v:.2f}%"
    rows = [
        dict(
            r,
            rel_reduction=None if r["method"] in METHODS[:3] else pct(r["rel_reduction"]),
            rel_reduction_vs_fg=None if r["method"] in METHODS[:3] else pct(r["rel_reduction_vs_fg"]),
        )
        for r in result["rows"]
    ]
    c = result["config"]
    return (
        f"## {TITLE}\n\n"
        + markdown_table(
            rows, ["method", "latent_rmse", "endpoint_error", "rel_residual", "rel_reduction", "rel_reduction_vs_fg"]
        )
        + f"\n\n{c['windows']['test']} held-out windows of {c['window_length']} frames (frameskip "
        f"{c['frameskip']}) from {c['recording']}; pred sigma {c['pred_sigma']:.4f}, obs sigma "
        f"{c['obs_sigma']:.4f} (validation). rel_residual: mean ||z_i - z_j|| over the "
        f"window's state-derived revisit pairs; rel_reduction: 1 - its sum over the targets' (E(o)); "
        f"rel_reduction_vs_fg: 1 - its sum over the no-loop graph's.\n"
    )
