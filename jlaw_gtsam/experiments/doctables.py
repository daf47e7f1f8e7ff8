"""The tables of docs/*.md, generated from the committed results in docs/results/NAME.json.

A generated table sits in a docs file between two markers::

    <!-- table: pusht-table1:main -->
    ...
    <!-- /table -->

`update_docs` re-renders every such block from the JSON the experiment wrote (``jlaw experiment NAME -o
docs/results``), and with ``check=True`` only reports the blocks that differ; `jlaw docs` runs it and
``tests/test_docs_tables.py`` fails when a table and its JSON disagree. Each table puts the paper's number
beside ours where the paper has one, and the ``:orderings`` tables say, claim by claim, whether the paper's
ordering reproduces here, by a rule written in the table.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.pipelines.stats import bootstrap_ci

BLOCK = re.compile(r"(<!-- table: (?P<key>[\w.:+/-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)
RESULTS = Path("docs") / "results"


# ---------------------------------------------------------------- formatting


def num(v, nd: int = 3) -> str:
    """A number for a table: '-' for missing, NaN or None; scientific for very large values."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    v = float(v)
    if abs(v) >= 1e3:
        return f"{v:.3g}"
    return f"{v:.{nd}f}"


def sgn(v, nd: int = 4) -> str:
    """A signed difference: fixed point, or two significant digits when it would print as +0.0000."""
    if v is None or not math.isfinite(float(v)):
        return "-"
    v = float(v)
    if v != 0 and abs(v) < 0.5 * 10**-nd:
        return f"{v:+.1e}"
    if abs(v) >= 1e4:
        return f"{v:+.3g}"
    return f"{v:+.{nd}f}"


def pct(v, nd: int = 1) -> str:
    return "-" if v is None or not math.isfinite(float(v)) else f"{100 * float(v):.{nd}f} %"


def ci(lo, hi, nd: int = 4, as_pct: bool = False) -> str:
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return "-"
    if as_pct:
        return f"[{100 * lo:.1f}, {100 * hi:.1f}] %"
    return f"[{sgn(lo, nd)}, {sgn(hi, nd)}]"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def verdict(
    paper_sign: float, mean: float, lo: float | None = None, hi: float | None = None, scale=None, paper_rel=None
) -> str:
    """Whether a paired difference has the paper's sign: with an interval, 'reproduces' needs it to exclude 0.

    ``scale`` (the size of the compared values) makes tiny differences "no material difference": below a
    tenth of the paper's own relative effect ``paper_rel`` (difference / value) when it is given, else below
    1 % of the values."""
    if mean is None or not math.isfinite(mean):
        return "not measured"
    if scale is not None and math.isfinite(scale) and scale != 0:
        if paper_rel is not None and math.isfinite(paper_rel) and paper_rel != 0:
            if abs(mean / scale) < 0.1 * abs(paper_rel):
                return "no material difference (< 1/10 of the paper's relative effect)"
        elif abs(mean) < 0.01 * abs(scale):
            return "no material difference (|mean| < 1 % of the values)"
    same = np.sign(mean) == np.sign(paper_sign)
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)):
        return "reproduces (means)" if same else "does not reproduce (means)"
    excludes = lo > 0 or hi < 0
    if same and excludes:
        return "reproduces"
    if same:
        return "same sign, interval includes 0 (not resolved)"
    return "does not reproduce (opposite sign" + (", interval excludes 0)" if excludes else ")")


def run_line(c: dict) -> str:
    bits = []
    if "recording" in c:
        bits.append(f"recording `{c['recording']}`")
    if "checkpoint" in c:
        bits.append(f"checkpoint `{c['checkpoint']}`")
    if "scene_root" in c:
        bits.append(f"scenes `{Path(c['scene_root']).name}`")
    bits.append("quick run" if c.get("quick") else "full run")
    w = c.get("windows")
    if isinstance(w, dict) and "test" in w and "val" in w:
        bits.append(f"{w['test']} test / {w['val']} validation windows")
    if (
        "seconds" in c and "scene_root" not in c
    ):  # WildGS tables read a per-window cache: their seconds are not the run's
        bits.append(f"{c['seconds']:.0f} s")
    return "Source: " + ", ".join(bits) + "."


# ---------------------------------------------------------------- PushT Table I


def _t1_rows(res: dict) -> dict:
    return {r["method"]: r for r in res["rows"]}


def pusht_table1_main(res: dict) -> str:
    rows = _t1_rows(res)
    paper = res["config"].get("paper", {})
    out = []
    for name in (
        "one-step prediction",
        "open-loop rollout",
        "FG, no loop factor",
        "FG, GT-state revisits (w=20, c=0.5)",
        "FG, GT-state revisits (w=0.1, c=0.1)",
        "FG, GT-state revisits (w=20, Gaussian; diagnostic)",
    ):
        r, p = rows[name], paper.get(name, {})
        loop = r.get("kernel") is not None
        out.append(
            [
                name,
                num(p.get("latent_rmse")),
                num(r["latent_rmse"], 4),
                num(p.get("endpoint_error")),
                num(r["endpoint_error"], 4),
                pct(p.get("rel_reduction"), 2) if p.get("rel_reduction") is not None else "-",
                (f"{pct(r['rel_reduction'])} {ci(*r['rel_reduction_ci95'], as_pct=True)}" if loop else "-"),
            ]
        )
    c = res["config"]
    head = [
        "method",
        "paper RMSE",
        "ours RMSE",
        "paper end.",
        "ours end.",
        "paper rel. red.",
        "ours rel. red. [95 % CI]",
    ]
    return (
        table(head, out)
        + f"\n\n{c['windows']['test']} test windows from {rows['FG, no loop factor']['episodes']} held-out episodes; "
        f"sigma_pred {c['pred_sigma']:.4f}, sigma_obs {c['obs_sigma']:.4f}. Loops in the paper's form "
        "w ρ_c(‖z_i − z_j‖²), c on the raw latent distance. Intervals: bootstrap over test episodes. " + run_line(c)
    )


def pusht_table1_ablation(res: dict) -> str:
    out = []
    for r in res["rows"]:
        if r.get("kernel") is None or r.get("loop_cauchy") is None:
            continue
        out.append(
            [
                f"w={r['loop_weight']:g}, c={r['loop_cauchy']:g}",
                {
                    "paper": "paper: λ ρ_c(‖r‖²), c raw",
                    "outside": "λ outside, c on r/σ_obs",
                    "inside": "earlier: λ inside",
                }[r["kernel"]],
                f"{pct(r['rel_reduction'])} {ci(*r['rel_reduction_ci95'], as_pct=True)}",
                f"{pct(r['rel_reduction_vs_fg'])} {ci(*r['rel_reduction_vs_fg_ci95'], as_pct=True)}",
                num(r["latent_rmse"], 4),
                f"{sgn(r['rmse_minus_fg'])} {ci(*r['rmse_minus_fg_ci95'])}",
            ]
        )
    out.sort(key=lambda x: (x[0], x[1]))
    head = ["loops", "kernel form", "rel. reduction vs E(o)", "vs no-loop graph", "latent RMSE", "Δ RMSE vs no loop"]
    return table(head, out) + "\n\n" + run_line(res["config"])


def pusht_table1_orderings(res: dict) -> str:
    rows = _t1_rows(res)
    fg, ol = rows["FG, no loop factor"], rows["open-loop rollout"]
    out = [
        [
            "FG (no loop) below open-loop, latent RMSE",
            "0.033 < 1.401",
            f"{fg['latent_rmse']:.4f} < {ol['latent_rmse']:.4f}",
            "reproduces" if fg["latent_rmse"] < ol["latent_rmse"] else "does not reproduce",
        ]
    ]
    for name, paper in (
        ("FG, GT-state revisits (w=20, c=0.5)", 0.9993),
        ("FG, GT-state revisits (w=0.1, c=0.1)", 0.9791),
    ):
        r = rows[name]
        lo = r["rel_reduction_ci95"][0]
        out.append(
            [
                f"{name[len('FG, GT-state revisits ') :]}: loops remove most of the revisit residual (> 50 %)",
                pct(paper, 2),
                f"{pct(r['rel_reduction'])} {ci(*r['rel_reduction_ci95'], as_pct=True)}",
                "reproduces" if lo == lo and lo > 0.5 else "does not reproduce",
            ]
        )
        p_rmse = {"(w=20, c=0.5)": 0.031, "(w=0.1, c=0.1)": 0.032}[name[len("FG, GT-state revisits ") :]]
        out.append(
            [
                f"{name[len('FG, GT-state revisits ') :]}: pointwise error kept (latent RMSE − no-loop's ≤ 0)",
                f"{p_rmse - 0.033:+.3f} ({p_rmse} vs 0.033)",
                f"{sgn(r['rmse_minus_fg'])} {ci(*r['rmse_minus_fg_ci95'])}",
                verdict(
                    -1,
                    r["rmse_minus_fg"],
                    *r["rmse_minus_fg_ci95"],
                    scale=fg["latent_rmse"],
                    paper_rel=(p_rmse - 0.033) / 0.033,
                ),
            ]
        )
    return table(["paper's claim", "paper", "ours", "here"], out)


# ---------------------------------------------------------------- PushT Table III


def pusht_table3_main(res: dict) -> str:
    out = []
    for r in res["rows"]:
        if r["method"].startswith("ablation"):
            continue
        out.append([r["setting"], r["method"], num(r.get("paper")), num(r["latent_rmse"], 4), str(r["windows"])])
    c = res["config"]
    s = c["selected"]
    return (
        table(["setting", "method", "paper", "ours", "windows"], out)
        + f"\n\nLatent RMSE over hidden frames. Selected on validation episodes: loops w={s['loop_weight']:g}, "
        f"c={s['loop_cauchy']:g} (paper form, raw), landmark sigma {s['lmk_sigma']:.4f}, "
        f"w_couple={s['couple_weight']:g}"
        + (f", calibrated coupling scale {s['calibrated_scale']:g}" if "calibrated_scale" in s else "")
        + ". "
        + run_line(c)
    )


def _paper_values(paper: dict, a: str, b: str) -> tuple[float | None, float | None]:
    pa = paper.get(f"Masked / {a}", paper.get(f"Outage / {a}"))
    pb = paper.get(f"Masked / {b}", paper.get(f"Outage / {b}"))
    return pa, pb


def _scale(res: dict, method: str) -> float | None:
    vals = [r["latent_rmse"] for r in res["rows"] if r["method"] == method]
    return vals[0] if vals else None


def pusht_table3_differences(res: dict) -> str:
    c = res["config"]
    paper = c.get("paper", {})
    out = []
    for k, v in c["paired_differences"].items():
        if k.startswith("ablation"):
            continue
        a, b = k.split(" - ", 1)
        pa, pb = _paper_values(paper, a, b)
        pd = None if pa is None or pb is None else pa - pb
        out.append(
            [
                k,
                "-" if pd is None else f"{pd:+.3f}",
                sgn(v["mean"]),
                ci(*v["ci95"]),
                "-" if pd is None else verdict(pd, v["mean"], *v["ci95"], scale=_scale(res, b), paper_rel=pd / pb),
            ]
        )
    return (
        table(["difference (latent RMSE)", "paper", "ours", "95 % CI (test episodes)", "ordering here"], out)
        + "\n\nNegative = the first method has the lower RMSE. 'reproduces': our mean has the paper's sign and the "
        "episode-bootstrap interval excludes 0."
    )


def pusht_table3_ablation(res: dict) -> str:
    c = res["config"]
    rows = {r["method"]: r for r in res["rows"]}
    sel = c["selected"]
    out = []
    for kernel, label in (
        ("paper", "paper: λ ρ_c(‖r‖²), c raw"),
        ("outside", "λ outside, c on r/σ_obs"),
        ("inside", "earlier: λ inside"),
    ):
        prefix = "" if kernel == "paper" else f"ablation ({kernel}): "
        chosen = sel if kernel == "paper" else sel["ablation"][kernel]
        for m in ("Learned loops", "Learned loops + landmarks"):
            d = c["paired_differences"][f"{prefix}{m} - No loop"]
            out.append(
                [
                    label,
                    m,
                    f"w={chosen['loop_weight']:g}, c={chosen['loop_cauchy']:g}",
                    num(rows[prefix + m]["latent_rmse"], 4),
                    f"{sgn(d['mean'])} {ci(*d['ci95'])}",
                ]
            )
    return table(["kernel form", "method", "selected (val)", "latent RMSE", "minus No loop [95 % CI]"], out)


# ---------------------------------------------------------------- WildGS


def _summary(res: dict) -> dict:
    return {(s["H"], s["method"]): s for s in res["summary"]}


def _pm(s: dict | None, key: str, nd: int = 3) -> str:
    if s is None or key not in s:
        return "-"
    sd = s.get(key + "_std")
    return num(s[key], nd) + ("" if sd is None else f" ± {num(sd, nd)}")


def _per_window(res: dict, method: str, key: str) -> dict:
    return {(r["scene"], r["H"]): r[key] for r in res["rows"] if r["method"] == method and key in r}


def _paired(res: dict, a: str, b: str, key: str, seed: int = 0) -> tuple[float, float, float, int, int, float]:
    """mean of a - b over (scene, H) windows, its bootstrap interval over scenes, wins of a, windows, mean of b."""
    ra, rb = _per_window(res, a, key), _per_window(res, b, key)
    common = sorted(set(ra) & set(rb))
    if not common:
        return float("nan"), float("nan"), float("nan"), 0, 0, float("nan")
    d = np.array([ra[k] - rb[k] for k in common])
    m, lo, hi = bootstrap_ci(d, seed=seed, units=[k[0] for k in common])
    return m, lo, hi, int((d < 0).sum()), len(d), float(np.mean([rb[k] for k in common]))


def wildgs_table2_main(res: dict) -> str:
    s = _summary(res)
    out = []
    for H in res["config"]["horizons"]:
        ol, fg, lp = s.get((H, "open-loop")), s.get((H, "latent-fg")), s.get((H, "latent-fg+loops"))
        out.append(
            [
                str(H),
                num(lp.get("loops"), 1) if lp else "-",
                _pm(ol, "latent_rmse"),
                _pm(fg, "latent_rmse"),
                _pm(lp, "latent_rmse"),
                _pm(ol, "endpoint_error", 2),
                _pm(fg, "endpoint_error", 2),
                _pm(lp, "endpoint_error", 2),
            ]
        )
    out.append(["paper (mean over 4 scenes, H not stated)", "-", "0.31", "0.09", "-", "2.52", "0.95", "-"])
    head = [
        "H",
        "loops",
        "open-loop RMSE",
        "latent FG RMSE",
        "FG + loops RMSE",
        "open-loop end.",
        "FG end.",
        "FG + loops end.",
    ]
    return (
        table(head, out) + "\n\nMean ± std over test scenes; latent RMSE over hidden frames. " + run_line(res["config"])
    )


def wildgs_table2_orderings(res: dict) -> str:
    out = []
    for key, label, paper in (
        ("latent_rmse", "latent RMSE", "0.09 < 0.31"),
        ("endpoint_error", "endpoint error", "0.95 < 2.52"),
    ):
        m, lo, hi, wins, n, sc = _paired(res, "latent-fg", "open-loop", key)
        out.append(
            [
                f"latent-only FG below open-loop, {label}",
                paper,
                f"{sgn(m, 3)} {ci(lo, hi, 3)}; lower in {wins} of {n} windows",
                verdict(-1, m, lo, hi, scale=sc),
            ]
        )
    m, lo, hi, wins, n, sc = _paired(res, "latent-fg+loops", "latent-fg", "latent_rmse")
    out.append(
        [
            "latent loops lower the latent-only FG's RMSE (windows with revisits only differ)",
            "- (not in the paper's table)",
            f"{num(m, 3)} {ci(lo, hi, 3)}; lower in {wins} of {n} windows",
            verdict(-1, m, lo, hi, scale=sc),
        ]
    )
    return (
        table(["claim (Table II)", "paper", "ours: first − second [95 % CI over scenes]", "here"], out)
        + "\n\nPer (scene, H) window differences; intervals from a bootstrap over the 4 test scenes."
    )


PAPER_TABLE4 = {
    48: (2.25, 2.11, 2.43),
    96: (2.35, 2.61, 2.85),
    192: (2.47, 2.31, 2.51),
    384: (2.66, 2.51, 2.32),
    512: (3.11, 2.33, 2.33),
}
PAPER_TABLE4_MEAN = (2.568, 2.374, 2.488)


def wildgs_table4_main(res: dict) -> str:
    s = _summary(res)
    mean = {m["method"]: m["endpoint_error"] for m in res.get("mean_over_H", [])}
    out = []
    ours = ("pose-only", "alternating", "open-loop")
    extra = ("alternating/heldout-sigma", "alternating/scene-h-oracle")
    for H in res["config"]["horizons"]:
        p = PAPER_TABLE4.get(H, (None,) * 3)
        row = [str(H)]
        for k, m in enumerate(ours):
            row += [num(p[k], 2), num(s.get((H, m), {}).get("endpoint_error"), 2)]
        row += [num(s.get((H, m), {}).get("endpoint_error"), 2) for m in extra]
        out.append(row)
    row = ["mean over H"]
    for k, m in enumerate(ours):
        row += [num(PAPER_TABLE4_MEAN[k], 3), num(mean.get(m), 3)]
    row += [num(mean.get(m), 3) for m in extra]
    out.append(row)
    head = [
        "H",
        "pose-only (paper)",
        "pose-only (ours)",
        "J-LAW alt. (paper)",
        "J-LAW alt. (ours)",
        "open-loop (paper)",
        "open-loop (ours)",
        "J-LAW alt., held-out sigma",
        "oracle: J-LAW alt., h fit on the window's GT poses",
    ]
    return (
        table(head, out)
        + "\n\nEndpoint latent error ‖z_T − z*_T‖, mean over test scenes. The oracle column uses ground-truth poses "
        "of the test window and is not a deployable method. " + run_line(res["config"])
    )


def wildgs_table4_orderings(res: dict) -> str:
    mean = {m["method"]: m["endpoint_error"] for m in res.get("mean_over_H", [])}
    s = _summary(res)
    trio = ("pose-only", "alternating", "open-loop")
    out = []
    best = min(trio, key=lambda m: mean.get(m, math.inf))
    out.append(
        [
            "J-LAW alt. has the lowest mean endpoint drift over H",
            "2.374 < 2.488 (open-loop) < 2.568 (pose-only)",
            ", ".join(f"{m} {num(mean.get(m), 3)}" for m in trio),
            "reproduces" if best == "alternating" else f"does not reproduce (lowest: {best})",
        ]
    )
    lows = []
    for H in res["config"]["horizons"]:
        vals = {m: s.get((H, m), {}).get("endpoint_error", math.inf) for m in trio}
        lows.append(f"{H}: {min(vals, key=vals.get)}")
    out.append(
        [
            "the ordering varies with H (J-LAW lowest at H = 48, 192, 512)",
            "48, 192, 512",
            "; ".join(lows),
            "see the lowest method per H",
        ]
    )
    for other in ("pose-only", "open-loop"):
        m, lo, hi, wins, n, sc = _paired(res, "alternating", other, "endpoint_error")
        out.append(
            [
                f"J-LAW alt. − {other}, endpoint error per window",
                "negative on average",
                f"{sgn(m, 3)} {ci(lo, hi, 3)}; lower in {wins} of {n} windows",
                verdict(-1, m, lo, hi, scale=sc),
            ]
        )
    return (
        table(["paper's claim (Table IV)", "paper", "ours", "here"], out)
        + "\n\nIntervals: bootstrap over the test scenes (4 units: read them as rough)."
    )


FIG2 = (
    ("joint", "joint LM"),
    ("joint-lbfgs", "joint L-BFGS"),
    ("alternating", "alt. (LM blocks)"),
    ("alternating-lbfgs", "alt. (L-BFGS blocks)"),
    ("alternating+irls", "alt.+IRLS (LM)"),
    ("alternating+irls-lbfgs", "alt.+IRLS (L-BFGS)"),
    ("alternating/scene-h-oracle", "oracle: alt., h fit on GT poses"),
)


def wildgs_fig2_main(res: dict) -> str:
    s = _summary(res)
    out = []
    for H in res["config"]["horizons"]:
        row = [str(H)]
        for m, _ in FIG2:
            x = s.get((H, m))
            row.append("-" if x is None else f"{num(x.get('latent_rmse'))} / {num(x.get('pose_rmse'))}")
        row.append(num(s.get((H, "latent-fg+loops"), {}).get("latent_rmse")))
        row.append(num(s.get((H, "pose-only"), {}).get("pose_rmse")))
        out.append(row)
    head = ["H"] + [label for _, label in FIG2] + ["latent FG + loops (latent)", "pose-only (pose)"]
    return (
        table(head, out)
        + "\n\nLatent RMSE (hidden frames) / pose RMSE [m] (translation, anchored, no alignment), mean over test "
        "scenes. The paper's Figure 2 has no numbers (its image is empty in the source). " + run_line(res["config"])
    )


def wildgs_fig2_orderings(res: dict) -> str:
    out = []
    claims = (
        (
            "IRLS lowers pose RMSE against fixed alternating (LM blocks)",
            "alternating+irls",
            "alternating",
            "pose_rmse",
            -1,
        ),
        (
            "IRLS lowers pose RMSE against fixed alternating (L-BFGS blocks)",
            "alternating+irls-lbfgs",
            "alternating-lbfgs",
            "pose_rmse",
            -1,
        ),
        (
            "joint L-BFGS latent RMSE worse than the latent-only graph",
            "joint-lbfgs",
            "latent-fg+loops",
            "latent_rmse",
            +1,
        ),
        (
            "joint L-BFGS latent RMSE worse than alternating (L-BFGS blocks)",
            "joint-lbfgs",
            "alternating-lbfgs",
            "latent_rmse",
            +1,
        ),
        ("joint LM latent RMSE worse than alternating (LM blocks)", "joint", "alternating", "latent_rmse", +1),
    )
    for text, a, b, key, sign in claims:
        m, lo, hi, wins, n, sc = _paired(res, a, b, key)
        out.append(
            [
                text,
                "yes" if sign < 0 else "yes (Sec. III-C)",
                f"{sgn(m, 3)} {ci(lo, hi, 3)}; {a} lower in {wins} of {n} windows",
                verdict(sign, m, lo, hi, scale=sc),
            ]
        )
    m, lo, hi, wins, n, _ = _paired(res, "alternating+irls", "alternating", "latent_rmse")
    out.append(
        [
            "IRLS does not consistently improve latent RMSE",
            "yes",
            f"{sgn(m, 3)} {ci(lo, hi, 3)}; lower in {wins} of {n} windows",
            "reproduces" if not (hi < 0) else "does not reproduce (IRLS lowers latent RMSE)",
        ]
    )
    return (
        table(["paper's claim (Figure 2 text)", "paper", "ours: first − second [95 % CI over scenes]", "here"], out)
        + "\n\nPer (scene, H) window differences; intervals from a bootstrap over the test scenes."
    )


SLAM = (
    ("odometry", "odometry only"),
    ("pose-only", "classical pose graph + loops"),
    ("joint", "J-LAW (joint LM)"),
    ("joint-lbfgs", "J-LAW (joint L-BFGS)"),
    ("alternating", "J-LAW (alternating, LM blocks)"),
    ("alternating-lbfgs", "J-LAW (alternating, L-BFGS blocks)"),
    ("alternating+irls", "J-LAW (alt. + IRLS)"),
    ("alternating+irls-lbfgs", "J-LAW (alt. + IRLS, L-BFGS blocks)"),
    ("alternating/heldout-sigma", "J-LAW (alternating), held-out sigma"),
    ("alternating+irls/heldout-sigma", "J-LAW (alt. + IRLS), held-out sigma"),
    ("joint/heldout-sigma", "J-LAW (joint LM), held-out sigma"),
    ("pose-only/scene-h-oracle", "oracle: pose graph, z = h(x), h fit on the window's GT poses"),
    ("alternating/scene-h-oracle", "oracle: J-LAW, h fit on the window's GT poses"),
)


def _wildgs_slam_at(res: dict, H: int) -> str:
    s = _summary(res)
    out = []
    for m, label in SLAM:
        x = s.get((H, m))
        if x is None:
            continue
        out.append(
            [
                label,
                _pm(x, "ate"),
                num(1e3 * x["rpe_trans"], 2) if "rpe_trans" in x else "-",
                num(x.get("rpe_rot_deg"), 3),
                num(x.get("pose_rmse")),
                num(x.get("latent_rmse")),
            ]
        )
    loops = s.get((H, "pose-only"), {}).get("loops")
    head = ["method", "ATE [m]", "RPE trans [mm]", "RPE rot [deg]", "pose RMSE, anchored [m]", "latent RMSE (hidden)"]
    return f"H = {H} ({num(loops, 1)} loops per scene):\n\n" + table(head, out)


def wildgs_slam_main(res: dict) -> str:
    hs = res["config"]["horizons"]
    pick = [h for h in (96, 384, 512) if h in hs] or hs
    return "\n\n".join(_wildgs_slam_at(res, h) for h in pick) + "\n\nMean over test scenes. " + run_line(res["config"])


# ---------------------------------------------------------------- robustness, pose graphs


def robustness_main(res: dict) -> str:
    out = []
    for s in res["summary"]:
        out.append(
            [
                s["setting"].replace(" false", ""),
                s["method"],
                _pm(s, "latent_rmse", 4),
                _pm(s, "ate", 4),
                num(s.get("true_pair_distance"), 2),
                num(s.get("false_pair_distance"), 2),
                str(s["runs"]),
            ]
        )
    c = res["config"]
    return (
        table(
            ["false loops", "kernel", "latent RMSE", "ATE [m]", "‖z_i − z_j‖ true", "‖z_i − z_j‖ false", "seeds"], out
        )
        + f"\n\nMean ± std over seeds; Cauchy scale c = {c['cauchy_scale']:g}; ‖z_i − z_j‖: mean raw latent distance "
        "of the true and false pairs' true latents. cauchy: latent loops in the paper's form (c on the raw latent "
        "distance); "
        "cauchy-inside: the earlier form (c on the whitened norm); pose loops: GTSAM's Cauchy on the whitened norm "
        "in both Cauchy rows. The paper reports no numbers for this experiment. " + run_line(res["config"])
    )


def posegraph_main(res: dict) -> str:
    out = []
    for r in res["rows"]:
        out.append(
            [
                r["setting"],
                r["method"],
                str(r["poses"]),
                str(r["factors"]),
                f"{r['final_error']:.6g}",
                str(r["iterations"]),
                num(r["seconds"], 2),
                num(r.get("step_ms_median"), 2),
                num(r.get("step_ms_p95"), 2),
                num(r.get("step_ms_max"), 1),
            ]
        )
    head = [
        "dataset",
        "method",
        "poses",
        "factors",
        "final error",
        "iterations",
        "seconds",
        "step ms median",
        "p95",
        "max",
    ]
    return table(head, out) + "\n\n" + run_line(res["config"])


def se3_posegraph_main(res: dict) -> str:
    c = res["config"]
    rows = [r for r in res["rows"] if r["setting"] == "mean"] + [r for r in res["rows"] if r["setting"] != "mean"]
    out = [
        [r["setting"], r["method"], num(r["ate"], 4), num(r.get("rpe_trans"), 4), num(r.get("rpe_rot_deg"), 4)]
        for r in rows
    ]
    diffs = []
    for k, v in c["paired_differences_ate"].items():
        rel = f"{100 * v['relative_mean']:+.1f} %"
        diffs.append([k, sgn(v["mean"]), ci(*v["ci95"]), rel, f"{v['better_on']} of {v['sequences']}"])
    return (
        table(["sequence", "method", "ATE m", "RPE m", "RPE deg"], out)
        + "\n\n"
        + table(["ATE difference", "mean m", "95 % CI (sequences)", "relative", "lower on"], diffs)
        + f"\n\nCheckpoint `{Path(c['checkpoint']).name}`; sequences {', '.join(c['sequences'])}."
    )


RENDERERS: dict[str, Callable[[dict], str]] = {
    "pusht-table1:main": pusht_table1_main,
    "pusht-table1:ablation": pusht_table1_ablation,
    "pusht-table1:orderings": pusht_table1_orderings,
    "pusht-table3:main": pusht_table3_main,
    "pusht-table3:differences": pusht_table3_differences,
    "pusht-table3:ablation": pusht_table3_ablation,
    "wildgs-table2:main": wildgs_table2_main,
    "wildgs-table2:orderings": wildgs_table2_orderings,
    "wildgs-table4:main": wildgs_table4_main,
    "wildgs-table4:orderings": wildgs_table4_orderings,
    "wildgs-fig2:main": wildgs_fig2_main,
    "wildgs-fig2:orderings": wildgs_fig2_orderings,
    "wildgs-slam:main": wildgs_slam_main,
    "robustness:main": robustness_main,
    "posegraph-benchmarks:main": posegraph_main,
    "se3-posegraph:main": se3_posegraph_main,
}


# ---------------------------------------------------------------- jlaw eval-model

#: issue 9's target cells, then two reported ones: (label, metric, digits)
EVAL_ROWS = [
    ("one-step / identity", "one_step_ratio", 4),
    ("16-step rollout / hold-first", "rollout_ratio_16", 4),
    ("probe R² agent xy", "probe_r2_agent_xy", 4),
    ("probe R² block xy", "probe_r2_block_xy", 3),
    ("block xy after 16 steps / hold, where it moved", "block_after_16", 3),
    ("probe R² block angle (cos, sin)", "probe_r2_block_angle_cos_sin", 3),
    ("h(s) proprio decoder R²", "decoder_r2", 3),
]


def eval_model_targets(res: list) -> str:
    """`jlaw eval-model --json` output (a list, one result per recording): a column per recording, issue 9's
    targets at the right; a cell that meets its target is bold."""
    from jlaw_gtsam.eval.world_model import TARGETS, target_met

    if not isinstance(res, list) or not res or not all(isinstance(r, dict) for r in res):
        raise JlawError("an eval-model table needs the list that `jlaw eval-model --json` writes")
    names = [Path(str(r.get("recording", f"#{i}"))).stem for i, r in enumerate(res)]
    rows, met, cells = [], 0, 0
    for label, key, nd in EVAL_ROWS:
        if not any(key in r for r in res):
            continue
        target = TARGETS.get(key)
        row = [label]
        for r in res:
            v = r.get(key)
            text, ok = num(v, nd), target_met(key, v)
            if ok is not None:
                cells += 1
                met += ok
                text = f"**{text}**" if ok else text
            row.append(text)
        rows.append(row + [f"{target[0]} {target[1]}" if target else "(reported)"])
    ck = {str(r.get("checkpoint", "")) for r in res} - {""}
    line = f"Target cells met (bold): {met} of {cells}, the agent and block probes counted apart." + (
        f" Checkpoint `{Path(ck.pop()).name}`." if len(ck) == 1 else ""
    )
    return table(["metric", *names, "target"], rows) + "\n\n" + line


#: tables of files that are not experiments, by the part after the colon: ``world-model/FILE:targets`` renders
#: docs/results/world-model/FILE.json; ``world-model/FILE:targets:A+B`` renders only its recordings A and B
#: (file stems), in that order, so one `jlaw eval-model --json` run of many recordings can fill several tables
FILE_RENDERERS: dict[str, Callable] = {"targets": eval_model_targets}


def pick_recordings(res: object, names: list[str], key: str) -> list[dict]:
    """The results of recordings ``names`` (stems, in that order) from an eval-model list; an error names the
    ones the file lacks."""
    if not isinstance(res, list):
        raise JlawError(f"table {key}: a recording choice needs the list that `jlaw eval-model --json` writes")
    by_stem = {Path(str(r.get("recording", ""))).stem: r for r in res if isinstance(r, dict)}
    missing = [n for n in names if n not in by_stem]
    if missing or len(set(names)) != len(names):
        have = ", ".join(by_stem) or "none"
        what = f"no recording {', '.join(missing)}" if missing else "a recording named twice"
        raise JlawError(f"table {key}: {what} (the file has: {have})")
    return [by_stem[n] for n in names]


# ---------------------------------------------------------------- docs files


def _file_key(key: str) -> tuple[str, str, list[str]]:
    """``world-model/FILE:PART[:A+B]`` -> (``world-model/FILE``, PART, [A, B] or [])."""
    name, _, rest = key.partition(":")
    part, _, pick = rest.partition(":")
    return name, part, pick.split("+") if pick else []


def renderer(key: str) -> Callable:
    """The function that renders table ``key``: an experiment's (`RENDERERS`), or for ``world-model/FILE:PART``
    the `FILE_RENDERERS` entry of PART."""
    if key in RENDERERS:
        return RENDERERS[key]
    name, part, _ = _file_key(key)
    if name.startswith("world-model/") and part in FILE_RENDERERS:
        return FILE_RENDERERS[part]
    raise JlawError(
        f"unknown table {key!r}; known: {', '.join(sorted(RENDERERS))}, and world-model/FILE:"
        + "|".join(sorted(FILE_RENDERERS))
    )


def render(key: str, results: Path) -> str:
    draw = renderer(key)
    name = key.split(":", 1)[0]
    path = Path(results) / f"{name}.json"
    if not path.is_file():
        hint = f"run: jlaw experiment {name} -o {results}" if key in RENDERERS else "run: jlaw eval-model ... --json"
        raise JlawError(f"table {key}: no results file {path} ({hint})")
    data = json.loads(path.read_text())
    pick = [] if key in RENDERERS else _file_key(key)[2]
    return draw(pick_recordings(data, pick, key) if pick else data)


def blocks(text: str) -> list[str]:
    """The table keys of the generated blocks in a docs file, in order."""
    return [m.group("key") for m in BLOCK.finditer(text)]


def update_docs(root, check: bool = False) -> list[str]:
    """Re-render every generated table of ``root/docs/*.md`` from ``root/docs/results``.

    Returns 'file: key' for every block that differed (and, unless ``check``, was rewritten).
    """
    root = Path(root)
    results = root / RESULTS
    changed = []
    for doc in sorted((root / "docs").glob("*.md")):
        text = doc.read_text()

        def sub(m: re.Match, doc=doc) -> str:
            body = render(m.group("key"), results).rstrip("\n") + "\n"
            if body != m.group("body"):
                changed.append(f"{doc.relative_to(root)}: {m.group('key')}")
            return m.group(1) + body + m.group(4)

        new = BLOCK.sub(sub, text)
        if new != text and not check:
            doc.write_text(new)
    return changed


__all__ = [
    "RENDERERS",
    "FILE_RENDERERS",
    "eval_model_targets",
    "pick_recordings",
    "renderer",
    "render",
    "blocks",
    "update_docs",
    "verdict",
]
