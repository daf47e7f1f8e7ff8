"""Error metrics, pure numpy."""

from __future__ import annotations

import numpy as np

from jlaw_gtsam.core.errors import JlawError


def _pair(est, ref, what):
    e, r = np.asarray(est, float), np.asarray(ref, float)
    if e.shape != r.shape:
        raise JlawError(f"{what}: estimate has shape {e.shape}, reference {r.shape}")
    return e, r


def latent_rmse(est, ref, mask=None) -> float:
    """Root mean square over steps and dimensions of z_t - z*_t (optionally over masked steps only)."""
    e, r = _pair(est, ref, "latent_rmse")
    d = e - r
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    return float(np.sqrt(np.mean(d**2))) if d.size else float("nan")


def endpoint_error(est, ref) -> float:
    """||z_T - z*_T||: the drift at the end of the window."""
    e, r = _pair(est, ref, "endpoint_error")
    return float(np.linalg.norm(e[-1] - r[-1]))


def translation_rmse(est_poses, ref_poses) -> float:
    """RMSE of pose positions (no alignment: use when both share the anchor of the first pose)."""
    e, r = _pair(est_poses, ref_poses, "translation_rmse")
    return float(np.sqrt(np.mean(np.sum((e[:, :3, 3] - r[:, :3, 3]) ** 2, axis=1))))


def relative_residual(latents, pairs) -> float:
    """Mean ||z_i - z_j|| over revisit pairs (the quantity latent loops pull down)."""
    z = np.asarray(latents, float)
    if not len(pairs):
        return float("nan")
    return float(np.mean([np.linalg.norm(z[i] - z[j]) for i, j in pairs]))


def umeyama_alignment(est_xyz, ref_xyz, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising ||ref - (s R est + t)||, Umeyama's closed form (as evo's ATE uses)."""
    e, r = _pair(est_xyz, ref_xyz, "umeyama_alignment")
    if e.ndim != 2 or e.shape[1] != 3 or e.shape[0] < 3:
        raise JlawError(f"alignment needs at least 3 positions of shape (N, 3), got {e.shape}")
    mu_e, mu_r = e.mean(0), r.mean(0)
    de, dr = e - mu_e, r - mu_r
    cov = dr.T @ de / len(e)
    U, S, Vt = np.linalg.svd(cov)
    W = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        W[2, 2] = -1
    R = U @ W @ Vt
    s = float(np.trace(np.diag(S) @ W) / np.mean(np.sum(de**2, axis=1))) if with_scale else 1.0
    t = mu_r - s * R @ mu_e
    return R, t, s


def ate_rmse(est_poses, ref_poses, align: bool = True, with_scale: bool = False) -> float:
    """Absolute trajectory error (translation RMSE) after Umeyama alignment, as the SLAM field reports it."""
    e, r = _pair(est_poses, ref_poses, "ate_rmse")
    pe, pr = e[:, :3, 3], r[:, :3, 3]
    if align:
        R, t, s = umeyama_alignment(pe, pr, with_scale)
        pe = (s * (R @ pe.T)).T + t
    return float(np.sqrt(np.mean(np.sum((pe - pr) ** 2, axis=1))))
