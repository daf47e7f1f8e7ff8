"""Networks in latent space: action-conditioned predictors ``P`` and measurement decoders ``h``.

The factor graph calls a predictor as ``P(z, a)`` with ``z`` (B, D) and ``a``
(B, A), returning (B, D): a single latent in, the next latent out. Actions
are passed *raw*: every predictor z-scores them inside with the statistics
it was trained with (``action_mean`` / ``action_std``, kept in its config and
so in the checkpoint's ``config.json``).

- ``MLPPredictor`` (the default, ``kind="mlp"``): ``P(z, a) = z + MLP([z, a])``
  with the last layer initialised to zero (so it starts as the identity).
  History 1. Works under ``torch.func.vmap(torch.func.jvp(...))``, which is how
  the graph computes its Jacobians.
- ``ResMLPPredictor`` (``kind="resmlp"``): ``P(z, a) = z + head(...)`` over
  residual LayerNorm-MLP blocks (width 512, depth 3), ordinary initialisation;
  the PushT world model's predictor (docs/pusht.md "World model").
- ``TransformerPredictor`` (``kind="transformer"``): the LeWM predictor. A
  causal transformer over a history of ``history`` frames (3 in LeWM, 6
  blocks, 16 heads of 64), each frame's action injected into its token by
  AdaLN-zero (``x + gate * f(LN(x) * (1 + scale) + shift)``, the modulation
  linear initialised to zero), actions embedded by a small MLP over
  ``frameskip x action_dim`` inputs (10 in LeWM), learned frame positions,
  final LayerNorm, then a projector MLP (BatchNorm) like the encoder's.
  ``forward(z_seq, a_seq)`` takes (B, T, D) and (B, T, A) with T <= history
  and returns (B, T, D): output t predicts the latent of frame t + 1 from
  frames 0..t (causal).
- ``SingleStepPredictor(transformer)``: the adapter the graph needs. Its
  ``forward(z, a)`` runs the transformer on a history of ONE frame
  (``T = 1``: position 0, the frame's own action), i.e. exactly the
  first-position prediction the transformer is trained on. The graph's
  transition factors link consecutive latents only, so longer histories are
  not visible to it; use ``TransformerPredictor.forward`` directly for
  history rollouts.
- ``MLPDecoder`` (``kind="mlp_decoder"``): ``h(s)`` for a measurement vector
  ``s`` (B, S) -> (B, D), with ``s`` z-scored inside (``input_mean`` /
  ``input_std``).

- ``EnsemblePredictor`` (``kind="ensemble"``): the weighted mean of several
  history-1 predictors on one latent space (members' configs nested in its
  own, their weights under ``members.<i>.``).
- ``SubstepPredictor`` (``kind="substep"``): a raw-step predictor composed
  over the frameskip raw actions of one model step.

``transition_network(predictor)`` returns the ``P(z, a)`` module for either
predictor. ``build_predictor`` / ``build_decoder`` rebuild from ``config()``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.fx
import torch.nn.functional as F
from torch import nn

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_rate
from jlaw_gtsam.models.encoder import ProjectorMLP, construct
from jlaw_gtsam.models.networks import MeasurementDecoder, PoseDecoder, ResidualMLPPredictor

# ---------------------------------------------------------------------------
# Standardisation of raw inputs (actions, measurements)


def _stats_tensor(values, dim: int, default: float, what: str) -> torch.Tensor:
    if values is None:
        return torch.full((dim,), float(default))
    t = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
    if t.numel() != dim:
        raise JlawError(f"{what} has {t.numel()} entries, expected {dim}")
    if not torch.all(torch.isfinite(t)):
        raise JlawError(f"{what} contains NaN or Inf")
    return t.to(torch.float32)


class _Standardize(nn.Module):
    """(x - mean) / std over the last axis; the statistics are buffers kept out of the state dict (in the config)."""

    def __init__(self, dim: int, mean=None, std=None, what: str = "input"):
        super().__init__()
        self.dim, self.what = int(dim), what
        self.register_buffer("mean", _stats_tensor(mean, dim, 0.0, f"{what}_mean"), persistent=False)
        std_t = _stats_tensor(std, dim, 1.0, f"{what}_std")
        if torch.any(std_t <= 0):
            raise JlawError(f"{what}_std must be positive")
        self.register_buffer("std", std_t, persistent=False)

    def set(self, mean, std):
        mean_t = _stats_tensor(mean, self.dim, 0.0, f"{self.what}_mean")
        std_t = _stats_tensor(std, self.dim, 1.0, f"{self.what}_std")
        if torch.any(std_t <= 0):
            raise JlawError(f"{self.what}_std must be positive")
        self.mean.copy_(mean_t.to(self.mean))
        self.std.copy_(std_t.to(self.std))

    def stats(self) -> dict[str, list[float]]:
        return {f"{self.what}_mean": self.mean.double().tolist(), f"{self.what}_std": self.std.double().tolist()}

    def forward(self, x) -> torch.Tensor:
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)


def _check_last_dim(x: torch.Tensor, dim: int, what: str):
    if x.shape[-1] != dim:
        raise JlawError(f"{what} has last dimension {x.shape[-1]}, expected {dim} (shape {tuple(x.shape)})")


# A leaf for torch.fx (the traced tangent pass of factors/jacobians.py runs it on the values, with no tangent),
# so that the check does not stop the predictors from being traced.
_check_last_dim.jlaw_value_check = True
torch.fx.wrap("_check_last_dim")


# ---------------------------------------------------------------------------
# MLP predictor (default)


class MLPPredictor(nn.Module):
    """P(z, a) = z + MLP([z, (a - mean) / std]) with GELU hidden layers; history 1."""

    kind = "mlp"
    history = 1

    def __init__(
        self, latent_dim: int, action_dim: int, hidden: int = 256, depth: int = 2, action_mean=None, action_std=None
    ):
        super().__init__()
        if depth < 1:
            raise JlawError(f"MLPPredictor depth must be >= 1, got {depth}")
        self.latent_dim, self.action_dim = int(latent_dim), int(action_dim)
        self._cfg = dict(latent_dim=self.latent_dim, action_dim=self.action_dim, hidden=int(hidden), depth=int(depth))
        self.action_norm = _Standardize(action_dim, action_mean, action_std, "action")
        layers: list[nn.Module] = []
        sizes = [latent_dim + action_dim] + [int(hidden)] * depth
        for i in range(depth):
            layers += [nn.Linear(sizes[i], sizes[i + 1]), nn.GELU()]
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(int(hidden), latent_dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg, **self.action_norm.stats()}

    def set_action_stats(self, mean, std) -> None:
        self.action_norm.set(mean, std)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        _check_last_dim(z, self.latent_dim, "latent z")
        _check_last_dim(a, self.action_dim, "action a")
        a = self.action_norm(a.to(z.dtype))
        return z + self.head(self.body(torch.cat([z, a], dim=-1)))

    def forward_sequence(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, D), (B, T, A) -> (B, T, D): output t predicts frame t + 1 from frame t alone."""
        return self(z_seq, a_seq)  # the MLP acts on the last axis, any leading axes


class ResMLPPredictor(nn.Module):
    """P(z, a) = z + head(GELU(LN(blocks(inp([z, (a - mean) / std]))))); history 1.

    ``depth`` residual blocks ``h + W2 GELU(W1 LN(h))`` of width ``hidden``. The head starts from torch's
    ordinary initialisation (``zero_init=False``, the default) and the recipe puts no weight decay on it, so
    nothing pulls the model towards the identity (the PushT world model, docs/pusht.md "World model").
    ``dropout`` > 0 drops each block's residual branch in training mode only (a regulariser tried against the
    fit-generalisation gap, docs/world_model.md); the config keeps it only when it is not 0, so checkpoints
    without it load as before.
    """

    kind = "resmlp"
    history = 1

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        hidden: int = 512,
        depth: int = 3,
        zero_init: bool = False,
        action_mean=None,
        action_std=None,
        dropout: float = 0.0,
    ):
        super().__init__()
        if depth < 0:
            raise JlawError(f"ResMLPPredictor depth must be >= 0, got {depth}")
        dropout = check_rate(dropout, "ResMLPPredictor dropout")
        self.latent_dim, self.action_dim = int(latent_dim), int(action_dim)
        self._cfg = dict(
            latent_dim=self.latent_dim,
            action_dim=self.action_dim,
            hidden=int(hidden),
            depth=int(depth),
            zero_init=bool(zero_init),
        )
        if dropout:
            self._cfg["dropout"] = dropout
        # no parameters, so the state dict is the same at any rate; None keeps the factor graph's forward as before
        self.drop = nn.Dropout(dropout) if dropout else None
        self.action_norm = _Standardize(action_dim, action_mean, action_std, "action")
        H = int(hidden)
        self.inp = nn.Linear(self.latent_dim + self.action_dim, H)
        self.blocks = nn.ModuleList(
            [nn.Sequential(nn.LayerNorm(H), nn.Linear(H, H), nn.GELU(), nn.Linear(H, H)) for _ in range(int(depth))]
        )
        self.out_norm = nn.LayerNorm(H)
        self.head = nn.Linear(H, self.latent_dim)
        if zero_init:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg, **self.action_norm.stats()}

    def set_action_stats(self, mean, std) -> None:
        self.action_norm.set(mean, std)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        _check_last_dim(z, self.latent_dim, "latent z")
        _check_last_dim(a, self.action_dim, "action a")
        a = self.action_norm(a.to(z.dtype))
        h = self.inp(torch.cat([z, a], dim=-1))
        for blk in self.blocks:
            h = h + (blk(h) if self.drop is None else self.drop(blk(h)))
        return z + self.head(F.gelu(self.out_norm(h)))

    def forward_sequence(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, D), (B, T, A) -> (B, T, D): output t predicts frame t + 1 from frame t alone."""
        return self(z_seq, a_seq)


# ---------------------------------------------------------------------------
# LeWM-style transformer predictor


class ActionEncoder(nn.Module):
    """Per-frame action embedding: Linear(A, A_s) -> Linear(A_s, scale * D) -> SiLU -> Linear(scale * D, D)."""

    def __init__(self, action_dim: int, emb_dim: int, smoothed_dim: int | None = None, mlp_scale: int = 4):
        super().__init__()
        smoothed_dim = int(smoothed_dim or action_dim)
        self.smooth = nn.Linear(action_dim, smoothed_dim)
        self.fc1 = nn.Linear(smoothed_dim, mlp_scale * emb_dim)
        self.fc2 = nn.Linear(mlp_scale * emb_dim, emb_dim)

    def forward(self, a) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(self.smooth(a))))


class CausalSelfAttention(nn.Module):
    """LayerNorm, fused bias-free qkv, causal softmax attention (written out: vmap/jvp friendly), output linear."""

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float = 0.0):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dim_head, self.dropout = heads, dim_head, float(dropout)
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.out = nn.Linear(inner, dim)

    def forward(self, x) -> torch.Tensor:
        B, T, _ = x.shape
        q, k, v = self.qkv(self.norm(x)).chunk(3, dim=-1)

        def split(t):
            return t.reshape(B, T, self.heads, self.dim_head).transpose(1, 2)  # (B, h, T, dh)

        q, k, v = split(q), split(k), split(v)
        scores = (q @ k.transpose(-1, -2)) * (self.dim_head**-0.5)
        mask = torch.ones(T, T, dtype=torch.bool, device=x.device).triu(1)
        scores = scores.masked_fill(mask, float("-inf"))
        attn = scores.softmax(dim=-1)
        if self.training and self.dropout > 0:
            attn = F.dropout(attn, self.dropout)
        out = (attn @ v).transpose(1, 2).reshape(B, T, self.heads * self.dim_head)
        return F.dropout(self.out(out), self.dropout, self.training)


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.dropout = float(dropout)

    def forward(self, x) -> torch.Tensor:
        h = F.dropout(F.gelu(self.fc1(self.norm(x))), self.dropout, self.training)
        return F.dropout(self.fc2(h), self.dropout, self.training)


class AdaLNBlock(nn.Module):
    """Transformer block with AdaLN-zero conditioning on c (same shape as x)."""

    def __init__(self, dim: int, heads: int, dim_head: int, mlp_dim: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = CausalSelfAttention(dim, heads, dim_head, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = FeedForward(dim, mlp_dim, dropout)
        self.modulation = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x, c) -> torch.Tensor:
        # chunk order: shift, scale, gate for attention, then shift, scale, gate for the MLP
        s1, m1, g1, s2, m2, g2 = self.modulation(F.silu(c)).chunk(6, dim=-1)
        x = x + g1 * self.attn(self.norm1(x) * (1 + m1) + s1)
        return x + g2 * self.mlp(self.norm2(x) * (1 + m2) + s2)


class TransformerPredictor(nn.Module):
    """Causal AdaLN-zero transformer over up to ``history`` frames; see the module docstring."""

    kind = "transformer"

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        history: int = 3,
        depth: int = 6,
        heads: int = 16,
        dim_head: int = 64,
        mlp_dim: int = 2048,
        hidden_dim: int | None = None,
        action_smoothed_dim: int | None = None,
        action_mlp_scale: int = 4,
        dropout: float = 0.0,
        out_projector_hidden: int = 2048,
        action_mean=None,
        action_std=None,
    ):
        super().__init__()
        if history < 1 or depth < 1 or heads < 1:
            raise JlawError(
                f"TransformerPredictor needs history, depth and heads >= 1 (got {history}, {depth}, {heads})"
            )
        D = int(latent_dim)
        H = int(hidden_dim or D)
        self.latent_dim, self.action_dim, self.history = D, int(action_dim), int(history)
        self._cfg = dict(
            latent_dim=D,
            action_dim=int(action_dim),
            history=int(history),
            depth=int(depth),
            heads=int(heads),
            dim_head=int(dim_head),
            mlp_dim=int(mlp_dim),
            hidden_dim=H,
            action_smoothed_dim=int(action_smoothed_dim or action_dim),
            action_mlp_scale=int(action_mlp_scale),
            dropout=float(dropout),
            out_projector_hidden=int(out_projector_hidden),
        )
        self.action_norm = _Standardize(action_dim, action_mean, action_std, "action")
        self.action_encoder = ActionEncoder(int(action_dim), D, action_smoothed_dim, int(action_mlp_scale))
        self.pos_embed = nn.Parameter(torch.randn(1, int(history), D))
        self.input_proj = nn.Linear(D, H) if H != D else nn.Identity()
        self.cond_proj = nn.Linear(D, H) if H != D else nn.Identity()
        self.blocks = nn.ModuleList(
            [AdaLNBlock(H, int(heads), int(dim_head), int(mlp_dim), float(dropout)) for _ in range(int(depth))]
        )
        self.norm = nn.LayerNorm(H)
        self.output_proj = nn.Linear(H, D) if H != D else nn.Identity()
        if out_projector_hidden and out_projector_hidden > 0:
            self.out_projector = ProjectorMLP(D, int(out_projector_hidden), D)
        else:
            self.out_projector = nn.Identity()

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg, **self.action_norm.stats()}

    def set_action_stats(self, mean, std) -> None:
        self.action_norm.set(mean, std)

    def forward(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        if z_seq.ndim != 3 or a_seq.ndim != 3 or a_seq.shape[:2] != z_seq.shape[:2]:
            raise JlawError(
                f"TransformerPredictor takes z (B, T, D) and a (B, T, A), got {tuple(z_seq.shape)} "
                f"and {tuple(a_seq.shape)}; use SingleStepPredictor for P(z, a) on (B, D)"
            )
        T = z_seq.shape[1]
        if not 1 <= T <= self.history:
            raise JlawError(f"history of {T} frames given, the predictor handles 1 to {self.history}")
        _check_last_dim(z_seq, self.latent_dim, "latent z")
        _check_last_dim(a_seq, self.action_dim, "action a")
        c = self.cond_proj(self.action_encoder(self.action_norm(a_seq.to(z_seq.dtype))))
        x = self.input_proj(z_seq + self.pos_embed[:, :T])
        for blk in self.blocks:
            x = blk(x, c)
        return self.out_projector(self.output_proj(self.norm(x)))

    def forward_sequence(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """Like ``forward`` but for any T: windows of ``history`` frames slide over longer sequences."""
        T = z_seq.shape[1]
        if T <= self.history:
            return self(z_seq, a_seq)
        outs = [self(z_seq[:, : self.history], a_seq[:, : self.history])]
        for t in range(self.history, T):
            lo = t - self.history + 1
            outs.append(self(z_seq[:, lo : t + 1], a_seq[:, lo : t + 1])[:, -1:])
        return torch.cat(outs, dim=1)


class SingleStepPredictor(nn.Module):
    """P(z, a) for the factor graph from a history model: ``forward(z (B, D), a (B, A)) -> (B, D)`` with history 1."""

    def __init__(self, model: TransformerPredictor):
        super().__init__()
        self.model = model
        self.latent_dim, self.action_dim = model.latent_dim, model.action_dim

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.model(z.unsqueeze(-2), a.unsqueeze(-2)).squeeze(-2)


def _as_predictor(m, what: str) -> nn.Module:
    """``m``, or the predictor its ``config()`` dict rebuilds; refused unless it is one of this module's."""
    if isinstance(m, dict):
        m = build_predictor(m)
    if not isinstance(m, nn.Module) or not callable(getattr(m, "config", None)):
        raise JlawError(f"{what} is a {type(m).__name__}, not a predictor of jlaw_gtsam.models")
    return m


class EnsemblePredictor(nn.Module):
    """P(z, a) = sum_i w_i P_i(z, a): the weighted mean of history-1 predictors on one latent space.

    Why: members trained apart agree where the data pin the dynamics down and disagree where they do not
    (the block under fast contacts), so their mean hedges long rollouts while a short step stays sharp
    (docs/world_model.md "Ensembles of predictors"). ``members``: predictors or their ``config()`` dicts;
    ``weights``: one positive number each (default equal), normalised to sum to 1.
    """

    kind = "ensemble"
    history = 1

    def __init__(self, members, weights=None):
        super().__init__()
        members = list(members)
        if not members:
            raise JlawError("an ensemble predictor needs at least one member")
        built = []
        for i, m in enumerate(members):
            m = _as_predictor(m, f"ensemble member {i}")
            if isinstance(m, EnsemblePredictor) or int(getattr(m, "history", 1)) != 1:
                raise JlawError(f"ensemble member {i} ({m.kind}) must be a history-1 predictor, not an ensemble")
            built.append(m)
        dims = {(int(m.latent_dim), int(m.action_dim)) for m in built}
        if len(dims) != 1:
            raise JlawError(f"ensemble members disagree on (latent_dim, action_dim): {sorted(dims)}")
        ((self.latent_dim, self.action_dim),) = dims
        w = [1.0] * len(built) if weights is None else [float(x) for x in weights]
        if len(w) != len(built) or not all(x > 0 and x < float("inf") for x in w):
            raise JlawError(f"ensemble weights must be {len(built)} positive finite numbers, got {weights}")
        total = sum(w)
        self.weights = [x / total for x in w]
        self.members = nn.ModuleList(built)

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "members": [m.config() for m in self.members], "weights": list(self.weights)}

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        out = self.weights[0] * self.members[0](z, a)
        for w, m in zip(self.weights[1:], self.members[1:]):
            out = out + w * m(z, a)
        return out

    def forward_sequence(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, D), (B, T, A) -> (B, T, D), as each member's: output t predicts frame t + 1 from frame t."""
        return self(z_seq, a_seq)


class SubstepPredictor(nn.Module):
    """P(z, a) = p(...p(p(z, a_1), a_2)..., a_k): a raw-step predictor ``step`` composed over the k raw actions
    of one model step (``a`` their concatenation, k x ``step.action_dim`` wide).

    Why: with frameskip 5 a fast push starts and ends inside one model step; a raw-step predictor sees the
    contact at the frame rate of the recording and is trained on every raw frame's latent
    (docs/world_model.md "Substeps"). ``step``: a history-1 predictor or its ``config()`` dict.
    """

    kind = "substep"
    history = 1

    def __init__(self, step, substeps: int):
        super().__init__()
        step = _as_predictor(step, "a substep predictor's step")
        if int(getattr(step, "history", 1)) != 1:
            raise JlawError(f"a substep predictor's step must have history 1, not {step.history}")
        if isinstance(substeps, bool) or int(substeps) != substeps or int(substeps) < 1:
            raise JlawError(f"substeps must be a positive integer, got {substeps!r}")
        self.step, self.substeps = step, int(substeps)
        self.latent_dim, self.raw_action_dim = int(step.latent_dim), int(step.action_dim)
        self.action_dim = self.substeps * self.raw_action_dim

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "step": self.step.config(), "substeps": self.substeps}

    def set_action_stats(self, mean, std) -> None:
        """Sets the raw step's statistics from a raw action's (length ``raw_action_dim``) or a model step's
        (length ``action_dim``, the same raw statistics once per raw action: one step standardises every one)."""
        A, k = self.raw_action_dim, self.substeps
        parts = []
        for name, v in (("mean", mean), ("std", std)):
            v = np.asarray(v, np.float64).reshape(-1)
            if len(v) == self.action_dim and k > 1:
                raw = v.reshape(k, A)
                if not np.allclose(raw, raw[0], rtol=1e-9, atol=0.0):
                    raise JlawError(
                        f"a substep predictor standardises each of its {k} raw actions the same way: the action "
                        f"{name} must repeat one raw action's {A} values, got {np.round(v, 6).tolist()}"
                    )
                v = raw[0]
            elif len(v) != A:
                raise JlawError(
                    f"action {name} has {len(v)} values; a substep predictor takes {A} (one raw action) or "
                    f"{self.action_dim} ({k} raw actions)"
                )
            parts.append(v)
        self.step.set_action_stats(*parts)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        _check_last_dim(a, self.action_dim, "action a")
        A = self.raw_action_dim
        for i in range(self.substeps):
            z = self.step(z, a[..., i * A : (i + 1) * A])
        return z

    def forward_sequence(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, D), (B, T, A) -> (B, T, D): output t predicts frame t + 1 from frame t alone."""
        return self(z_seq, a_seq)


def model_action_stats(predictor: nn.Module) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The statistics a predictor standardises a model step's action with, as (mean, std) of length
    ``action_dim`` (None where its config keeps none): a `SubstepPredictor`'s are its raw step's, once for each
    raw action of the step."""
    cfg, reps = predictor.config(), 1
    if cfg.get("kind") == SubstepPredictor.kind:
        cfg, reps = cfg["step"], int(cfg["substeps"])
    return tuple(
        np.tile(np.asarray(cfg[name], np.float64), reps) if name in cfg else None
        for name in ("action_mean", "action_std")
    )


def transition_network(predictor: nn.Module) -> nn.Module:
    """The module the graph calls as P(z, a) with (B, D), (B, A) -> (B, D)."""
    if isinstance(predictor, TransformerPredictor):
        return SingleStepPredictor(predictor)
    return predictor


# ---------------------------------------------------------------------------
# Measurement decoder h(s)


class MLPDecoder(nn.Module):
    """h(s) = MLP((s - mean) / std): a recorded measurement vector (B, S) -> latent (B, D)."""

    kind = "mlp_decoder"

    def __init__(
        self, input_dim: int, latent_dim: int, hidden: int = 128, depth: int = 2, input_mean=None, input_std=None
    ):
        super().__init__()
        self.input_dim, self.latent_dim = int(input_dim), int(latent_dim)
        self._cfg = dict(input_dim=self.input_dim, latent_dim=self.latent_dim, hidden=int(hidden), depth=int(depth))
        self.input_norm = _Standardize(input_dim, input_mean, input_std, "input")
        layers: list[nn.Module] = []
        sizes = [self.input_dim] + [int(hidden)] * int(depth)
        for i in range(int(depth)):
            layers += [nn.Linear(sizes[i], sizes[i + 1]), nn.GELU()]
        layers.append(nn.Linear(sizes[-1], self.latent_dim))
        self.net = nn.Sequential(*layers)

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg, **self.input_norm.stats()}

    def set_input_stats(self, mean, std) -> None:
        self.input_norm.set(mean, std)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        _check_last_dim(s, self.input_dim, "measurement s")
        return self.net(self.input_norm(s))


# ---------------------------------------------------------------------------
# Construction from config dicts

PREDICTORS = {
    "mlp": MLPPredictor,
    "resmlp": ResMLPPredictor,
    "transformer": TransformerPredictor,
    ResidualMLPPredictor.kind: ResidualMLPPredictor,
    "ensemble": EnsemblePredictor,
    "substep": SubstepPredictor,
}
DECODERS = {"mlp_decoder": MLPDecoder, PoseDecoder.kind: PoseDecoder, MeasurementDecoder.kind: MeasurementDecoder}


def lewm_predictor_config(action_dim: int = 10, latent_dim: int = 192) -> dict[str, Any]:
    """The LeWM predictor: history 3, 6 blocks, 16 heads of 64, MLP 2048, projector 2048, 10 action inputs."""
    return dict(
        kind="transformer",
        latent_dim=latent_dim,
        action_dim=action_dim,
        history=3,
        depth=6,
        heads=16,
        dim_head=64,
        mlp_dim=2048,
        out_projector_hidden=2048,
        dropout=0.1,
    )


def build_predictor(config: dict[str, Any] | None = None, **overrides) -> nn.Module:
    """A predictor from ``{"kind": "mlp" | "transformer", "latent_dim": D, "action_dim": A, ...}``."""
    cfg = dict(config or {})
    cfg.update(overrides)
    kind = cfg.pop("kind", "mlp")
    if kind not in PREDICTORS:
        raise JlawError(f"unknown predictor kind {kind!r}; expected one of {sorted(PREDICTORS)}")
    return construct(PREDICTORS[kind], cfg, f"{kind} predictor")


def build_decoder(config: dict[str, Any] | None = None, **overrides) -> nn.Module:
    """A decoder from ``{"kind": "mlp_decoder", "input_dim": S, "latent_dim": D, ...}``."""
    cfg = dict(config or {})
    cfg.update(overrides)
    kind = cfg.pop("kind", "mlp_decoder")
    if kind not in DECODERS:
        raise JlawError(f"unknown decoder kind {kind!r}; expected one of {sorted(DECODERS)}")
    return construct(DECODERS[kind], cfg, f"{kind} decoder")


__all__ = [
    "MLPPredictor",
    "ResMLPPredictor",
    "TransformerPredictor",
    "SingleStepPredictor",
    "EnsemblePredictor",
    "SubstepPredictor",
    "MLPDecoder",
    "ActionEncoder",
    "AdaLNBlock",
    "transition_network",
    "model_action_stats",
    "build_predictor",
    "build_decoder",
    "lewm_predictor_config",
]
