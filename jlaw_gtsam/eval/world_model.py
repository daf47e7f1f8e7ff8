"""How good is a PushT world model? One-step / k-step error against identity, episode-split probes, the block.

``evaluate_world_model(model, recording) -> dict`` is a pure function (the caller's model is never changed:
the transition runs on a float64 deep copy). ``model`` needs ``encode(pixels, batch_size)`` -> (N, D),
``transition()`` -> the P(z, a) module and ``frameskip`` (a `jlaw_gtsam.models.world_model.WorldModel`);
``recording`` is an object with ``ep_len`` / ``columns`` / ``column(name)`` (a
`jlaw_gtsam.data.recording.Recording`) or a mapping of arrays (``pixels``, ``action``, ``state``, optional
``proprio``, ``ep_len``). Definitions (frameskip k raw steps per model step; the predictor's action for a step
is the k raw 2-d actions concatenated; every raw start offset t is used, so the windows overlap):

- ``one_step_ratio``: sum ||P(z_t, a_t:t+k) - z_t+k||^2 / sum ||z_t - z_t+k||^2 over all t with t + k inside
  the episode (the identity baseline z_t+k = z_t). ``one_step_ratio_push`` / ``_nopush``: the same over the
  starts where the block moves more than 2 units in those k steps, and elsewhere.
- ``rollout_ratio_n`` (n in ``steps``, default 1, 4, 16): the open-loop rollout z^_t+nk = P(...P(z_t, a_t)...)
  with the recorded actions; sum ||z^_t+nk - z_t+nk||^2 / sum ||z_t - z_t+nk||^2 (holding the first latent)
  at the END of the rollout, over the starts whose n steps fit in the episode; ``rollout_mean_ratio_n`` sums
  over j = 1..n in numerator and denominator. ``rollout_part_share_n``: where that error lives, for an encoder
  whose latent is made of parts (``model.encoder.parts``, e.g. a keypoint encoder's (start, stop) column
  ranges, listed in ``latent_parts``; or ``parts=`` given): each part's share of the numerator over the whole
  denominator (the shares sum to ``rollout_ratio_n``); ``rollout_part_hold_share_n``: each part's share of the
  denominator.
- probes: ridge regressions from z (features z-scored on the fit half; the penalty chosen from 1e-4..1e2 by
  2-fold episode cross-validation inside the fit half) to agent xy (state columns 0-1), block xy (the T's
  body origin, columns 2-3), block angle as (cos, sin) (column 4) and the block's centre of gravity; fitted on
  the FIRST HALF of the episodes (by index), ``probe_r2_*`` = R^2 = 1 - SSE / SST (SST around the scored
  half's mean), averaged over the outputs, on the SECOND HALF.
- ``block_after_n``: on the scored half, the n-step rollouts whose true block xy moved more than
  ``moved_threshold`` units (default 10, arena 512) between the start and the end ("the block really moved");
  the block probe decodes xy from the rolled-out latent; ratio = mean ||decoded - true end|| / mean ||true
  start - true end|| (holding the block where it was). Also ``block_after_vs_decoded_hold_n`` (against
  holding the probe's decoding of the start latent), ``block_probe_floor_n`` (the probe on the true end latent
  E(o_end): what a perfect predictor would get), ``block_dir_cos_n`` / ``block_gain_n`` (direction cosine and
  length ratio of the decoded against the true displacement), and the same with ``block_cog_`` for the CoG.
  NaN when fewer than 5 such rollouts exist.
- ``decoder_r2``: with a proprio decoder h(s) (s = agent x, y, vx, vy), 1 - sum ||h(s_t) - z_t||^2 /
  sum ||z_t - mean z||^2 over all frames.

Probes and block rows need the ``state`` column and at least 2 episodes; without them only the ratios are
returned (``require_state=True`` makes that an error instead).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError

MOVED_THRESHOLD = 10.0
ALPHAS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
COG_OFFSET = 45.0  # the T's centre of gravity lies 45 units from its body origin along the stem

#: the targets of issue 9: metric -> (comparison, value)
TARGETS = {
    "one_step_ratio": ("<=", 0.1),
    "rollout_ratio_16": ("<=", 0.1),
    "probe_r2_agent_xy": (">=", 0.9),
    "probe_r2_block_xy": (">=", 0.9),
    "block_after_16": ("<=", 0.7),
}


def target_met(metric: str, value) -> bool | None:
    """Whether ``value`` of ``metric`` meets its issue-9 target (the bound itself counts); None: no target, or
    no value."""
    if metric not in TARGETS or value is None:
        return None
    op, bound = TARGETS[metric]
    return float(value) <= bound if op == "<=" else float(value) >= bound


#: the printed table: (label, metric)
ROWS = [
    ("one-step / identity", "one_step_ratio"),
    ("  on push frames", "one_step_ratio_push"),
    ("  elsewhere", "one_step_ratio_nopush"),
    ("rollout 1 / hold-first (end)", "rollout_ratio_1"),
    ("rollout 4 / hold-first (end)", "rollout_ratio_4"),
    ("rollout 16 / hold-first (end)", "rollout_ratio_16"),
    ("rollout 16 / hold (mean 1..16)", "rollout_mean_ratio_16"),
    ("probe R2 agent xy", "probe_r2_agent_xy"),
    ("probe R2 block xy", "probe_r2_block_xy"),
    ("probe R2 block angle cos/sin", "probe_r2_block_angle_cos_sin"),
    ("probe R2 block CoG xy", "probe_r2_block_cog_xy"),
    ("block after 1 / hold", "block_after_1"),
    ("block after 4 / hold", "block_after_4"),
    ("block after 16 / hold", "block_after_16"),
    ("  vs decoded hold", "block_after_vs_decoded_hold_16"),
    ("  probe floor (E(o_end))", "block_probe_floor_16"),
    ("  direction cosine (16)", "block_dir_cos_16"),
    ("  displacement gain (16)", "block_gain_16"),
    ("  moved windows (16)", "block_moved_windows_16"),
    ("block CoG after 16 / hold", "block_cog_after_16"),
    ("  CoG probe floor", "block_cog_probe_floor_16"),
    ("h(s) decoder R2", "decoder_r2"),
]


# --------------------------------------------------------------------------- probes


def ridge_fit(X: np.ndarray, Y: np.ndarray, alpha: float) -> Callable[[np.ndarray], np.ndarray]:
    """Ridge regression X -> Y on z-scored features, penalty ``alpha * len(X)``; returns predict(Z)."""
    mu, sd = X.mean(0), X.std(0) + 1e-8
    Xs = (X - mu) / sd
    ym = Y.mean(0)
    A = Xs.T @ Xs + alpha * len(Xs) * np.eye(X.shape[1])
    W = np.linalg.solve(A, Xs.T @ (Y - ym))
    return lambda Z: ((Z - mu) / sd) @ W + ym


def r2_score(pred: np.ndarray, Y: np.ndarray) -> float:
    """1 - SSE / SST per output column (SST around Y's own mean), averaged over the columns."""
    sse = ((pred - Y) ** 2).sum(0)
    sst = ((Y - Y.mean(0)) ** 2).sum(0)
    return float(np.mean(1.0 - sse / np.maximum(sst, 1e-12)))


def fit_probe(X: np.ndarray, Y: np.ndarray, groups: np.ndarray) -> tuple[Callable[[np.ndarray], np.ndarray], float]:
    """Ridge X -> Y with the penalty chosen by 2-fold cross-validation over ``groups`` (episode ids, alternate
    groups per fold); returns (predict, alpha)."""
    ug = np.unique(groups)
    folds = [np.isin(groups, ug[0::2]), np.isin(groups, ug[1::2])]
    best, best_a = -np.inf, ALPHAS[0]
    if len(ug) >= 2:
        for a in ALPHAS:
            s = np.mean([r2_score(ridge_fit(X[~f], Y[~f], a)(X[f]), Y[f]) for f in folds])
            if s > best:
                best, best_a = s, a
    return ridge_fit(X, Y, best_a), best_a


def block_cog(state: np.ndarray) -> np.ndarray:
    """(N, 2) centre of gravity of the T from state columns 2-4 (body origin, angle)."""
    return np.c_[state[:, 2] - COG_OFFSET * np.sin(state[:, 4]), state[:, 3] + COG_OFFSET * np.cos(state[:, 4])]


# --------------------------------------------------------------------------- rollouts


def rollout_latents(transition, z0: np.ndarray, acts: np.ndarray, batch: int = 8192) -> np.ndarray:
    """z0 (M, D), acts (M, n, A) -> (M, n, D) open-loop predictions (in the transition's dtype, as float64)."""
    dtype = next(iter(transition.parameters()), torch.zeros((), dtype=torch.float64)).dtype
    out = np.empty((len(z0), acts.shape[1], z0.shape[1]))
    with torch.no_grad():
        for i in range(0, len(z0), batch):
            z = torch.from_numpy(np.ascontiguousarray(z0[i : i + batch])).to(dtype)
            a = torch.from_numpy(np.ascontiguousarray(acts[i : i + batch])).to(dtype)
            for j in range(acts.shape[1]):
                z = transition(z, a[:, j])
                out[i : i + batch, j] = z.double().numpy()
    return out


def _block_after(res, tag, n, valid, eps, half, starts, fut, B, blockp, pred, Z, Zf, moved_threshold) -> None:
    ok = valid[:, n - 1]
    sc = ok & (eps >= half)
    b0, b1 = B[starts[sc]], B[fut[sc, n - 1]]
    moved = np.linalg.norm(b1 - b0, axis=1) > moved_threshold
    res[f"block_{tag}moved_windows_{n}"] = int(moved.sum())
    res[f"block_{tag}moved_share_{n}"] = float(moved.mean()) if sc.any() else math.nan
    if moved.sum() < 5:
        for key in ("after", "after_vs_decoded_hold", "probe_floor"):
            res[f"block_{tag}{key}_{n}"] = math.nan
        return
    dec = blockp(pred[sc, n - 1][moved])
    e_model = np.linalg.norm(dec - b1[moved], axis=1).mean()
    e_hold = np.linalg.norm(b0[moved] - b1[moved], axis=1).mean()
    d0 = blockp(Z[starts[sc]][moved])
    e_dhold = np.linalg.norm(d0 - b1[moved], axis=1).mean()
    e_floor = np.linalg.norm(blockp(Zf[sc, n - 1][moved]) - b1[moved], axis=1).mean()
    res[f"block_{tag}after_{n}"] = float(e_model / e_hold)
    res[f"block_{tag}after_vs_decoded_hold_{n}"] = float(e_model / e_dhold)
    res[f"block_{tag}probe_floor_{n}"] = float(e_floor / e_hold)
    res[f"block_{tag}err_model_{n}"] = float(e_model)
    res[f"block_{tag}err_hold_{n}"] = float(e_hold)
    dp, dt = dec - d0, b1[moved] - b0[moved]
    cos = (dp * dt).sum(1) / (np.linalg.norm(dp, axis=1) * np.linalg.norm(dt, axis=1) + 1e-9)
    res[f"block_{tag}dir_cos_{n}"] = float(cos.mean())
    res[f"block_{tag}gain_{n}"] = float(np.linalg.norm(dp, axis=1).mean() / np.linalg.norm(dt, axis=1).mean())


def _columns(recording, require_state: bool) -> tuple[dict[str, np.ndarray | None], str]:
    """The arrays the evaluation reads, from a Recording-like object or a mapping."""
    if isinstance(recording, Mapping):
        names = {k for k, v in recording.items() if v is not None}

        def get(c):
            return recording[c]

        ep_len = recording.get("ep_len")
        name = str(recording.get("name", "recording"))
    elif callable(getattr(recording, "column", None)) and hasattr(recording, "ep_len"):
        names = set(recording.columns)
        get = recording.column
        ep_len = recording.ep_len
        name = str(getattr(recording, "path", getattr(recording, "name", "recording")))
    else:
        raise JlawError(
            f"evaluate_world_model takes a Recording or a mapping of arrays, got {type(recording).__name__}"
        )
    need = ("pixels", "action") + (("state",) if require_state else ())
    missing = [c for c in need if c not in names]
    if missing:
        raise JlawError(f"{name}: the recording has no {', '.join(missing)} column (it has {sorted(names)})")
    pixels = np.asarray(get("pixels"))
    ep_len = np.asarray(ep_len if ep_len is not None else [len(pixels)], dtype=np.int64).reshape(-1)
    cols = {
        "pixels": pixels,
        "action": np.nan_to_num(np.asarray(get("action"), dtype=np.float64)),
        "state": np.asarray(get("state"), dtype=np.float64) if "state" in names else None,
        "proprio": np.asarray(get("proprio"), dtype=np.float64) if "proprio" in names else None,
        "ep_len": ep_len,
    }
    if ep_len.sum() != len(pixels) or np.any(ep_len < 0):
        raise JlawError(f"{name}: episode lengths sum to {ep_len.sum()}, the recording has {len(pixels)} rows")
    return cols, name


def evaluate_world_model(
    model,
    recording,
    *,
    steps: Sequence[int] = (1, 4, 16),
    moved_threshold: float = MOVED_THRESHOLD,
    decoder=None,
    frameskip: int | None = None,
    batch_size: int = 512,
    require_state: bool = False,
    parts: Sequence[tuple[int, int]] | None = None,
) -> dict:
    """The metrics of the module docstring of ``model`` on ``recording``, as a flat dict."""
    cols, name = _columns(recording, require_state)
    ep_len, pixels, actions, state = cols["ep_len"], cols["pixels"], cols["action"], cols["state"]
    k = int(frameskip or model.frameskip)
    steps = sorted({int(n) for n in steps})
    if not steps or steps[0] < 1:
        raise JlawError(f"rollout steps must be positive integers, got {steps}")
    A = actions.shape[1]
    want = int(getattr(model, "action_dim", k * A))
    if k * A != want:
        raise JlawError(
            f"{name}: actions have {A} dims; the model takes {want} per step ({k} raw actions concatenated, so "
            f"{want / k:g} each)"
        )
    if not np.any(ep_len > k):
        raise JlawError(f"{name}: every episode is too short: a model step needs {k + 1} frames (frameskip {k})")
    transition = copy.deepcopy(model.transition()).to(torch.float64).eval()  # never touch the caller's model
    Z = np.asarray(model.encode(pixels, batch_size=batch_size), dtype=np.float64)
    offs = np.r_[0, np.cumsum(ep_len)[:-1]]
    E = len(ep_len)
    ep_of = np.repeat(np.arange(E), ep_len)
    half = E // 2
    res = {
        "recording": name.rsplit("/", 1)[-1],
        "episodes": int(E),
        "frames": int(len(Z)),
        "frameskip": k,
        "latent_dim": int(Z.shape[1]),
        "moved_threshold": float(moved_threshold),
    }
    probes = {}
    with_state = state is not None and E >= 2 and half >= 1
    if require_state and not with_state:
        raise JlawError(f"{name}: the probes need at least 2 episodes, the recording has {E}")
    if with_state:
        targets = {
            "agent_xy": state[:, 0:2],
            "block_xy": state[:, 2:4],
            "block_angle_cos_sin": np.c_[np.cos(state[:, 4]), np.sin(state[:, 4])],
            "block_cog_xy": block_cog(state),
        }
        fit_rows, score_rows = ep_of < half, ep_of >= half
        for key, Y in targets.items():
            f, alpha = fit_probe(Z[fit_rows], Y[fit_rows], ep_of[fit_rows])
            probes[key] = f
            res[f"probe_r2_{key}"] = r2_score(f(Z[score_rows]), Y[score_rows])
            res[f"probe_alpha_{key}"] = alpha

    nmax = max(steps)
    starts, eps = [], []
    for e in range(E):
        n_ok = ep_len[e] - k  # t + k <= len - 1
        if n_ok > 0:
            starts.append(offs[e] + np.arange(n_ok))
            eps.append(np.full(n_ok, e))
    starts, eps = np.concatenate(starts), np.concatenate(eps)
    end_of = (offs + ep_len)[eps]
    fit_n = (end_of - 1 - starts) // k  # model steps that fit after each start
    m = len(starts)
    idx = np.minimum(starts[:, None] + np.arange(nmax * k)[None], len(actions) - 1)
    acts = actions[idx].reshape(m, nmax, k * A)
    pred = rollout_latents(transition, Z[starts], acts)  # (m, nmax, D)
    fut = np.minimum(starts[:, None] + k * np.arange(1, nmax + 1)[None], len(Z) - 1)
    Zf = Z[fut]
    err = ((pred - Zf) ** 2).sum(-1)
    hold = ((Z[starts][:, None] - Zf) ** 2).sum(-1)
    valid = np.arange(1, nmax + 1)[None] <= fit_n[:, None]
    res["one_step_ratio"] = float(err[valid[:, 0], 0].sum() / hold[valid[:, 0], 0].sum())
    res["one_step_mse"] = float(err[valid[:, 0], 0].mean() / Z.shape[1])
    res["identity_mse"] = float(hold[valid[:, 0], 0].mean() / Z.shape[1])
    if with_state:
        cog = block_cog(state)
        for n in steps:
            for tag, B, pr in (("", state[:, 2:4], probes["block_xy"]), ("cog_", cog, probes["block_cog_xy"])):
                _block_after(res, tag, n, valid, eps, half, starts, fut, B, pr, pred, Z, Zf, moved_threshold)
    for n in steps:
        ok = valid[:, n - 1]
        res[f"rollout_ratio_{n}"] = float(err[ok, n - 1].sum() / hold[ok, n - 1].sum()) if ok.any() else math.nan
        res[f"rollout_mean_ratio_{n}"] = float(err[ok, :n].sum() / hold[ok, :n].sum()) if ok.any() else math.nan
        res[f"rollout_windows_{n}"] = int(ok.sum())
    if parts is None:
        parts = getattr(getattr(model, "encoder", None), "parts", None)
    if parts is not None:
        parts = [(int(a), int(b)) for a, b in parts]
        if any(not 0 <= a < b <= Z.shape[1] for a, b in parts):
            raise JlawError(f"latent parts {parts} are not column ranges of a {Z.shape[1]}-d latent")
        res["latent_parts"] = parts
        for n in steps:  # per step count, so that no (windows, steps, D) array of squares is kept
            ok = valid[:, n - 1]
            total = hold[ok, n - 1].sum() if ok.any() else math.nan
            sq_err = ((pred[ok, n - 1] - Zf[ok, n - 1]) ** 2).sum(0)
            sq_hold = ((Z[starts[ok]] - Zf[ok, n - 1]) ** 2).sum(0)
            res[f"rollout_part_share_{n}"] = [float(sq_err[a:b].sum() / total) for a, b in parts]
            res[f"rollout_part_hold_share_{n}"] = [float(sq_hold[a:b].sum() / total) for a, b in parts]
    if state is not None:
        ok = valid[:, 0]
        bm = np.linalg.norm(state[fut[:, 0], 2:4] - state[starts, 2:4], axis=1) > 2.0
        for tag, sel in (("push", ok & bm), ("nopush", ok & ~bm)):
            res[f"one_step_ratio_{tag}"] = float(err[sel, 0].sum() / max(hold[sel, 0].sum(), 1e-12))
        res["push_share"] = float(bm[ok].mean())
    if decoder is not None:
        proprio = cols["proprio"]
        if proprio is None:
            if state is None:
                raise JlawError(f"{name}: the decoder h(s) needs a proprio or state column")
            proprio = state[:, [0, 1, 5, 6]]
        dec = copy.deepcopy(decoder).to(torch.float64).eval()
        with torch.no_grad():
            h = dec(torch.from_numpy(np.ascontiguousarray(proprio))).numpy()
        res["decoder_r2"] = float(1 - ((h - Z) ** 2).sum() / ((Z - Z.mean(0)) ** 2).sum())
    return res


def format_table(results: Sequence[dict], names: Sequence[str] | None = None) -> str:
    """One table: a row per metric (those any result has), a column per result, the targets at the right."""
    names = list(names or [r.get("recording", f"#{i}") for i, r in enumerate(results)])
    w = max(12, *(len(n) for n in names))
    lines = [f"{'metric':34s}" + "".join(f"{n:>{w + 2}s}" for n in names) + "   target"]
    for label, key in ROWS:
        if not any(key in r for r in results):
            continue
        cells = []
        for r in results:
            v = r.get(key)
            if v is None:
                cells.append(f"{'-':>{w + 2}s}")
            elif isinstance(v, (int, np.integer)) and not isinstance(v, bool):
                cells.append(f"{int(v):>{w + 2}d}")
            else:
                cells.append(f"{float(v):>{w + 2}.4f}")
        tgt = TARGETS.get(key)
        lines.append(f"{label:34s}" + "".join(cells) + (f"   {tgt[0]} {tgt[1]}" if tgt else ""))
    return "\n".join(lines)


__all__ = [
    "evaluate_world_model",
    "format_table",
    "fit_probe",
    "ridge_fit",
    "r2_score",
    "rollout_latents",
    "block_cog",
    "TARGETS",
    "target_met",
    "ROWS",
    "MOVED_THRESHOLD",
]
