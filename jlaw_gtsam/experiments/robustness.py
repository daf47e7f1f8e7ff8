"""False loop closures: Cauchy against Gaussian kernels, latent loops and pose loops, 0-60 % false.

On the synthetic coupled world (a circuit flown twice, so every place of the
second lap is a true revisit of the first), a share ``r`` of the loop set is
replaced by false loops: pairs of steps at least ``min_false_distance`` apart
that claim to be the same place (latent loop ``z_i = z_j``; pose loop with an
identity relative pose). Latent loops are solved in the latent-only graph
(observations + transitions + loops), pose loops in the pose graph (prior +
odometry + loops). Metrics: latent RMSE and ATE (Umeyama-aligned).

Kernels: ``cauchy``, the latent loops in the paper's form (weight outside the kernel, Cauchy scale c on the
raw latent distance; `jlaw_gtsam.factors.noise.robust_term`); ``cauchy-inside``, the earlier form (c on the
whitened norm, weight inside); ``gaussian``, no kernel. Pose loops use GTSAM's Cauchy on the whitened norm
for both Cauchy rows (their sigmas mix radians and metres).
"""

from __future__ import annotations

import numpy as np

from jlaw_gtsam.core.io import atomic_path
from jlaw_gtsam.core.lie import relative, se3_exp
from jlaw_gtsam.core.values import stack_poses, stack_vectors
from jlaw_gtsam.data.synthetic import WorldLatentMap, circuit, record
from jlaw_gtsam.eval.metrics import ate_rmse, latent_rmse
from jlaw_gtsam.experiments import markdown_table
from jlaw_gtsam.factors.build import TermWeights, build_graph
from jlaw_gtsam.pipelines.synthetic import fit_world_models
from jlaw_gtsam.solvers.lm import optimize

TITLE = "Robustness to false loop closures (Cauchy vs Gaussian)"
RATIOS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
#: (row name, robust?, latent-loop kernel form)
KERNEL_ROWS = (("cauchy", True, "paper"), ("cauchy-inside", True, "inside"), ("gaussian", False, "paper"))
KERNEL_NAMES = tuple(k for k, _, _ in KERNEL_ROWS)


def _false_pairs(poses, count, min_distance, rng):
    pos = poses[:, :3, 3]
    pairs = set()
    tries = 0
    while len(pairs) < count and tries < 100 * (count + 1):
        tries += 1
        i, j = sorted(rng.choice(len(pos), 2, replace=False))
        if j - i > 5 and np.linalg.norm(pos[i] - pos[j]) > min_distance:
            pairs.add((int(i), int(j)))
    return sorted(pairs)


def _mean_distance(latents, pairs) -> float:
    if not pairs:
        return float("nan")
    i, j = np.array(pairs).T
    return float(np.linalg.norm(latents[i] - latents[j], axis=1).mean())


def run(
    quick: bool = False,
    seed: int = 0,
    say=None,
    *,
    settings=None,
    steps: int = 160,
    cauchy_scale: float = 1.0,
    min_false_distance: float = 2.0,
    true_loop_stride: int = 2,
) -> dict:
    ratios = (0.0, 0.3, 0.6) if quick else RATIOS
    seeds = [seed] if quick else [seed + k for k in range(3)]
    world = WorldLatentMap(8, seed=0)
    predictor, _, pred_rms, _ = fit_world_models(world, say=say, steps=300 if quick else 600)
    rows = []
    for s in seeds:
        rec = record(world, circuit(steps, laps=2.0, seed=s), seed=s, outage=None)
        rng = np.random.default_rng(1000 + s)
        true = rec.revisits[::true_loop_stride]
        true_rel = [
            relative(rec.poses[i], rec.poses[j]) @ se3_exp(rng.normal(0, [0.005] * 3 + [0.02] * 3)) for i, j in true
        ]
        for r in ratios:
            n_false = int(round(r / (1 - r) * len(true))) if r < 1 else 0
            false = _false_pairs(rec.poses, n_false, min_false_distance, rng)
            for kernel, robust, form in KERNEL_ROWS:
                c = cauchy_scale if robust else None
                w = TermWeights(
                    obs_sigma=0.05,
                    pred_sigma=pred_rms,
                    loop_sigma=0.05,
                    loop_cauchy=c,
                    loop_x_sigmas=(0.01,) * 3 + (0.03,) * 3,
                    loop_x_cauchy=c,
                    mot_sigmas=(0.006,) * 3 + (0.01,) * 3,
                    loop_kernel=form,
                )
                lat = build_graph(
                    steps=rec.length,
                    predictor=predictor,
                    targets=rec.targets,
                    observed=rec.observed,
                    actions=rec.actions,
                    latent_loops=true + false,
                    weights=w,
                )
                est, _ = optimize(lat.graph, lat.initial, terms=lat.terms)
                z_rmse = latent_rmse(stack_vectors(est, lat.latent_keys()), rec.latents)
                pose_loops = [(i, j, T) for (i, j), T in zip(true, true_rel)] + [(i, j, np.eye(4)) for i, j in false]
                pg = build_graph(
                    steps=rec.length, odometry=rec.odometry, prior_pose=rec.poses[0], pose_loops=pose_loops, weights=w
                )
                est, _ = optimize(pg.graph, pg.initial, terms=pg.terms)
                ate = ate_rmse(stack_poses(est, pg.pose_keys()), rec.poses)
                rows.append(
                    {
                        "setting": f"seed {s}",
                        "method": kernel,
                        "false_ratio": r,
                        "false_loops": len(false),
                        "true_loops": len(true),
                        "latent_rmse": z_rmse,
                        "ate": ate,
                        # raw latent distance ||z*_i - z*_j|| of the pairs: where they sit against the Cauchy scale
                        "true_pair_distance": _mean_distance(rec.latents, true),
                        "false_pair_distance": _mean_distance(rec.latents, false),
                    }
                )
            if say:
                last = rows[-len(KERNEL_ROWS) :]
                say(
                    f"seed {s} false {r:.0%}: "
                    + "; ".join(f"{x['method']} latent RMSE {x['latent_rmse']:.4f} ATE {x['ate']:.4f}" for x in last)
                )
    return {
        "rows": rows,
        "summary": summarize(rows),
        "config": {
            "quick": quick,
            "seeds": seeds,
            "ratios": list(ratios),
            "steps": steps,
            "cauchy_scale": cauchy_scale,
            "kernels": {k: {"robust": rb, "latent_loop_form": f} for k, rb, f in KERNEL_ROWS},
            "min_false_distance": min_false_distance,
            "true_loop_stride": true_loop_stride,
        },
    }


def summarize(rows: list[dict]) -> list[dict]:
    """Mean and standard deviation over seeds per (ratio, kernel)."""
    out = []
    for r in sorted({row["false_ratio"] for row in rows}):
        for kernel in KERNEL_NAMES:
            sel = [row for row in rows if row["false_ratio"] == r and row["method"] == kernel]
            if not sel:
                continue
            z = np.array([row["latent_rmse"] for row in sel])
            a = np.array([row["ate"] for row in sel])
            fd = np.array([row["false_pair_distance"] for row in sel])
            out.append(
                {
                    "setting": f"{r:.0%} false",
                    "method": kernel,
                    "false_ratio": r,
                    "latent_rmse": float(z.mean()),
                    "latent_rmse_std": float(z.std()),
                    "ate": float(a.mean()),
                    "ate_std": float(a.std()),
                    "true_pair_distance": float(np.mean([row["true_pair_distance"] for row in sel])),
                    "false_pair_distance": float(np.nanmean(fd)) if np.isfinite(fd).any() else float("nan"),
                    "runs": len(sel),
                }
            )
    return out


def markdown(result: dict) -> str:
    cols = ["setting", "method", "latent_rmse", "latent_rmse_std", "ate", "ate_std", "runs"]
    return f"## {TITLE}\n\n" + markdown_table(result["summary"], cols) + "\n"


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for kernel, style in (("cauchy", "o-"), ("cauchy-inside", "^:"), ("gaussian", "s--")):
        sel = [r for r in result["summary"] if r["method"] == kernel]
        x = [100 * r["false_ratio"] for r in sel]
        for ax, key, label in ((axes[0], "latent_rmse", "latent RMSE"), (axes[1], "ate", "ATE [m]")):
            ax.errorbar(
                x, [r[key] for r in sel], yerr=[r[key + "_std"] for r in sel], fmt=style, capsize=3, label=kernel
            )
            ax.set_xlabel("false loops [% of loop set]")
            ax.set_ylabel(label)
            ax.set_yscale("log")
            ax.legend()
    axes[0].set_title("latent loops (latent-only graph)")
    axes[1].set_title("pose loops (pose graph)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
