"""CPU time of a phase-1b step (`fit_predictor`) in float32 against bfloat16 autocast, at the recipe's sizes.

Why: phase 1b's budget is CPU minutes, so a cheaper step is more steps in the same minutes, and the held-out
16-step cell of issue 9 moves with the steps (docs/world_model.md). The latents are synthetic (a random walk,
64-d) because a step's cost does not depend on their values; the predictor, the segments, the rollout loss and the
optimiser are the recipe's own code.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from jlaw_gtsam.bench.suite import Row
from jlaw_gtsam.bench.timing import interleaved
from jlaw_gtsam.training.recipe import PREDICTOR_PRECISIONS, RecipeConfig, Segments, fit_predictor, native_bf16


@dataclass(frozen=True)
class Phase1bSpec:
    """The recipe's phase 1b as docs/benchmarks.md timed it: 3 x 256 raw-step predictor, batch 128, 20 raw steps from
    the first frame (the recipe's default is 40 now;
    ``benchmarks/phase1b_precision.py --rollout 40`` times that)."""

    steps: int = 40
    latent_dim: int = 64
    episodes: int = 40
    length: int = 200
    batch: int = 128
    rollout: int = 20
    hidden: int = 256
    seed: int = 0


def _problem(spec: Phase1bSpec):
    rng = np.random.default_rng(spec.seed)
    n = spec.episodes * spec.length
    z = np.cumsum(rng.normal(scale=0.05, size=(n, spec.latent_dim)), 0).astype(np.float32)
    actions = rng.uniform(0, 512, size=(n, 2)).astype(np.float32)
    ep_len = np.full(spec.episodes, spec.length)
    segments = Segments(np.zeros((n, 1, 1, 3), np.uint8), actions, ep_len, 5, 5)
    return z, segments


def _holder(spec: Phase1bSpec):
    from types import SimpleNamespace

    from jlaw_gtsam.models.predictor import build_predictor

    # the phase-1 predictor only gives the raw step its kind and depth (recipe.raw_step_predictor)
    return SimpleNamespace(
        predictor=build_predictor({"kind": "resmlp", "latent_dim": spec.latent_dim, "action_dim": 10, "depth": 3})
    )


def run_phase1b_precision(spec: Phase1bSpec = Phase1bSpec(), repeats: int = 3) -> list[Row]:
    """One row per precision: median CPU seconds a step over ``repeats`` runs of ``spec.steps`` steps each, run in
    turn round by round, with the ratio to float32; bf16's row says whether the CPU has native bfloat16."""
    z, segments = _problem(spec)
    cfg = RecipeConfig(
        minutes=None,
        steps=1,
        predictor_steps=spec.steps,
        predictor_segments=spec.batch,
        predictor_rollout=spec.rollout,
        substep_hidden=spec.hidden,
        seed=spec.seed,
        warmup=5,
    )

    def one(precision):
        return lambda: fit_predictor(
            _holder(spec), segments, z, replace(cfg, predictor_precision=precision), progress=False
        )

    timings = interleaved({p: one(p) for p in PREDICTOR_PRECISIONS}, repeats, warmup=True)
    per_step = {p: t.cpu_median / spec.steps for p, t in timings.items()}
    base = per_step["fp32"]
    native = native_bf16(torch.device("cpu"))
    case = f"B={spec.batch}, {spec.rollout} raw steps, 3x{spec.hidden}, {spec.steps} steps a run"
    return [
        Row(
            section="phase 1b step",
            case=case,
            method=p,
            figure=f"{1e3 * s:.4g} CPU-ms/step",
            n=str(timings[p].n),
            detail=f"{1.0 / s:.1f} steps/CPU-s; loss {timings[p].result['curve'][-1]['pred']:.4f}",
            ratio=f"{base / s:.2f}x fp32 speed",
            note="" if p == "fp32" else ("native bfloat16" if native else "bfloat16 emulated (no AVX512-BF16/AMX)"),
        )
        for p, s in per_step.items()
    ]


__all__ = ["Phase1bSpec", "run_phase1b_precision"]
