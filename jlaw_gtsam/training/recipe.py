"""The PushT world-model recipe: segment batches, a multi-step rollout loss, SIGReg per latent part, a CPU budget.

Loss (self-supervised; the recorded state never enters it): a batch is ``segments`` windows of ``seg_len``
frames ``frameskip`` raw steps apart, drawn at random inside episodes; every frame is encoded once, the
predictor is rolled out open-loop h = 1..``rollout`` steps from every frame of the segment, and

    loss = mean_h MSE(P^h(z_t, a_t..t+h-1), z_t+h) + sigreg * SIGReg(embeddings)

with the targets through the same encoder, with gradients (LeWM). SIGReg (`jlaw_gtsam.models.sigreg`,
``num_proj`` projections) is computed for each latent part of the encoder (``encoder.parts``: the keypoint
encoder's sharp and soft halves) on its own and averaged; ``sigreg_mode`` "both" takes the mean of a test over
all S x L embeddings pooled ("pooled": keeps the within-segment spread, the agent) and a test per time step over
the S independent segments ("per_step", LeWM's convention: keeps the across-episode spread, the block).

Optimiser: AdamW, encoder weight decay ``wd_enc``, predictor ``wd_pred`` (0: nothing pulls the predictor to the
identity), lr ``lr`` with a linear warm-up over ``warmup`` steps and a cosine to 5 % over the budget, gradient norm
clipped to ``grad_clip``. The budget is ``minutes`` of CPU time of this process (``time.process_time``; the recipe
runs torch on one thread, so wall time on a shared machine does not change it) or a number of ``steps`` (phase 1b:
``predictor_minutes`` or ``predictor_steps``; on a GPU, ``device``, give steps: CPU seconds there measure waiting,
not work); ``validate`` (a callback) runs every ``eval_every`` CPU seconds and its time is not counted.
``push_weight`` w > 1 draws a segment whose block path exceeds 5 units w times as often (the recorded state chooses
data only; the recipe's default is 1).

Weight-free encoder features (the colour mass maps, `KeypointEncoder.constant_features`) can be computed once per
frame and handed to `Segments` (``features``); a step then reads them instead of recomputing them, with the same
result. Phase 1b (`fit_predictor`, ``predictor_minutes`` > 0 or ``predictor_steps``) trains the predictor alone on
the frozen encoder's latents of every training frame, in batches of ``predictor_segments`` segments, with a
1..``predictor_rollout``-step loss (the horizons beyond ``rollout`` weighed ``predictor_long_weight`` each against
1, default 1): a joint step pays the encoder for each of its 80 frames, so phase 1 shows the predictor few
transitions, and on cached latents a longer horizon costs predictor steps only. By default (``predictor_substeps``)
phase 1b fits a fresh raw-step predictor on frames one raw step apart, rolled out 2 x ``rollout`` x ``frameskip``
raw steps (twice phase 1's time span) from the first frame of each segment, and the checkpoint composes it over a
model step's raw actions (`SubstepPredictor`).

Defaults are the recipe of docs/pusht.md ("World model"), which reproduces the research runs step for step
(same random streams: ``numpy.random.default_rng(seed)`` for the batches, torch's global generator for the
SIGReg directions).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_rate
from jlaw_gtsam.models.sigreg import sigreg
from jlaw_gtsam.models.world_model import WorldModel
from jlaw_gtsam.training.jepa import resolve_device

SIGREG_MODES = ("both", "pooled", "per_step")
#: where phase 1b's open-loop rollouts start: at every frame of a segment, or at its first frame only
PREDICTOR_STARTS = ("all", "first")
#: phase 1b's default CPU budget as a share of phase 1's: 49.5 of the default 10 minutes (the shipped checkpoint;
#: its probes were final at phase 1's first validation, and phase 1b throws phase 1's predictor away)
PHASE_1B_SHARE = 4.95
#: phase 1b's default time span with substeps, in units of phase 1's (``rollout`` x ``frameskip`` raw steps): the
#: shipped checkpoint's 40 raw steps passed every target cell where 20 failed one (docs/world_model.md)
PHASE_1B_SPAN = 2
#: phase 1b's arithmetic: "fp32", or "bf16" (torch autocast: matrix products in bfloat16, weights, optimiser and
#: the latents' residual sums in float32); on a CPU with native bfloat16 (AVX512-BF16 or AMX) a phase-1b step
#: costs about half the CPU time (benchmarks/phase1b_precision.py), so the same minutes give twice the steps
PREDICTOR_PRECISIONS = ("fp32", "bf16")
PUSH_MOVED = 5.0  # a segment counts as "pushed" when the block's path inside it is longer than this (units)


@dataclass
class RecipeConfig:
    """Settings of `train_world_model`; the defaults are the shipped checkpoint's recipe."""

    minutes: float | None = 10.0  # CPU minutes of training (None: ``steps``)
    steps: int | None = None  # optimisation steps instead of a CPU budget
    frameskip: int = 5
    segments: int = 16
    seg_len: int = 5
    rollout: int = 4
    push_weight: float = 1.0
    sigreg: float = 0.02
    num_proj: int = 256
    sigreg_mode: str = "both"
    lr: float = 1e-3
    wd_enc: float = 1e-3
    wd_pred: float = 0.0
    warmup: int = 100
    grad_clip: float = 1.0
    eval_every: float = 300.0  # CPU seconds of training between validations
    stop_if_no_gain: bool = False  # stop at a validation past a quarter of the budget that does not beat identity
    log_every: int = 50
    seed: int = 0
    # phase 1b: the predictor alone on the frozen encoder's latents of every training frame (0: none; None:
    # PHASE_1B_SHARE x ``minutes``, 49.5 of the default 10, and none with a step budget)
    predictor_minutes: float | None = None
    predictor_segments: int = 128
    predictor_lr: float = 1e-3
    # phase 1b's open-loop horizon (None: ``rollout``; with ``predictor_substeps`` 2 x ``rollout`` x ``frameskip``
    # raw steps, twice phase 1's time span, docs/world_model.md "Batch, width, learning rate and horizon in
    # bfloat16"); its segments are ``predictor_rollout`` + 1 frames long
    predictor_rollout: int | None = None
    # the weight of each horizon beyond ``rollout`` in phase 1b's loss, against 1 for h = 1..``rollout``: 1 weighs
    # every horizon the same; below 1 the long horizons shape the rollout without outweighing the short ones
    predictor_long_weight: float = 1.0
    # "all": phase 1b rolls out from every frame of a segment (about L^2 / 2 predictor calls a segment); "first":
    # from its first frame only (``predictor_rollout`` calls, the default), so a step of the same cost sees more
    # segments
    predictor_starts: str = "first"
    # phase 1b fits a fresh raw-step predictor (the phase-1 predictor's kind, width ``substep_hidden``,
    # depth ``substep_depth`` (None: the phase-1 predictor's), its residual head at zero) on segments one raw
    # step apart, rolled out ``predictor_rollout`` RAW steps (default: 2 x ``rollout`` x ``frameskip``, twice
    # phase 1's time span), and the checkpoint keeps it composed over the model step's raw actions (`SubstepPredictor`)
    # in place of the phase-1 predictor (docs/world_model.md "Substeps"). None (the default): whenever phase 1b
    # runs; False: phase 1b refines the phase-1 predictor itself
    predictor_substeps: bool | None = None
    substep_hidden: int = 256
    substep_depth: int | None = None
    # dropout on the raw-step predictor's residual branches while phase 1b trains it (0: none; a regulariser
    # measured against the fit-generalisation gap, docs/world_model.md)
    substep_dropout: float = 0.0
    # phase 1b's arithmetic (PREDICTOR_PRECISIONS): "bf16" (the shipped recipe's) gives about twice the steps a
    # CPU-second where the CPU has AVX512-BF16 or AMX; "fp32" where it has neither (bf16 is emulated there, slower).
    # The trained predictor is float32 either way and the factor graph runs it in float32
    predictor_precision: str = "bf16"
    # phase 1b for this many steps instead of ``predictor_minutes`` (then None, resolved to 0): a budget that does not
    # depend on the machine's load, and the one to give on a GPU, where CPU seconds do not measure the work
    predictor_steps: int | None = None
    # where both phases train: "cpu" (the shipped recipe), "cuda" / "cuda:N", or "auto" (cuda when torch sees
    # one); the trained model comes back on the CPU either way (the factor graph runs there)
    device: str = "cpu"

    @property
    def runs_phase_1b(self) -> bool:
        """Whether phase 1b runs (on a resolved config)."""
        return bool(self.predictor_steps) or bool(self.predictor_minutes and self.predictor_minutes > 0)

    def validate(self) -> RecipeConfig:
        """Checks every field; returns the config with ``predictor_minutes``, ``predictor_substeps`` and
        ``predictor_rollout`` resolved (never None)."""
        if (self.minutes is None) == (self.steps is None):
            raise JlawError("give exactly one of a CPU budget (minutes) and a number of steps")
        if self.minutes is not None and not (math.isfinite(self.minutes) and self.minutes > 0):
            raise JlawError(f"minutes must be a positive number, got {self.minutes}")
        if self.steps is not None and self.steps < 1:
            raise JlawError(f"steps must be at least 1, got {self.steps}")
        for name in ("frameskip", "segments", "rollout", "warmup", "log_every", "num_proj"):
            if getattr(self, name) < 1:
                raise JlawError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.segments < 2:
            raise JlawError(f"segments must be at least 2 (SIGReg needs a batch), got {self.segments}")
        if self.seg_len < self.rollout + 1:
            raise JlawError(f"seg_len ({self.seg_len}) must exceed the rollout horizon ({self.rollout})")
        if self.sigreg_mode not in SIGREG_MODES:
            raise JlawError(f"sigreg_mode must be one of {', '.join(SIGREG_MODES)}, got {self.sigreg_mode!r}")
        if self.predictor_segments < 1:
            raise JlawError(f"predictor_segments must be at least 1, got {self.predictor_segments}")
        for name in ("sigreg", "lr", "wd_enc", "wd_pred", "grad_clip", "push_weight", "eval_every"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise JlawError(f"{name} must be a finite number >= 0, got {v}")
        if self.lr <= 0 or self.push_weight <= 0 or self.eval_every <= 0:
            raise JlawError("lr, push_weight and eval_every must be positive")
        if self.predictor_starts not in PREDICTOR_STARTS:
            raise JlawError(
                f"predictor_starts must be one of {', '.join(PREDICTOR_STARTS)}, got {self.predictor_starts!r}"
            )
        if self.predictor_precision not in PREDICTOR_PRECISIONS:
            names = ", ".join(PREDICTOR_PRECISIONS)
            raise JlawError(f"predictor_precision must be one of {names}, got {self.predictor_precision!r}")
        if self.predictor_substeps is not None and not isinstance(self.predictor_substeps, bool):
            raise JlawError(f"predictor_substeps must be True, False or None, got {self.predictor_substeps!r}")
        if isinstance(self.substep_hidden, bool) or not (
            isinstance(self.substep_hidden, int) and self.substep_hidden >= 1
        ):
            raise JlawError(f"substep_hidden must be an integer >= 1, got {self.substep_hidden!r}")
        d = self.substep_depth
        if d is not None and (isinstance(d, bool) or not (isinstance(d, int) and d >= 0)):
            raise JlawError(f"substep_depth must be None or an integer >= 0, got {d!r}")
        check_rate(self.substep_dropout, "substep_dropout")
        resolve_device(self.device)  # an unknown device, or cuda where torch sees none, fails here
        n = self.predictor_steps
        if n is not None:
            if isinstance(n, bool) or not (isinstance(n, int) and n >= 1):
                raise JlawError(f"predictor_steps must be None or an integer >= 1, got {n!r}")
            if self.predictor_minutes:  # None, or the 0 that a resolved config holds
                raise JlawError("give phase 1b a CPU budget (predictor_minutes) or a number of steps, not both")
        resolved = self
        if self.predictor_minutes is None:
            share = PHASE_1B_SHARE * self.minutes if self.minutes is not None and n is None else 0.0
            resolved = replace(self, predictor_minutes=share)
        if resolved.predictor_substeps is None:
            runs_1b = n is not None or (
                isinstance(resolved.predictor_minutes, (int, float)) and resolved.predictor_minutes > 0
            )
            resolved = replace(resolved, predictor_substeps=runs_1b)
        if resolved.predictor_substeps and not (resolved.predictor_minutes or n):
            raise JlawError("predictor_substeps is a phase-1b predictor: give predictor_minutes > 0 or predictor_steps")
        if resolved.predictor_rollout is None:
            substep_span = PHASE_1B_SPAN * self.rollout * self.frameskip
            horizon = substep_span if resolved.predictor_substeps else self.rollout
            resolved = replace(resolved, predictor_rollout=horizon)
        if not (isinstance(resolved.predictor_rollout, int) and resolved.predictor_rollout >= 1):
            raise JlawError(f"predictor_rollout must be an integer >= 1, got {resolved.predictor_rollout!r}")
        w = resolved.predictor_long_weight
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
            raise JlawError(f"predictor_long_weight must be a finite number >= 0, got {w!r}")
        for name in ("predictor_minutes", "predictor_lr"):
            v = getattr(resolved, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) or (name == "predictor_lr" and v == 0):
                raise JlawError(
                    f"{name} must be a finite number {'>= 0' if name == 'predictor_minutes' else '> 0'}, got {v}"
                )
        return resolved


@dataclass
class RecipeResult:
    """The trained model (in eval mode), the curves and the budget actually used."""

    model: WorldModel
    train_curve: list[dict[str, float]] = field(default_factory=list)
    val_curve: list[dict[str, Any]] = field(default_factory=list)
    steps: int = 0
    cpu_seconds: float = 0.0
    wall_seconds: float = 0.0
    eval_seconds: float = 0.0
    stopped_early: bool = False
    losses: list[float] = field(default_factory=list)  # every step's total loss
    config: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------
# Segments


class Segments:
    """Windows of ``length`` frames ``frameskip`` raw steps apart inside episodes (rows of flat arrays).

    ``state`` (N, >= 4) gives the block path of each window for ``push_weight``; without it every window
    weighs the same.
    """

    def __init__(
        self,
        pixels: np.ndarray,
        actions: np.ndarray,
        ep_len: np.ndarray,
        length: int,
        frameskip: int,
        state: np.ndarray | None = None,
        push_weight: float = 1.0,
        features: np.ndarray | None = None,
    ):
        self.pixels, self.actions, self.L, self.k = pixels, actions, int(length), int(frameskip)
        self._source = dict(ep_len=ep_len, state=state, push_weight=push_weight)
        if features is not None and len(features) != len(pixels):
            raise JlawError(f"features has {len(features)} rows for {len(pixels)} frames")
        self.features = features
        ep_len = np.asarray(ep_len, dtype=np.int64)
        offs = np.r_[0, np.cumsum(ep_len)[:-1]]
        span = self.k * (self.L - 1)
        eps = [e for e in range(len(ep_len)) if ep_len[e] > span]
        if not eps:
            raise JlawError(
                f"no episode is long enough for a segment of {self.L} frames {self.k} steps apart "
                f"({span + 1} steps); the longest has {int(ep_len.max()) if len(ep_len) else 0}"
            )
        self.starts = np.concatenate([offs[e] + np.arange(ep_len[e] - span) for e in eps])
        self.episode = np.concatenate([np.full(ep_len[e] - span, e) for e in eps])
        if state is not None:
            b = np.asarray(state, dtype=np.float64)[:, 2:4]
            step = np.r_[np.linalg.norm(np.diff(b, axis=0), axis=1), 0.0]
            cs = np.r_[0.0, np.cumsum(step)]
            self.pushed = (cs[self.starts + span] - cs[self.starts]) > PUSH_MOVED
        else:
            if push_weight != 1.0:
                raise JlawError("push_weight needs the recording's state column (the block's path)")
            self.pushed = np.zeros(len(self.starts), dtype=bool)
        w = np.where(self.pushed, float(push_weight), 1.0)
        self.p = w / w.sum()

    def __len__(self) -> int:
        return len(self.starts)

    def with_length(self, length: int, frameskip: int | None = None) -> Segments:
        """The same frames, actions and ``push_weight`` cut into windows of ``length`` frames ``frameskip``
        (default: these segments') raw steps apart (phase 1b's longer horizon, its raw steps); no ``features``:
        phase 1b reads latents."""
        k = self.k if frameskip is None else int(frameskip)
        if int(length) == self.L and k == self.k:
            return self
        return Segments(self.pixels, self.actions, length=length, frameskip=k, **self._source)

    def sample(self, count: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(count * L, H, W, 3) uint8 frames, (count, L - 1, k * A) actions and the frames' precomputed
        ``features`` rows (None without) of ``count`` random segments."""
        s = self.draw(count, rng)
        frames = self.frame_rows(s)
        pix = torch.from_numpy(np.ascontiguousarray(self.pixels[frames.reshape(-1)]))
        act = torch.from_numpy(self.segment_actions(s))
        feats = None if self.features is None else torch.from_numpy(self.features[frames.reshape(-1)])
        return pix, act, feats

    def draw(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """The first rows of ``count`` random segments (``push_weight`` applied)."""
        return rng.choice(self.starts, size=count, p=self.p)

    def frame_rows(self, starts: np.ndarray) -> np.ndarray:
        """(count, L) rows of the segments' frames."""
        return starts[:, None] + self.k * np.arange(self.L)[None]

    def segment_actions(self, starts: np.ndarray) -> np.ndarray:
        """(count, L - 1, k * A) actions of the segments' steps (each step's k raw actions concatenated)."""
        rows = starts[:, None] + np.arange(self.k * (self.L - 1))[None]
        return np.ascontiguousarray(self.actions[rows].reshape(len(starts), self.L - 1, -1))


# ---------------------------------------------------------------------------
# Loss


def part_sigreg(emb: torch.Tensor, parts, num_proj: int, mode: str) -> torch.Tensor:
    """SIGReg of (S, L, D) embeddings: each latent part (lo, hi) tested on its own, averaged (see the module
    docstring for ``mode``)."""
    parts = list(parts) or [(0, emb.shape[-1])]
    if len(parts) > 1:
        return sum(part_sigreg(emb[..., lo:hi], [(0, hi - lo)], num_proj, mode) for lo, hi in parts) / len(parts)
    S, L, D = emb.shape
    if mode == "pooled":
        return sigreg(emb.reshape(1, S * L, D), num_projections=num_proj)
    if mode == "per_step":
        return sigreg(emb.transpose(0, 1), num_projections=num_proj)
    return 0.5 * (
        sigreg(emb.reshape(1, S * L, D), num_projections=num_proj)
        + sigreg(emb.transpose(0, 1), num_projections=num_proj)
    )


def horizon_losses(predictor, emb: torch.Tensor, act: torch.Tensor, rollout: int) -> list[torch.Tensor]:
    """MSE of the h-step open-loop rollout from every frame of (S, L, D) segments, for h = 1..``rollout``."""
    cur, losses = emb[:, :-1], []
    for h in range(1, rollout + 1):
        if h > 1:
            cur = cur[:, :-1]
        cur = predictor(cur, act[:, h - 1 :])
        losses.append(F.mse_loss(cur, emb[:, h:]))
    return losses


def first_start_losses(predictor, emb: torch.Tensor, act: torch.Tensor, rollout: int) -> list[torch.Tensor]:
    """MSE of the h-step open-loop rollout from each (S, L, D) segment's first frame, for h = 1..``rollout``: one
    rollout a segment, so its long horizons weigh as much as its short ones and a step costs ``rollout`` calls."""
    cur, losses = emb[:, 0], []
    for h in range(1, rollout + 1):
        cur = predictor(cur, act[:, h - 1])
        losses.append(F.mse_loss(cur, emb[:, h]))
    return losses


def horizon_weights(horizon: int, short: int, long_weight: float) -> list[float]:
    """Phase 1b's weight of each horizon h = 1..``horizon``: 1 for h <= ``short`` (phase 1's rollout),
    ``long_weight`` beyond it; the loss is the weighted sum over the weights' total (all 1: the plain mean)."""
    return [1.0 if h <= short else float(long_weight) for h in range(1, horizon + 1)]


def rollout_loss(
    model: WorldModel, pix: torch.Tensor, act: torch.Tensor, cfg: RecipeConfig, features: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[float]]:
    """(total, prediction, SIGReg, per-horizon prediction losses) for one batch of segments; ``features``: the
    frames' precomputed mass-map features (`KeypointEncoder.constant_features`)."""
    S, L = act.shape[0], act.shape[1] + 1
    D = model.encoder.latent_dim
    emb = (model.encoder(pix) if features is None else model.encoder(pix, mass_features=features)).reshape(S, L, D)
    parts = getattr(model.encoder, "regularized_parts", getattr(model.encoder, "parts", [(0, D)]))
    reg = part_sigreg(emb, parts, cfg.num_proj, cfg.sigreg_mode)
    losses = horizon_losses(model.predictor, emb, act, cfg.rollout)
    pred = sum(losses) / len(losses)
    return pred + cfg.sigreg * reg, pred, reg, [float(x.detach()) for x in losses]


def action_stats(actions: np.ndarray, frameskip: int) -> tuple[np.ndarray, np.ndarray]:
    """The predictor's action z-scoring: the raw actions' mean and std, tiled ``frameskip`` times."""
    std = actions.std(0)
    std = np.where(std < 1e-8, 1.0, std)  # a constant action column stays unscaled
    return np.tile(actions.mean(0), frameskip), np.tile(std, frameskip)


def lr_factor(step: int, frac: float, cfg: RecipeConfig) -> float:
    """Warm-up over ``cfg.warmup`` steps times a cosine from 1 to 5 % over the budget fraction ``frac``."""
    return min(1.0, (step + 1) / cfg.warmup) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


# ---------------------------------------------------------------------------
# The loop


def train_world_model(
    model: WorldModel,
    segments: Segments,
    config: RecipeConfig | None = None,
    *,
    validate: Callable[[WorldModel, bool], Mapping[str, Mapping[str, Any]]] | None = None,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
) -> RecipeResult:
    """Train ``model`` (its encoder and predictor, in place) with the recipe; see the module docstring.

    ``validate(model, final)`` returns {recording name: metrics}; it is called with ``final=False`` every
    ``eval_every`` CPU seconds (not at the end: the caller scores the final model itself). The first
    recording's ``one_step_ratio`` decides ``stop_if_no_gain``. The predictor's action statistics must be set
    before (`action_stats`).
    """
    cfg = (config or RecipeConfig()).validate()
    if segments.k != cfg.frameskip or segments.L != cfg.seg_len:
        raise JlawError("the segments' frameskip and length must be the config's")
    if model.frameskip != cfg.frameskip:
        raise JlawError(f"the model's frameskip {model.frameskip} is not the recipe's {cfg.frameskip}")
    say = say or (lambda m: None)
    dev = resolve_device(cfg.device)
    model.to(dev)
    enc_p, pred_p = list(model.encoder.parameters()), list(model.predictor.parameters())
    opt = torch.optim.AdamW(
        [{"params": enc_p, "weight_decay": cfg.wd_enc}, {"params": pred_p, "weight_decay": cfg.wd_pred}], lr=cfg.lr
    )
    budget = cfg.minutes * 60.0 if cfg.minutes is not None else None
    rng = np.random.default_rng(cfg.seed)
    res = RecipeResult(model, config=asdict(cfg))
    bar = None
    if progress:
        from jlaw_gtsam.core.progress import progress_bar

        total = cfg.steps if budget is None else int(math.ceil(budget))
        unit = "step" if budget is None else "cpu-s"
        bar = progress_bar(total=total, unit=unit, desc="world model")
    cpu, wall, step = 0.0, 0.0, 0
    next_eval = cfg.eval_every
    acc: list[list[float]] = []
    model.train()
    try:
        while (cpu < budget) if budget is not None else (step < cfg.steps):
            t0, w0 = time.process_time(), time.perf_counter()
            frac = cpu / budget if budget is not None else step / cfg.steps
            lr = cfg.lr * lr_factor(step, frac, cfg)
            for g in opt.param_groups:
                g["lr"] = lr
            pix, act, feats = segments.sample(cfg.segments, rng)
            if dev.type != "cpu":
                pix, act = pix.to(dev, non_blocking=True), act.to(dev, non_blocking=True)
                feats = None if feats is None else feats.to(dev, non_blocking=True)
            loss, pred_l, reg, per_h = rollout_loss(model, pix, act, cfg, feats)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            cpu += time.process_time() - t0
            wall += time.perf_counter() - w0
            value = float(loss.detach())
            if not math.isfinite(value):
                raise JlawError(f"training diverged at step {step}: loss is {value} (lower the lr or change --seed)")
            res.losses.append(value)
            acc.append([value, float(pred_l.detach()), float(reg.detach()), per_h[0], per_h[-1]])
            if bar is not None:
                bar.update(1 if budget is None else max(0, min(int(cpu), bar.total) - bar.n))
            if step % cfg.log_every == 0:
                m = np.mean(acc, 0)
                acc = []
                row = dict(
                    step=step, cpu_s=cpu, wall_s=wall, loss=m[0], pred=m[1], sigreg=m[2], h1=m[3], hK=m[4], lr=lr
                )
                res.train_curve.append({k: float(v) for k, v in row.items()})
                if bar is not None:
                    bar.set_postfix(loss=f"{m[0]:.4f}", pred=f"{m[1]:.4f}", sig=f"{m[2]:.3f}")
            more = (cpu < budget) if budget is not None else (step < cfg.steps)
            if validate is not None and cpu >= next_eval and more:
                t = time.perf_counter()
                model.to("cpu").eval()  # validation scores the model where the factor graph will run it
                val = {name: dict(v) for name, v in validate(model, False).items()}
                model.to(dev).train()
                dt = time.perf_counter() - t
                res.eval_seconds += dt
                next_eval += cfg.eval_every
                res.val_curve.append({"step": step, "cpu_s": cpu, "wall_s": wall, "val": val})
                first = next(iter(val.values()), {})
                ratio = first.get("one_step_ratio", math.nan)
                shown = (
                    ("probe_r2_block_xy", "block R2"),
                    ("probe_r2_block_angle_cos_sin", "angle R2"),
                    ("block_after_16", "block after 16 / hold"),
                )
                extra = "".join(f", {label} {first[k]:.3f}" for k, label in shown if k in first)
                say(f"validation at {cpu:.0f} CPU-s (step {step}, {dt:.0f} s): one-step / identity {ratio:.4f}{extra}")
                done_frac = cpu / budget if budget is not None else step / cfg.steps
                if cfg.stop_if_no_gain and done_frac >= 0.25 and not ratio < 1.0:
                    say(f"stopping: the predictor does not beat identity on validation ({ratio:.4f})")
                    res.stopped_early = True
                    break
    finally:
        if bar is not None:
            bar.close()
        model.to("cpu")  # also when a step fails: the caller's model is never left on the GPU
    if acc:
        m = np.mean(acc, 0)
        res.train_curve.append(
            dict(step=step, cpu_s=cpu, wall_s=wall, loss=m[0], pred=m[1], sigreg=m[2], h1=m[3], hK=m[4], lr=lr)
        )
        res.train_curve[-1] = {k: float(v) for k, v in res.train_curve[-1].items()}
    model.to("cpu").eval()
    res.steps, res.cpu_seconds, res.wall_seconds = step, cpu, wall
    return res


def phase_1b_segments(segments: Segments, config: RecipeConfig) -> Segments:
    """The segments phase 1b draws: ``segments`` themselves, or longer ones when ``predictor_rollout`` + 1
    exceeds their length, one raw step apart with ``predictor_substeps`` (``config`` resolved by ``validate``)."""
    frameskip = 1 if config.predictor_substeps else None
    try:
        return segments.with_length(max(segments.L, config.predictor_rollout + 1), frameskip=frameskip)
    except JlawError as e:  # short episodes: say which setting sets the length
        horizon = config.predictor_rollout
        raise JlawError(f"{e}: phase 1b's horizon is predictor_rollout = {horizon} (--predictor-rollout)") from None


def raw_step_predictor(predictor: torch.nn.Module, actions: np.ndarray, config: RecipeConfig) -> torch.nn.Module:
    """Phase 1b's fresh raw-step predictor under ``predictor_substeps``: ``predictor``'s kind and latent size,
    width ``substep_hidden``, depth ``substep_depth`` (default ``predictor``'s), dropout ``substep_dropout``,
    one raw action wide (z-scored by ``actions``' statistics), its residual head at zero (P = identity at the
    start: an ordinary head's random residual, composed over the rollout's raw steps, starts the loss orders of
    magnitude too high; docs/world_model.md "Substeps"). Initialised from torch's generator seeded with
    ``config.seed``. A ``SubstepPredictor`` (a substep checkpoint's, phase 1b run again on its encoder) gives its
    raw step's kind and depth."""

    from jlaw_gtsam.models.predictor import SubstepPredictor, build_predictor

    if isinstance(predictor, SubstepPredictor):
        predictor = predictor.step
    cfg = {k: v for k, v in predictor.config().items() if k not in ("action_mean", "action_std")}
    if cfg.get("kind") != "resmlp":
        raise JlawError(f"predictor_substeps needs the resmlp predictor, not {cfg.get('kind')!r}")
    cfg.update(hidden=int(config.substep_hidden), zero_init=True, action_dim=int(actions.shape[1]))
    if config.substep_depth is not None:
        cfg["depth"] = int(config.substep_depth)
    cfg.pop("dropout", None)
    if config.substep_dropout:
        cfg["dropout"] = float(config.substep_dropout)
    torch.manual_seed(config.seed)
    step = build_predictor(cfg)
    step.set_action_stats(*action_stats(actions, 1))
    return step


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware (a CPU without AVX512-BF16 or AMX emulates them,
    slower than float32)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def phase_1b_precision(
    precision: str, device: torch.device, say: Callable[[str], None]
) -> Callable[[], contextlib.AbstractContextManager]:
    """The context phase 1b's forward passes run in: nothing for "fp32", torch autocast to bfloat16 for "bf16"
    (matrix products in bfloat16; layer norms, losses, weights and AdamW stay float32), with a warning where the
    hardware only emulates bfloat16."""
    if precision == "fp32":
        return contextlib.nullcontext
    if not native_bf16(device):
        say(
            f"warning: {device} has no native bfloat16; phase 1b in bf16 will be slower than in fp32 there "
            "(--predictor-precision fp32)"
        )
    return lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def fit_predictor(
    model: WorldModel,
    segments: Segments,
    latents: np.ndarray,
    config: RecipeConfig,
    *,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
    extra_loss: Callable[[torch.nn.Module, torch.Tensor, torch.Tensor, np.random.Generator], torch.Tensor]
    | None = None,
) -> dict[str, Any]:
    """Phase 1b: the predictor alone, on ``latents`` (N, D) of every frame of ``segments`` by the frozen encoder.

    Why: a joint step pays the encoder for every frame, so phase 1 shows the predictor few transitions (16
    segments a step); on cached latents a step of ``predictor_segments`` segments costs about as much, and the
    latents it must predict no longer move. The rollout loss over h = 1..``predictor_rollout`` steps from every
    frame of a segment, or from its first frame only (``predictor_starts``; no SIGReg:
    the encoder is fixed; a horizon beyond ``seg_len`` - 1 draws segments of ``predictor_rollout`` + 1 frames from
    the same episodes), AdamW at ``predictor_lr`` (warm-up, cosine to 5 %) for ``predictor_minutes`` CPU minutes
    or ``predictor_steps`` steps, on ``device`` (the predictor comes back on the CPU);
    batches from the same segment distribution (``push_weight``). ``extra_loss(predictor, emb, act, rng)``, for
    research on other losses (experiments/world_model_refit_predictor.py), is added to every step's loss; it gets
    the batch's (S, L, D) latents and (S, L - 1, A) actions (on ``device``) and the batch generator. Returns the
    steps, CPU and wall seconds, the device, the horizon, the segment length and the training curve."""
    cfg = config.validate()
    if len(latents) != len(segments.pixels):
        raise JlawError(f"latents has {len(latents)} rows for {len(segments.pixels)} frames")
    say = say or (lambda m: None)
    horizon, segments = cfg.predictor_rollout, phase_1b_segments(segments, cfg)
    raw = cfg.predictor_substeps
    weights = horizon_weights(horizon, cfg.rollout * (cfg.frameskip if raw else 1), cfg.predictor_long_weight)
    total_weight = sum(weights)
    rollouts = first_start_losses if cfg.predictor_starts == "first" else horizon_losses
    pred = raw_step_predictor(model.predictor, segments.actions, cfg) if raw else model.predictor
    dev = resolve_device(cfg.device)
    precision = phase_1b_precision(cfg.predictor_precision, dev, say)
    pred.to(dev)
    Z = torch.as_tensor(np.asarray(latents, dtype=np.float32)).to(dev)
    opt = torch.optim.AdamW(pred.parameters(), lr=cfg.predictor_lr, weight_decay=cfg.wd_pred)
    rng = np.random.default_rng([cfg.seed, 1])
    n_steps, S = cfg.predictor_steps, cfg.predictor_segments
    budget = None if n_steps is not None else cfg.predictor_minutes * 60.0
    bar = None
    if progress:
        from jlaw_gtsam.core.progress import progress_bar

        total, unit = (n_steps, "step") if budget is None else (int(math.ceil(budget)), "cpu-s")
        bar = progress_bar(total=total, unit=unit, desc="predictor")
    cpu, wall, step, curve, acc = 0.0, 0.0, 0, [], []

    def more() -> bool:
        return step < n_steps if budget is None else cpu < budget

    pred.train()
    try:
        while more():
            t0, w0 = time.process_time(), time.perf_counter()
            lr = cfg.predictor_lr * lr_factor(step, step / n_steps if budget is None else cpu / budget, cfg)
            for g in opt.param_groups:
                g["lr"] = lr
            s = segments.draw(S, rng)
            emb = Z[torch.from_numpy(segments.frame_rows(s)).to(dev)]
            act = torch.from_numpy(segments.segment_actions(s)).float().to(dev)
            with precision():
                losses = rollouts(pred, emb, act, horizon)
                loss = sum(w * x for w, x in zip(weights, losses)) / total_weight
                if extra_loss is not None:
                    loss = loss + extra_loss(pred, emb, act, rng)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(pred.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            value = float(loss.detach())  # on a GPU this waits for the step: the clocks below measure it
            cpu += time.process_time() - t0
            wall += time.perf_counter() - w0
            if not math.isfinite(value):
                raise JlawError(f"phase 1b diverged at step {step}: loss is {value} (lower --predictor-lr)")
            acc.append([value, float(losses[0].detach()), float(losses[-1].detach())])
            if step % cfg.log_every == 0 or not more():
                m = np.mean(acc, 0)
                acc = []
                row = dict(step=step, cpu_s=cpu, wall_s=wall, pred=float(m[0]), h1=float(m[1]), hK=float(m[2]), lr=lr)
                curve.append(row)
                if bar is not None:
                    bar.set_postfix(pred=f"{m[0]:.4f}")
            if bar is not None:
                bar.update(1 if budget is None else max(0, min(int(cpu), bar.total) - bar.n))
    finally:
        if bar is not None:
            bar.close()
        pred.to("cpu")  # back where the factor graph runs it, also when a step failed
    pred.eval()
    unit = " raw" if raw else ""
    where = "" if dev.type == "cpu" else f" on {dev}"
    arithmetic = "" if cfg.predictor_precision == "fp32" else f", {cfg.predictor_precision}"
    say(
        f"phase 1b done: {step} predictor steps of {S} segments ({horizon}{unit}-step rollouts{arithmetic}){where}, "
        f"{cpu:.0f} CPU-s, {wall:.0f} s wall"
    )
    if raw:  # the model step's P(z, a) is the raw-step predictor composed over its raw actions
        from jlaw_gtsam.models.predictor import SubstepPredictor

        model.predictor = SubstepPredictor(pred, cfg.frameskip).eval()
    return {
        "steps": step,
        "cpu_seconds": cpu,
        "train_wall_seconds": wall,
        "device": str(dev),
        "precision": cfg.predictor_precision,
        "rollout": horizon,
        "substeps": cfg.frameskip if raw else None,
        "long_weight": cfg.predictor_long_weight,
        "starts": cfg.predictor_starts,
        "seg_len": segments.L,
        "curve": curve,
    }


__all__ = [
    "fit_predictor",
    "phase_1b_segments",
    "raw_step_predictor",
    "horizon_weights",
    "first_start_losses",
    "horizon_losses",
    "PREDICTOR_STARTS",
    "PREDICTOR_PRECISIONS",
    "native_bf16",
    "RecipeConfig",
    "RecipeResult",
    "Segments",
    "train_world_model",
    "rollout_loss",
    "part_sigreg",
    "action_stats",
    "lr_factor",
    "SIGREG_MODES",
]
