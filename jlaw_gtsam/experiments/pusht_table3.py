"""Paper Table III on PushT: masked-latent state estimation and visual-outage imputation.

Masked: in each held-out window of 16 frames a random half of the visual
observations is hidden (`random_mask`, first frame kept). Methods: no loop;
learned loops (a loop-proposal model, `jlaw_gtsam.models.loops`, trained on
train-split pairs labelled from state by `find_state_revisits`, threshold by F1 on
validation pairs; it proposes pairs among the window's frames, scoring a hidden
frame by its no-loop estimate, i.e. a second pass after the no-loop solve); learned loops +
landmarks; state-derived loops + landmarks (oracle diagnostic). Landmarks
(the simpler scheme, documented in docs/pusht.md): each connected component
of a window's loop pairs (learned, or state-derived for the oracle row) is
one landmark variable m_k, tied to every member z_t by a Gaussian
``z_t - m_k`` factor and initialised at the members' mean; windows are solved
one by one, so a landmark is shared by the revisits of one window, not
across windows. (A cross-episode place map built from train states was tried
first and dropped: held-out episodes start from new random block poses, so
their states almost never come within the revisit tolerances of a train
place; `build_place_map` is kept for `jlaw smooth --landmarks`.) Metric:
latent RMSE over the hidden frames.

Outage: the last 6 frames of each window are hidden; only actions and
proprioception (agent xy and velocity) remain. Methods: no coupling; direct
proprio predictor z_t = h(s_t) on the outage frames; paired coupling
(`ProprioCouplingFactor` at every outage frame, h of the window's own proprio);
permuted coupling control (h of the proprio of a window from another test
episode). w_couple is chosen on validation windows by the paired advantage
over the permuted control (as the paper). **Calibrated coupling** (our row,
beside the paper's): the coupling's sigma per dimension is h's residual on the
validation windows inflated by its autocorrelation time
(`jlaw_gtsam.factors.calibration`), and its weight s (information x s, so
sigma / sqrt(s)) is chosen on validation by the outage error itself over a grid
that holds s = 0, no coupling: it can only be chosen where it helps there.
Metric: latent RMSE over the outage frames.

Robust terms use the paper's form (`jlaw_gtsam.factors.noise.robust_term`: weight outside the Cauchy
kernel, c on the raw latent distance; robust observations with c = 1). The masked rows are repeated for
the kernel ablation (c on the sigma_obs-whitened residual, and the earlier lambda-inside form), each with
its own (w, c) chosen on validation. Every weight is chosen on validation windows (validation episodes
only) over grids that grow while the choice sits at their edge (`jlaw_gtsam.pipelines.selection`);
test windows are only reported. 95 % intervals of paired differences come from a bootstrap over test
*episodes* (a cluster bootstrap: the overlapping windows of one episode are one unit).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from jlaw_gtsam.core.components import components_of_pairs
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.parallel import map_windows
from jlaw_gtsam.core.settings import Settings
from jlaw_gtsam.data.windows import outage_mask, random_mask
from jlaw_gtsam.eval.metrics import latent_rmse
from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.factors.calibration import calibrated_sigmas, choose_scale
from jlaw_gtsam.factors.noise import DEFAULT_CAUCHY, KERNELS
from jlaw_gtsam.models.loops import LoopModel, choose_threshold, fit_loop_model, precision_recall, propose_loops
from jlaw_gtsam.pipelines.places import LOOP_GAP, loop_pairs
from jlaw_gtsam.pipelines.pusht import (
    decode_proprio,
    load_model,
    prepare,
    pusht_weights,
    select_obs_sigma,
    solve_window,
    transition_residual_sigma,
)
from jlaw_gtsam.pipelines.selection import Axis, select
from jlaw_gtsam.pipelines.stats import bootstrap_ci, unit_count

TITLE = "PushT Table III: masked-latent state estimation and visual-outage imputation"
HIDE_PROB = 0.5
OUTAGE = 6
OBS_CAUCHY = DEFAULT_CAUCHY
#: validation grids (they grow while the choice sits at an edge): loop weight and Cauchy scale (raw), landmark
#: sigma as a multiple of sigma_obs, coupling weight
LOOP_WEIGHTS, LOOP_CAUCHY = (0.1, 1.0, 10.0, 100.0), (0.1, 0.5, 2.5)
LMK_FACTORS = (1.0, 3.0, 10.0, 30.0)
COUPLE_WEIGHTS = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
#: information multipliers of the calibrated coupling (0: no coupling)
CALIBRATED_SCALES = (0.0, 0.1, 0.3, 1.0, 3.0)
MASKED = ["No loop", "Learned loops", "Learned loops + landmarks", "GT-state loops + landmarks (oracle)"]
ABLATION_KERNELS = ("outside", "inside")
ABLATION = [f"ablation ({k}): {m}" for k in ABLATION_KERNELS for m in ("Learned loops", "Learned loops + landmarks")]
OUTAGE_METHODS = [
    "No coupling",
    "Direct proprio predictor",
    "Paired coupling",
    "Permuted coupling control",
    "Calibrated coupling",
]
#: the paper's Table III (latent RMSE)
PAPER = {
    ("Masked", "No loop"): 1.411,
    ("Masked", "Learned loops"): 1.407,
    ("Masked", "Learned loops + landmarks"): 1.395,
    ("Masked", "GT-state loops + landmarks (oracle)"): 1.363,
    ("Outage", "No coupling"): 1.551,
    ("Outage", "Direct proprio predictor"): 0.945,
    ("Outage", "Paired coupling"): 0.951,
    ("Outage", "Permuted coupling control"): 0.965,
}


# --------------------------------------------------------------------------- per-window workers


def masked_window(item) -> dict:
    """Masked-setting methods on one window. ``specs``: list of (name, loops, landmarks, overrides)."""
    ckpt, w, wd, mask, lm_dict, pmap, specs = item
    model = load_model(ckpt)
    lm = LoopModel.from_dict(lm_dict)
    hidden = ~mask
    base, _ = solve_window(model, w, mask, pusht_weights(**wd))
    guess = np.where(mask[:, None], w.targets, base)  # hidden frames: their no-loop estimate (two passes)
    learned = propose_loops(lm, guess, min_gap=LOOP_GAP)
    truth_usable = list(w.revisits)
    out = {"_loops": precision_recall(learned, truth_usable)}
    for name, loops, lmks, over in specs:
        if loops == "none" and lmks is None:
            z = base
        else:
            L = {"none": [], "learned": learned, "state": w.revisits}[loops]
            A = [] if lmks is None else components_of_pairs(w.revisits if lmks == "state" else learned)
            if not L and not A:
                z = base
            else:
                z = solve_window(model, w, mask, pusht_weights(**{**wd, **over}), loops=L, landmarks=A)[0]
        out[name] = latent_rmse(z, w.targets, hidden)
    return out


def outage_window(item) -> dict:
    """Outage methods on one window; ``calibrated`` (sigmas (D,), scales): the calibrated coupling at each
    information scale, ``calibrated@s`` (s = 0 is the no-coupling solve)."""
    ckpt, w, wd, outage, perm_proprio, couple_weights, *rest = item
    calibrated = rest[0] if rest else None
    model = load_model(ckpt)
    mask = outage_mask(w.length, outage)
    hid = ~mask
    out = {"No coupling": latent_rmse(solve_window(model, w, mask, pusht_weights(**wd))[0], w.targets, hid)}
    if calibrated is not None:
        sig, scales = calibrated
        for sc in scales:
            if sc <= 0:
                out[f"calibrated@{sc}"] = out["No coupling"]
                continue
            wts = replace(pusht_weights(**wd), couple_sigma=np.asarray(sig, float) / np.sqrt(sc))
            z = solve_window(model, w, mask, wts, coupling_proprio=w.proprio, coupling_steps=np.flatnonzero(hid))[0]
            out[f"calibrated@{sc}"] = latent_rmse(z, w.targets, hid)
    direct = np.where(mask[:, None], w.targets, decode_proprio(model, w.proprio))
    out["Direct proprio predictor"] = latent_rmse(direct, w.targets, hid)
    for cw in couple_weights:
        wts = pusht_weights(**{**wd, "couple_weight": cw})
        out[f"paired@{cw}"] = latent_rmse(
            solve_window(model, w, mask, wts, coupling_proprio=w.proprio, coupling_steps=np.flatnonzero(hid))[0],
            w.targets,
            hid,
        )
        out[f"permuted@{cw}"] = latent_rmse(
            solve_window(model, w, mask, wts, coupling_proprio=perm_proprio, coupling_steps=np.flatnonzero(hid))[0],
            w.targets,
            hid,
        )
    return out


def permuted_partner(windows) -> list[int]:
    """For each window, a window of another episode (deterministic: half-way round the list)."""
    n = len(windows)
    out = []
    for i, w in enumerate(windows):
        for s in range(n // 2, n // 2 + n):
            j = (i + s) % n
            if windows[j].episode != w.episode:
                out.append(j)
                break
        else:
            raise JlawError("the permuted coupling control needs windows from at least two episodes")
    return out


# --------------------------------------------------------------------------- the experiment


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

    def map_items(fn, items):
        return map_windows(fn, items, workers=settings.workers)

    ckpt = d.model.path
    val = d.val
    pred_sigma = transition_residual_sigma(d.model, d.train)
    obs_sigma, grid = select_obs_sigma(
        d.model, val, pred_sigma, hide_prob=HIDE_PROB, seed=seed, say=say, obs_cauchy=OBS_CAUCHY
    )
    wd = {"obs_sigma": obs_sigma, "pred_sigma": pred_sigma, "obs_cauchy": OBS_CAUCHY}

    # loop model (train pairs) and its threshold (val pairs)
    lm = fit_loop_model(*loop_pairs(d.train, seed=seed))
    vzi, vzj, vy = loop_pairs(d.val, seed=seed + 1)
    lm.threshold = choose_threshold(lm, vzi, vzj, vy)
    lmd = lm.to_dict()
    say(f"loop model: threshold {lm.threshold:.2f} (val F1)")

    # masked: loop (w, c) and landmark sigma chosen on validation, per kernel form
    vmask = random_mask((len(val), d.config["window_length"]), HIDE_PROB, seed=seed + 11)

    def masked_val(specs) -> list[float]:
        vper = map_items(masked_window, [(ckpt, w, wd, m, lmd, None, specs) for w, m in zip(val, vmask)])
        return [float(np.nanmean([p[sp[0]] for p in vper])) for sp in specs]

    chosen, selections = {}, {}
    for kernel in KERNELS:
        loop_sel = select(
            [Axis("loop_weight", LOOP_WEIGHTS, step=10.0, high=1e5), Axis("loop_cauchy", LOOP_CAUCHY, step=5.0)],
            lambda cs, k=kernel: masked_val(
                [(f"l{i}", "learned", None, {**c, "loop_kernel": k}) for i, c in enumerate(cs)]
            ),
            say=say,
        )
        loop_over = {**loop_sel.best, "loop_kernel": kernel}
        lmk_sel = select(
            [Axis("lmk_factor", LMK_FACTORS, step=3.0, high=1e5)],
            lambda cs, lo=loop_over: masked_val(
                [
                    (f"m{i}", "learned", "learned", {**lo, "lmk_sigma": c["lmk_factor"] * obs_sigma})
                    for i, c in enumerate(cs)
                ]
            ),
            say=say,
        )
        chosen[kernel] = (loop_over, {"lmk_sigma": lmk_sel.best["lmk_factor"] * obs_sigma})
        selections[kernel] = {"loops": loop_sel.as_dict(), "landmarks": lmk_sel.as_dict()}
        say(
            f"  val ({kernel}): loops w={loop_sel.best['loop_weight']:g} c={loop_sel.best['loop_cauchy']:g} "
            f"(RMSE {loop_sel.score:.4f}), landmark sigma {lmk_sel.best['lmk_factor']:g} x obs sigma "
            f"(RMSE {lmk_sel.score:.4f}); at edge: {loop_sel.at_edge + lmk_sel.at_edge or 'none'}"
        )
    loop_over, lmk_over = chosen["paper"]
    test_specs = [
        ("No loop", "none", None, {}),
        ("Learned loops", "learned", None, loop_over),
        ("Learned loops + landmarks", "learned", "learned", {**loop_over, **lmk_over}),
        ("GT-state loops + landmarks (oracle)", "state", "state", {**loop_over, **lmk_over}),
    ]
    for k in ABLATION_KERNELS:
        lo, mo = chosen[k]
        test_specs += [
            (f"ablation ({k}): Learned loops", "learned", None, lo),
            (f"ablation ({k}): Learned loops + landmarks", "learned", "learned", {**lo, **mo}),
        ]
    tmask = random_mask((len(d.test), d.config["window_length"]), HIDE_PROB, seed=seed + 23)
    say(f"masked: {len(d.test)} test windows")
    per = map_items(masked_window, [(ckpt, w, wd, m, lmd, None, test_specs) for w, m in zip(d.test, tmask)])
    units = np.array([w.episode for w in d.test])
    rows = []
    for name in MASKED + ABLATION:
        v = np.array([p[name] for p in per])
        rows.append(
            {
                "setting": "Masked",
                "method": name,
                "latent_rmse": float(np.nanmean(v)),
                "paper": PAPER.get(("Masked", name)),
                "windows": int(np.isfinite(v).sum()),
                "episodes": unit_count(units),
            }
        )
    tp = sum(p["_loops"]["tp"] for p in per)
    fp = sum(p["_loops"]["fp"] for p in per)
    fn = sum(p["_loops"]["fn"] for p in per)
    loop_stats = {"precision": tp / max(1, tp + fp), "recall": tp / max(1, tp + fn), "tp": tp, "fp": fp, "fn": fn}
    diffs = {}
    nol = np.array([p["No loop"] for p in per])
    for name in MASKED[1:] + ABLATION:
        diffs[f"{name} - No loop"] = bootstrap_ci(np.array([p[name] for p in per]) - nol, seed=seed, units=units)
    lll = np.array([p["Learned loops + landmarks"] for p in per])
    diffs["Learned loops + landmarks - Learned loops"] = bootstrap_ci(
        lll - np.array([p["Learned loops"] for p in per]), seed=seed, units=units
    )

    # outage: w_couple chosen on validation by the paired advantage over the permuted control (the paper's)
    vpart = permuted_partner(val)

    def outage_val(cs) -> list[float]:
        ws = tuple(c["couple_weight"] for c in cs)
        vout = map_items(outage_window, [(ckpt, w, wd, OUTAGE, val[j].proprio, ws) for w, j in zip(val, vpart)])
        return [float(np.mean([p[f"permuted@{cw}"] - p[f"paired@{cw}"] for p in vout])) for cw in ws]

    couple_sel = select(
        [Axis("couple_weight", COUPLE_WEIGHTS, step=3.0, high=1e5)], outage_val, minimize=False, say=say
    )
    cw = couple_sel.best["couple_weight"]
    say(f"  val paired advantage over permuted: best w={cw:g} ({couple_sel.score:.4f}); at edge: {couple_sel.at_edge}")
    # calibrated coupling: sigma from h's validation residuals, its scale chosen on validation (0 in the grid)
    cal = calibrated_sigmas([decode_proprio(d.model, w.proprio) - w.targets for w in val])
    vcal = map_items(
        outage_window,
        [(ckpt, w, wd, OUTAGE, val[j].proprio, (), (cal.sigmas, CALIBRATED_SCALES)) for w, j in zip(val, vpart)],
    )
    cal_val = {sc: float(np.mean([p[f"calibrated@{sc}"] for p in vcal])) for sc in CALIBRATED_SCALES}
    cal_json = {f"{sc:g}": v for sc, v in cal_val.items()}
    cal_scale = choose_scale(cal_val)
    say(
        f"  calibrated coupling: h's validation RMS {float(np.sqrt(np.mean(cal.rms**2))):.4f}, autocorrelation "
        f"{float(np.median(cal.tau)):.1f} frames (median); val outage RMSE by scale "
        + ", ".join(f"{sc:g}: {v:.4f}" for sc, v in cal_val.items())
        + f" -> {cal_scale:g}"
    )
    tpart = permuted_partner(d.test)
    say(f"outage: {len(d.test)} test windows, w_couple {cw:g}, calibrated scale {cal_scale:g}")
    out = map_items(
        outage_window,
        [(ckpt, w, wd, OUTAGE, d.test[j].proprio, (cw,), (cal.sigmas, (cal_scale,))) for w, j in zip(d.test, tpart)],
    )
    vals = {
        "No coupling": np.array([p["No coupling"] for p in out]),
        "Direct proprio predictor": np.array([p["Direct proprio predictor"] for p in out]),
        "Paired coupling": np.array([p[f"paired@{cw}"] for p in out]),
        "Permuted coupling control": np.array([p[f"permuted@{cw}"] for p in out]),
        "Calibrated coupling": np.array([p[f"calibrated@{cal_scale}"] for p in out]),
    }
    for name in OUTAGE_METHODS:
        rows.append(
            {
                "setting": "Outage",
                "method": name,
                "latent_rmse": float(vals[name].mean()),
                "paper": PAPER.get(("Outage", name)),
                "windows": len(out),
                "episodes": unit_count(units),
            }
        )
    for other in ("No coupling", "Permuted coupling control", "Direct proprio predictor"):
        diffs[f"Paired coupling - {other}"] = bootstrap_ci(
            vals["Paired coupling"] - vals[other], seed=seed, units=units
        )
    diffs["Calibrated coupling - No coupling"] = bootstrap_ci(
        vals["Calibrated coupling"] - vals["No coupling"], seed=seed, units=units
    )
    cfg = dict(d.config)
    cfg.update(
        {
            "pred_sigma": pred_sigma,
            "obs_sigma": obs_sigma,
            "obs_cauchy": OBS_CAUCHY,
            "obs_sigma_grid": grid,
            "hide_prob": HIDE_PROB,
            "outage": OUTAGE,
            "loop_model": {"threshold": lm.threshold, "test": loop_stats},
            "selections": {
                **selections,
                "couple_weight": couple_sel.as_dict(),
                "calibrated_scale": {"grid": list(CALIBRATED_SCALES), "val_rmse": cal_json, "chosen": cal_scale},
            },
            "calibrated_coupling": cal.as_dict(),
            "selected": {
                "loop_weight": loop_over["loop_weight"],
                "loop_cauchy": loop_over["loop_cauchy"],
                "lmk_sigma": lmk_over["lmk_sigma"],
                "couple_weight": cw,
                "calibrated_scale": cal_scale,
                "ablation": {k: {**chosen[k][0], **chosen[k][1]} for k in ABLATION_KERNELS},
            },
            "paired_differences": {k: {"mean": m, "ci95": [lo, hi]} for k, (m, lo, hi) in diffs.items()},
            "intervals": "95 % percentile bootstrap over test episodes (cluster bootstrap), 2000 draws",
            "seconds": time.perf_counter() - t0,
            "paper": {f"{a} / {b}": v for (a, b), v in PAPER.items()},
        }
    )
    return {"rows": rows, "config": cfg}


def markdown(result: dict) -> str:
    c = result["config"]
    lines = [
        f"## {TITLE}\n",
        markdown_table(result["rows"], ["setting", "method", "latent_rmse", "paper", "windows"]),
        "",
    ]
    lines.append(
        "Paired differences (test, mean and 95 % interval from a bootstrap over test episodes; negative = lower "
        "RMSE):\n"
    )
    lines.append("| difference | mean | 95 % CI |\n|---|---|---|")
    for k, v in c["paired_differences"].items():
        lines.append(f"| {k} | {v['mean']:.4f} | [{v['ci95'][0]:.4f}, {v['ci95'][1]:.4f}] |")
    t = c["loop_model"]["test"]
    s = c["selected"]
    edges = {
        f"{k}/{part}": sel["at_edge"]
        for k, v in c["selections"].items()
        if k not in ("couple_weight", "calibrated_scale")
        for part, sel in v.items()
        if sel["at_edge"]
    }
    if c["selections"]["couple_weight"]["at_edge"]:
        edges["couple_weight"] = c["selections"]["couple_weight"]["at_edge"]
    lines.append(
        "\nLearned loops on test (all frame pairs, hidden frames by their no-loop estimate, vs state-derived "
        f"revisits): precision "
        f"{t['precision']:.3f}, recall {t['recall']:.3f} (tp {t['tp']}, fp {t['fp']}, fn {t['fn']}; "
        f"threshold {c['loop_model']['threshold']:.2f}). Selected on validation: loop w={s['loop_weight']:g}, "
        f"c={s['loop_cauchy']:g} (paper form, raw), landmark sigma {s['lmk_sigma']:.4f}, "
        f"w_couple={s['couple_weight']:g}, calibrated coupling scale {s.get('calibrated_scale', 1.0):g}; choices "
        "still at a grid edge after growing it: "
        f"{edges or 'none'}. {c['windows']['test']} test windows from {result['rows'][0]['episodes']} test "
        f"episodes of {c['recording']}; hide prob {c['hide_prob']}, outage {c['outage']} of "
        f"{c['window_length']} frames. paper: the paper's Table III.\n"
    )
    return "\n".join(lines)
