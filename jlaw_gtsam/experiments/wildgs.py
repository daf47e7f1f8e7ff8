"""Shared pieces of the WildGS-style experiments (``wildgs-table2``, ``-table4``, ``-fig2``, ``-slam``).

All four run `jlaw_gtsam.pipelines.se3.sweep` (cached per window on disk, so running them one after the other
evaluates each window once) and pick their rows. Scenes: the settings' ``scene_dir`` (``--scenes DIR``, a
directory made by ``jlaw scenes generate``) or a set generated under the settings' ``wildgs_cache``.
``--quick``: 2 test scenes, H in {48, 96}, and the cached full model when there is one (else a 300-step model).
"""

from __future__ import annotations

import numpy as np

from jlaw_gtsam.core.io import atomic_path
from jlaw_gtsam.core.settings import Settings
from jlaw_gtsam.pipelines import se3 as sp

FULL_H = (48, 96, 192, 384, 512)
QUICK_H = (48, 96)


def model_config(quick: bool, seed: int, root, cache) -> sp.ModelConfig:
    full = sp.ModelConfig(seed=seed)
    if not quick:
        return full
    if (cache / f"model-{sp.model_key(root, full)}").is_dir():
        return full
    return sp.ModelConfig(seed=seed, jepa_steps=300, decoder_steps=1000)


HELDOUT_METHODS = ("alternating", "alternating+irls", "joint")


def run_sweep(
    quick: bool, seed: int, say, horizons=None, heldout: bool = False, settings: Settings | None = None
) -> dict:
    """The shared sweep; with ``heldout`` also the coupled methods with the held-out coupling sigma, their
    method names suffixed ``/heldout-sigma`` (needs at least 2 train scenes)."""
    settings = settings or Settings()
    cache = settings.wildgs_cache
    root = sp.resolve_scene_root(quick, cache, settings.scene_dir, say)
    hs = horizons or (QUICK_H if quick else FULL_H)
    mc = model_config(quick, seed, root, cache)
    res = sp.sweep(
        hs, cache_dir=cache, quick=quick, seed=seed, say=say, model_cfg=mc, eval_cfg=sp.EvalConfig(seed=seed), root=root
    )
    if heldout:
        ev = sp.EvalConfig(seed=seed, methods=HELDOUT_METHODS, couple_sigma_source="heldout")
        ho = sp.sweep(hs, cache_dir=cache, quick=quick, seed=seed, say=say, model_cfg=mc, eval_cfg=ev, root=root)
        res["rows"] += [{**r, "method": r["method"] + "/heldout-sigma"} for r in ho["rows"]]
        res["config"]["heldout_decoder_rms"] = ho["config"]["model_stats"].get("heldout_decoder_rms")
        res["config"]["seconds"] += ho["config"]["seconds"]
    return res


def per_horizon_mean(summary: list[dict], metric: str, methods) -> list[dict]:
    """Mean over horizons of the per-horizon means, per method."""
    out = []
    for m in methods:
        v = [s[metric] for s in summary if s["method"] == m and metric in s]
        if v:
            out.append({"H": "mean", "method": m, metric: float(np.mean(v)), "scenes": None})
    return out


def save_fig(fig, path) -> None:
    import matplotlib.pyplot as plt  # plotting only: keep matplotlib out of the experiments' import

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def setup_line(result) -> str:
    c = result["config"]
    st = c.get("model_stats", {})
    return (
        f"Scenes: {c['scene_root']} (test: {', '.join(c['test_scenes'])}); horizons {c['horizons']}; "
        f"model D={c['model']['latent_dim']}, {c['model']['jepa_steps']} JEPA steps; "
        f"predictor RMS {st.get('pred_rms', float('nan')):.4f} (identity {st.get('identity_rms', float('nan')):.4f}), "
        f"decoder RMS {st.get('decoder_rms', float('nan')):.4f} on train scenes; "
        f"observed every {c['eval']['obs_stride']}nd frame, final {c['eval']['outage']:.0%} of each window hidden; "
        f"run {c['seconds']:.0f} s."
    )
