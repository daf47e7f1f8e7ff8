"""Relative pose error (RPE), pure numpy.

For a frame delta ``d`` and every i with i + d < N:

    E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d})

with Q the reference and P the estimated camera-to-world poses. The
translational error of pair i is ``||trans(E_i)||`` (metres), the rotational
error ``angle(rot(E_i))`` (degrees). Reported as RMSE over the pairs (the
definition of Sturm et al.'s TUM benchmark and evo's ``rpe`` with
``--delta d --delta_unit f``). No alignment is needed: RPE is invariant to a
rigid transform applied to the whole estimate.
"""

from __future__ import annotations

import numpy as np

from jlaw_gtsam.core.errors import JlawError


def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_errors(est_poses, ref_poses, delta: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair (translation error [m], rotation error [deg]) for frame delta ``delta``."""
    P, Q = np.asarray(est_poses, float), np.asarray(ref_poses, float)
    if P.shape != Q.shape or P.ndim != 3 or P.shape[1:] != (4, 4):
        raise JlawError(f"rpe: need matching (N, 4, 4) poses, got {P.shape} and {Q.shape}")
    d = int(delta)
    if d < 1 or d >= len(P):
        raise JlawError(f"rpe: delta must be in [1, {len(P) - 1}], got {delta}")
    rel_p = _inverse(P[:-d]) @ P[d:]
    rel_q = _inverse(Q[:-d]) @ Q[d:]
    E = _inverse(rel_q) @ rel_p
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot = np.degrees(np.arccos(cos))
    return trans, rot


def rpe(est_poses, ref_poses, delta: int = 1) -> dict[str, float]:
    """{'trans_rmse', 'rot_rmse_deg', 'trans_mean', 'rot_mean_deg', 'pairs'} for frame delta ``delta``."""
    t, r = relative_errors(est_poses, ref_poses, delta)
    return {
        "trans_rmse": float(np.sqrt(np.mean(t**2))),
        "rot_rmse_deg": float(np.sqrt(np.mean(r**2))),
        "trans_mean": float(t.mean()),
        "rot_mean_deg": float(r.mean()),
        "pairs": int(len(t)),
    }
