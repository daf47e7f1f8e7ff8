"""Paper Table I on PushT: open-loop rollout vs factor-graph correction, with state-derived revisit loops.

Windows of 16 frames (frameskip 5) from held-out PushT episodes, every frame
observed (targets E(o_t) from the frozen encoder of the shipped checkpoint).
Methods: one-step prediction from observed inputs, open-loop rollout from
E(o_0), the latent factor graph (observations + transitions) without loops,
and with the state-derived revisit pairs of the window as Cauchy-robust loop
factors at the paper's two settings (w = 20, c = 0.5 and w = 0.1, c = 0.1), in
the paper's form ``w ρ_c(‖z_i − z_j‖²)`` (weight outside the kernel, c on the
raw latent distance; `jlaw_gtsam.factors.noise.robust_term`), plus a diagnostic
row with a plain Gaussian loop of weight 20, and the **kernel ablation**: the
same two settings with the weight outside but c on the residual whitened by
sigma_obs (``"outside"``), and with GTSAM's convention, weight inside the kernel
and c on the term-whitened norm (``"inside"``, this package's earlier
parameterisation). Observations are Cauchy-robust in the paper's form (c = 1 on
the raw residual). The transition sigma is the RMS one-step residual on train
windows; the observation sigma is chosen on validation windows (least masked
RMSE, over a grid that grows while the choice sits at its edge). Metrics
against the targets: latent RMSE, endpoint error, and the relative-revisit
residual ``mean ||z_i - z_j||`` over the window's revisit pairs divided by the
targets' (reduction = 1 - ratio, over windows with at least one pair), with
95 % intervals from a bootstrap over test *episodes* (windows of one episode
overlap, so they are not independent units).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from jlaw_gtsam.core.parallel import map_windows
from jlaw_gtsam.core.settings import Settings
from jlaw_gtsam.eval.metrics import endpoint_error, latent_rmse, relative_residual
from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.factors.noise import DEFAULT_CAUCHY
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
from jlaw_gtsam.pipelines.stats import bootstrap_ci, bootstrap_reduction_ci, unit_count

TITLE = "PushT Table I: latent-rollout correction with state-derived revisit loops"
OBS_CAUCHY = DEFAULT_CAUCHY  # robust observations (paper form: c on the raw residual)
#: (name, loop weight, Cauchy scale or None for Gaussian, kernel form); the first three are the paper's rows
LOOP_ROWS = (
    ("FG, GT-state revisits (w=20, c=0.5)", 20.0, 0.5, "paper"),
    ("FG, GT-state revisits (w=0.1, c=0.1)", 0.1, 0.1, "paper"),
    ("FG, GT-state revisits (w=20, Gaussian; diagnostic)", 20.0, None, "paper"),
    ("ablation: (w=20, c=0.5), c on r/sigma_obs (lambda outside rho)", 20.0, 0.5, "outside"),
    ("ablation: (w=0.1, c=0.1), c on r/sigma_obs (lambda outside rho)", 0.1, 0.1, "outside"),
    ("ablation: (w=20, c=0.5), lambda inside rho (earlier form)", 20.0, 0.5, "inside"),
    ("ablation: (w=0.1, c=0.1), lambda inside rho (earlier form)", 0.1, 0.1, "inside"),
)
BASE_METHODS = ["one-step prediction", "open-loop rollout", "FG, no loop factor"]
METHODS = BASE_METHODS + [r[0] for r in LOOP_ROWS]
KERNEL_LABELS = {"paper": "paper form", "outside": "lambda outside, c whitened", "inside": "earlier (lambda inside)"}
#: the paper's Table I (latent RMSE, endpoint error, relative reduction)
PAPER = {
    "open-loop rollout": {"latent_rmse": 1.401, "endpoint_error": 21.764},
    "FG, no loop factor": {"latent_rmse": 0.033, "endpoint_error": 0.445},
    "FG, GT-state revisits (w=20, c=0.5)": {"latent_rmse": 0.031, "endpoint_error": 0.443, "rel_reduction": 0.9993},
    "FG, GT-state revisits (w=0.1, c=0.1)": {"latent_rmse": 0.032, "endpoint_error": 0.438, "rel_reduction": 0.9791},
}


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
    for name, lw, c, kernel in LOOP_ROWS:
        wts = pusht_weights(**{**wd, "loop_weight": lw, "loop_cauchy": c, "loop_kernel": kernel})
        ests[name] = solve_window(model, w, obs, wts, loops=w.revisits)[0] if w.revisits else ests[BASE_METHODS[2]]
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
    obs_sigma, grid = select_obs_sigma(d.model, d.val, pred_sigma, seed=seed, say=say, obs_cauchy=OBS_CAUCHY)
    wd = {"obs_sigma": obs_sigma, "pred_sigma": pred_sigma, "obs_cauchy": OBS_CAUCHY}
    say(
        f"pred sigma {pred_sigma:.4f} (train one-step RMS), obs sigma {obs_sigma:.4f} (val); {len(d.test)} test windows"
    )
    per = map_windows(window_metrics, [(d.model.path, w, wd) for w in d.test], workers=settings.workers)
    units = np.array([w.episode for w in d.test])
    fg = BASE_METHODS[2]
    nol = np.array([p[fg]["rel"] for p in per])
    fg_rmse = np.array([p[fg]["latent_rmse"] for p in per])
    kernels = {r[0]: (r[3], r[1], r[2]) for r in LOOP_ROWS}
    rows = []
    for name in METHODS:
        rm = np.array([p[name]["latent_rmse"] for p in per])
        ee = np.array([p[name]["endpoint_error"] for p in per])
        rel = np.array([p[name]["rel"] for p in per])
        ref = np.array([p[name]["ref_rel"] for p in per])
        has = np.isfinite(rel) & (ref > 0)
        red, red_lo, red_hi = bootstrap_reduction_ci(rel[has], ref[has], units[has], seed=seed)
        red_fg, fg_lo, fg_hi = bootstrap_reduction_ci(rel[has], nol[has], units[has], seed=seed)
        dm, dlo, dhi = bootstrap_ci(rm - fg_rmse, seed=seed, units=units)
        kernel, lw, c = kernels.get(name, (None, None, None))
        rows.append(
            {
                "setting": "all observed",
                "method": name,
                "kernel": kernel,
                "loop_weight": lw,
                "loop_cauchy": c,
                "latent_rmse": float(rm.mean()),
                "endpoint_error": float(ee.mean()),
                "rel_residual": float(rel[has].mean()) if has.any() else float("nan"),
                "rel_reduction": red,
                "rel_reduction_ci95": [red_lo, red_hi],
                "rel_reduction_vs_fg": red_fg,
                "rel_reduction_vs_fg_ci95": [fg_lo, fg_hi],
                "rmse_minus_fg": dm,
                "rmse_minus_fg_ci95": [dlo, dhi],
                "windows": len(per),
                "windows_with_revisits": int(has.sum()),
                "episodes": unit_count(units),
            }
        )
    cfg = dict(d.config)
    cfg.update(
        {
            "pred_sigma": pred_sigma,
            "obs_sigma": obs_sigma,
            "obs_cauchy": OBS_CAUCHY,
            "obs_sigma_grid": grid,
            "loop_rows": [{"method": n, "weight": w, "cauchy": c, "kernel": k} for n, w, c, k in LOOP_ROWS],
            "seconds": time.perf_counter() - t0,
            "revisit_pairs_mean": float(np.mean([len(w.revisits) for w in d.test])),
            "intervals": "95 % percentile bootstrap over test episodes (cluster bootstrap), 2000 draws",
            "paper": PAPER,
        }
    )
    return {"rows": rows, "config": cfg}


def _pct(v) -> str | None:
    return None if v is None or v != v else f"{100 * v:.2f}%"


def _ci(lo, hi, pct=False) -> str:
    if lo != lo or hi != hi:
        return "-"
    return f"[{100 * lo:.1f}, {100 * hi:.1f}]%" if pct else f"[{lo:.4f}, {hi:.4f}]"


def markdown(result: dict) -> str:
    rows = []
    for r in result["rows"]:
        loop = r["method"] not in BASE_METHODS
        rows.append(
            dict(
                r,
                rel_reduction=_pct(r["rel_reduction"]) if loop else None,
                rel_reduction_ci=_ci(*r["rel_reduction_ci95"], pct=True) if loop else None,
                rel_reduction_vs_fg=_pct(r["rel_reduction_vs_fg"]) if loop else None,
                rmse_minus_fg=f"{r['rmse_minus_fg']:+.4f} {_ci(*r['rmse_minus_fg_ci95'])}" if loop else None,
            )
        )
    c = result["config"]
    return (
        f"## {TITLE}\n\n"
        + markdown_table(
            rows,
            [
                "method",
                "latent_rmse",
                "endpoint_error",
                "rel_residual",
                "rel_reduction",
                "rel_reduction_ci",
                "rel_reduction_vs_fg",
                "rmse_minus_fg",
            ],
        )
        + f"\n\n{c['windows']['test']} held-out windows of {c['window_length']} frames (frameskip "
        f"{c['frameskip']}) from {rows[0]['episodes']} test episodes of {c['recording']}; pred sigma "
        f"{c['pred_sigma']:.4f}, obs sigma {c['obs_sigma']:.4f} (validation), robust observations (c = "
        f"{c['obs_cauchy']:g}, raw). rel_residual: mean ||z_i - z_j|| over the window's state-derived revisit "
        "pairs; rel_reduction: 1 - its sum over the targets' (E(o)), with a 95 % interval from a bootstrap over "
        "test episodes; rel_reduction_vs_fg: 1 - its sum over the no-loop graph's; rmse_minus_fg: latent RMSE "
        "minus the no-loop graph's, episode-bootstrap interval. Loop rows use the paper's form "
        "w rho_c(||z_i - z_j||^2), c on the raw distance, unless marked ablation.\n"
    )
