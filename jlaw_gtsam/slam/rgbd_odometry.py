"""Frame-to-frame odometry from a depth stream: the measured motion of a recording that ships no odometry.

Each step aligns depth image k+1 onto depth image k by point-to-plane ICP
(projective association, as `jlaw_gtsam.slam.icp`), made for what a
hand-held Kinect gives:

- **coarse to fine**: the depth is averaged 2 x 2 (valid pixels of one
  surface only) down a pyramid, `OdometryOptions.levels` (80 x 60, 160 x 120,
  320 x 240 for a 640 x 480 stream), so the coarse levels see the large
  motion and the fine ones fix it;
- **constant-velocity start**: each step starts from the previous step scaled
  by the ratio of the stamp intervals (the camera's motion is smooth at
  30 Hz), so the association starts near the answer;
- **robust weights**: Tukey's biweight (constant 3) on the residual divided
  by the sensor's sigma at its depth (Kinect noise grows with z^2), with a
  MAD scale, and pairs farther apart than a shrinking distance gate are
  dropped: points on moving objects (people, boxes crossing the view) do not
  agree with the camera's motion and get weight 0. The weights themselves
  are not divided by that sigma (``depth_weight=False``): on the stand-in
  rooms, where person-sized boxes move at 1-2.5 m, weighting by the sensor
  noise gave the near movers most of the weight and about twice the
  per-step error (segments of 25 frames: 9-26 mm against 4-11 mm);
- **covariance**: the Gauss-Newton ``s^2 H^-1`` in GTSAM's tangent of the
  measurement (``X_k^-1 X_k+1 = T Exp(eps)``), floored (`COVARIANCE_FLOOR`);
- **failure**: fewer than `OdometryOptions.min_valid` of the pixels with depth,
  too few pairs, no convergence (a last update above 5e-3), or a step no camera makes in 1/30 s
  (`OdometryOptions.max_step`): the step is the constant-velocity
  prediction with the wide `FAILED_SIGMA`, and its reason is reported.

Only the depth stream is used: in a download the colour image of a frame was
taken 10-30 ms away from its depth image (different clocks), so a photometric
term would pair colours and depths of different camera poses. The poses at
the RGB stamps are interpolated from the depth-stamp poses
(`jlaw_gtsam.data.tum_download.interpolate_poses`). Pure numpy.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import adjoint, rigid_inverse, se3_exp, se3_log
from jlaw_gtsam.slam.icp import projective_pairs

#: per-axis sigma floor (rad, rad, rad, m, m, m) of a step's covariance: the Hessian alone is too confident
COVARIANCE_FLOOR = (2e-4, 2e-4, 2e-4, 5e-4, 5e-4, 5e-4)
#: sigma of a failed step (the constant-velocity prediction): wide, so loops and the prior decide there
FAILED_SIGMA = (0.05, 0.05, 0.05, 0.1, 0.1, 0.1)
#: depth noise model sigma(z) = a + b (z - c)^2 of one pixel (Kinect v1, Nguyen et al. 2012), divided by the
#: averaging factor of a pyramid level; residuals are divided by it (floored at NOISE_FLOOR)
NOISE_MODEL = (0.0012, 0.0019, 0.4)
NOISE_FLOOR = 0.0005


@dataclass(frozen=True)
class OdometryOptions:
    """Options of `depth_odometry` (see the module docstring)."""

    base: int = 2  # the finest level is the image averaged base x base (2: 320 x 240 of 640 x 480)
    levels: int = 3  # pyramid levels above and including the base
    iterations: tuple[int, ...] = (12, 8, 6)  # Gauss-Newton iterations, coarsest level first
    gates: tuple[float, ...] = (0.15, 0.06, 0.03)  # pairing distance gate per level [m]
    tukey: float = 3.0  # Tukey's constant in MAD units (3.0 measured better than the usual 4.685 here)
    min_valid: float = 0.05  # fewer pixels with depth than this fraction: failed
    min_pairs: int = 300
    max_step: tuple[float, float] = (0.35, 0.25)  # rad, m a step can be in 1/30 s (scaled by dt)
    converged_step: float = 1e-4  # GN update norm that ends a level early
    motion_gate: float = 0.004  # a point this far (+ 3 sigma(z)) off the starting estimate is moving: masked [m]
    depth_weight: bool = False  # divide residuals by the sensor sigma at their depth (off: see the docstring), ...
    weight_depth: float = 2.5  # ... but at least the sigma at this depth [m] (else near objects dominate)
    smooth: int = 2  # normals from depth averaged over (2 smooth + 1)^2 pixels of one surface
    normal_step: int = 2  # and differences over +- this many pixels

    def for_size(self, width: int, height: int) -> OdometryOptions:
        """These options for images of ``width`` x ``height``: a smaller base while the coarsest level would be
        narrower than 40 pixels, and at most an eighth of its pixels asked for as pairs."""
        base = self.base
        while base > 1 and width // (base * 2 ** (self.levels - 1)) < 40:
            base //= 2
        f = base * 2 ** (self.levels - 1)
        pairs = min(self.min_pairs, max(30, (width // f) * (height // f) // 8))
        return dataclasses.replace(self, base=base, min_pairs=pairs)

    def key(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


@dataclass
class Step:
    relative: np.ndarray  # (4, 4) T_k^-1 T_k+1
    covariance: np.ndarray  # (6, 6) in [omega, v] of X_k^-1 X_k+1 = relative * Exp(eps)
    ok: bool
    reason: str = ""
    pairs: int = 0
    rms: float = float("nan")
    iterations: int = 0


# ---------------------------------------------------------------- pyramid


def downsample_depth(d: np.ndarray, rel: float = 0.05) -> np.ndarray:
    """2 x 2 average of the valid pixels of a depth image when they lie on one surface (spread < ``rel`` z)."""
    h, w = (d.shape[0] // 2) * 2, (d.shape[1] // 2) * 2
    b = d[:h, :w].reshape(h // 2, 2, w // 2, 2).transpose(0, 2, 1, 3).reshape(h // 2, w // 2, 4)
    valid = b > 0
    n = valid.sum(-1)
    s = np.where(valid, b, 0).sum(-1)
    mean = np.where(n > 0, s / np.maximum(n, 1), 0.0)
    hi = np.where(valid, b, 0).max(-1)
    lo = np.where(valid, b, np.inf).min(-1)
    ok = (n >= 2) & (hi - lo < rel * mean)
    return np.where(ok, mean, 0.0).astype(np.float32)


def scaled_K(K: np.ndarray, factor: int) -> np.ndarray:
    """Intrinsics of an image averaged ``factor`` x ``factor`` (pixel centres at integers)."""
    K2 = np.array(K, float)
    K2[0, 0] /= factor
    K2[1, 1] /= factor
    K2[0, 2] = (K[0, 2] + 0.5) / factor - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) / factor - 0.5
    return K2


@dataclass
class Level:
    K: np.ndarray
    V: np.ndarray  # (H, W, 3) vertices
    N: np.ndarray  # (H, W, 3) normals (0 where invalid)
    ok: np.ndarray  # (H, W) normal valid
    points: np.ndarray  # (P, 3) valid vertices (the source points of this level)
    sigma: np.ndarray  # (P,) noise sigma of each source point (for the robust test and the motion mask)
    wsigma: np.ndarray  # (P,) the sigma its weight uses (floored at the sigma at weight_depth)


def _smooth(d: np.ndarray, r: int = 2) -> np.ndarray:
    """Mean over a (2r+1)^2 window of the valid neighbours on the same surface (for normals only)."""
    H, W = d.shape
    d64 = d.astype(np.float64)
    p = np.pad(d64, r)
    num = np.zeros_like(d64)
    den = np.zeros_like(d64)
    tol = 0.05 * np.maximum(d64, 1e-3) + 0.01
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            s = p[dy : dy + H, dx : dx + W]
            sv = (s > 0) & (np.abs(s - d64) < tol)
            num += np.where(sv, s, 0.0)
            den += sv
    return np.where((d > 0) & (den > 0), num / np.maximum(den, 1), 0.0)


def normals(V: np.ndarray, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals, valid) from differences over +-``step`` pixels of a (smoothed) vertex map."""
    H, W = V.shape[:2]
    z = V[..., 2]
    dx = np.zeros_like(V)
    dy = np.zeros_like(V)
    dx[:, step:-step] = V[:, 2 * step :] - V[:, : -2 * step]
    dy[step:-step] = V[2 * step :] - V[: -2 * step]
    ok = np.zeros((H, W), bool)
    ok[step:-step, step:-step] = True
    zx0, zx1 = np.zeros_like(z), np.zeros_like(z)
    zx0[:, step:-step], zx1[:, step:-step] = z[:, : -2 * step], z[:, 2 * step :]
    zy0, zy1 = np.zeros_like(z), np.zeros_like(z)
    zy0[step:-step], zy1[step:-step] = z[: -2 * step], z[2 * step :]
    for a, b in ((zx0, zx1), (zy0, zy1)):
        ok &= (a > 0) & (b > 0) & (np.abs(a - b) < 0.1 * np.maximum(a, b) + 0.02)
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    ok &= (norm > 1e-12) & (z > 0)
    return np.where(ok[..., None], n / np.maximum(norm, 1e-12)[..., None], 0.0), ok


def build_pyramid(depth: np.ndarray, K: np.ndarray, opts: OdometryOptions) -> list[Level]:
    """Levels coarsest first."""
    from jlaw_gtsam.slam.icp import vertex_map

    d = np.asarray(depth, np.float32)
    f = 1
    while f < opts.base:
        d = downsample_depth(d)
        f *= 2
    ds = [(d, f)]
    for _ in range(opts.levels - 1):
        d = downsample_depth(d)
        f *= 2
        ds.append((d, f))
    a, b, c = NOISE_MODEL
    out = []
    for d, f in reversed(ds):
        Kf = scaled_K(K, f)
        V = vertex_map(d, Kf)
        N, ok = normals(vertex_map(_smooth(d, opts.smooth), Kf), opts.normal_step)
        m = d > 0
        pts = V[m]
        sig = np.maximum((a + b * (pts[:, 2] - c) ** 2) / f, NOISE_FLOOR)
        wsig = np.maximum(sig, (a + b * (opts.weight_depth - c) ** 2) / f)
        out.append(Level(Kf, V, N, ok, pts, sig, wsig))
    return out


# ---------------------------------------------------------------- one step


def failed_covariance() -> np.ndarray:
    return np.diag(np.square(FAILED_SIGMA))


def _moving(tl: Level, sl: Level, T: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """(P,) bool: source points whose point-to-plane distance to their projective partner under ``T`` exceeds
    ``threshold`` (points without a partner are not called moving)."""
    p, idx, uu, vv = projective_pairs(tl.K, tl.ok, sl.points, T)
    out = np.zeros(len(p), bool)
    r = np.abs(np.sum(tl.N[vv, uu] * (p[idx] - tl.V[vv, uu]), axis=1))
    out[idx] = r > threshold[idx]
    return out


def align(
    target: list[Level],
    source: list[Level],
    initial: np.ndarray,
    opts: OdometryOptions = OdometryOptions(),
    *,
    masked_start: bool = True,
) -> Step:
    """``T_k^-1 T_k+1`` moving the source pyramid (frame k+1) onto the target pyramid (frame k).

    ``masked_start``: ``initial`` is a prediction good to a few millimetres (constant velocity), so points far
    from it are masked as moving already at the coarsest level; False for a start from nothing.
    """
    T = np.array(initial, float)
    T0 = T.copy()
    H = np.zeros((6, 6))
    w = r = np.zeros(0)
    its = 0
    n_pairs = 0
    converged = False
    for li, (tl, sl) in enumerate(zip(target, source)):
        gate = opts.gates[li]
        converged = False
        pts, sg = sl.points, sl.sigma
        wg = sl.wsigma if opts.depth_weight else np.full(len(sl.points), NOISE_FLOOR)
        if opts.motion_gate > 0 and (li > 0 or masked_start):
            # motion mask: points that disagree with the starting estimate (the constant-velocity prediction at
            # the coarsest level, the coarser levels' result above it) by more than the camera's motion can
            # explain belong to something moving; they are left out of this level
            moving = _moving(tl, sl, T0 if masked_start else T, opts.motion_gate + 3.0 * sl.sigma)
            pts, sg, wg = pts[~moving], sg[~moving], wg[~moving]
        for _ in range(opts.iterations[li]):
            its += 1
            p, idx, uu, vv = projective_pairs(tl.K, tl.ok, pts, T)
            ps, q, n = p[idx], tl.V[vv, uu], tl.N[vv, uu]
            keep = np.sum((ps - q) ** 2, axis=1) < gate * gate
            idx, ps, q, n = idx[keep], ps[keep], q[keep], n[keep]
            n_pairs = len(idx)
            if n_pairs < opts.min_pairs:
                return Step(T, failed_covariance(), False, f"too few pairs ({n_pairs}) at level {li}", n_pairs)
            rm = np.sum(n * (ps - q), axis=1)
            e = rm / sg[idx]  # the robust test uses the point's own noise ...
            s = max(1.4826 * float(np.median(np.abs(e))), 0.5)
            c = opts.tukey * s
            sig = wg[idx]  # ... the weight the floored one
            r = rm / sig
            w = np.where(np.abs(e) < c, (1 - (e / c) ** 2) ** 2, 0.0)
            A = np.concatenate([np.cross(ps, n), n], axis=1) / sig[:, None]
            Aw = A * w[:, None]
            H = Aw.T @ A
            g = Aw.T @ r
            x = -np.linalg.solve(H + 1e-6 * np.trace(H) / 6 * np.eye(6), g)
            T = se3_exp(x) @ T
            if np.linalg.norm(x) < opts.converged_step:
                converged = True
                break
    if not converged and np.linalg.norm(x) > 50 * opts.converged_step:
        return Step(T, failed_covariance(), False, f"no convergence (last update {np.linalg.norm(x):.1e})", n_pairs)
    wsum = float(w.sum())
    dof = max(1.0, wsum - 6.0)
    s2 = max(float(np.sum(w * r**2) / dof), 1e-2)
    evals, evecs = np.linalg.eigh(H)
    inv = np.where(evals > 1e-9 * max(float(evals[-1]), 1e-300), s2 / np.maximum(evals, 1e-300), 1.0)
    cov_left = (evecs * inv) @ evecs.T
    Ad = adjoint(rigid_inverse(T))
    cov = Ad @ cov_left @ Ad.T
    cov = 0.5 * (cov + cov.T) + np.diag(np.square(COVARIANCE_FLOOR))
    rms = float(np.sqrt(np.sum(w * (r * wg[idx]) ** 2) / max(wsum, 1e-12)))
    return Step(T, cov, True, "", n_pairs, rms, its)


# ---------------------------------------------------------------- a stream


@dataclass
class StreamOdometry:
    """Odometry of a depth stream: poses at the stamps of the frames that could be read."""

    stamps: np.ndarray  # (F,) stamps of the frames used
    frames: np.ndarray  # (F,) their indices in the stream
    poses: np.ndarray  # (F, 4, 4) composed from the identity
    relatives: np.ndarray  # (F-1, 4, 4)
    covariances: np.ndarray  # (F-1, 6, 6)
    ok: np.ndarray  # (F-1,) bool
    reasons: list[str]  # per step, "" when ok
    skipped: list[tuple[int, str]] = field(default_factory=list)  # (stream index, why) of frames left out
    seconds: float = 0.0

    @property
    def failed(self) -> int:
        return int((~self.ok).sum())

    def report(self) -> list[str]:
        """One line per failed step and skipped frame."""
        out = [f"depth frame {int(k)}: skipped ({why})" for k, why in self.skipped]
        for j in np.nonzero(~self.ok)[0]:
            out.append(
                f"step {int(j)} (t {self.stamps[j]:.6f} -> {self.stamps[j + 1]:.6f}): {self.reasons[j]}; "
                "constant-velocity step with a wide sigma"
            )
        return out


def _predict(prev: np.ndarray | None, dt_prev: float, dt: float) -> np.ndarray:
    if prev is None:
        return np.eye(4)
    return se3_exp(se3_log(prev) * (dt / dt_prev))


def depth_odometry(
    read: Callable[[int], np.ndarray],
    stamps: np.ndarray,
    K: np.ndarray,
    opts: OdometryOptions = OdometryOptions(),
    progress: Callable[[int], None] | None = None,
) -> StreamOdometry:
    """Odometry over a depth stream: ``read(k)`` gives image k in metres (raising `JlawError` when it cannot).

    A frame that cannot be read, or has fewer than ``min_valid`` pixels with depth, is skipped (counted in
    ``skipped``); the step over it joins its neighbours. A failed alignment keeps the frame with the
    constant-velocity step.
    """
    t0 = time.perf_counter()
    stamps = np.asarray(stamps, float)
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise JlawError(f"intrinsics must be a 3x3 pinhole matrix with positive focal lengths, got {K.tolist()}")
    used, poses, rels, covs, oks, reasons, skipped = [], [], [], [], [], [], []
    prev_pyr = None
    prev_rel = None
    dt_prev = 1.0
    shape = None
    for k in range(len(stamps)):
        if progress is not None:
            progress(k + 1)
        try:
            d = read(k)
        except JlawError as exc:
            skipped.append((k, f"unreadable: {exc}"))
            continue
        if shape is None:
            shape = d.shape
            opts = opts.for_size(shape[1], shape[0])
        elif d.shape != shape:
            skipped.append((k, f"image size {d.shape[1]}x{d.shape[0]} differs from {shape[1]}x{shape[0]}"))
            continue
        frac = float((d > 0).mean())
        if frac < opts.min_valid:
            skipped.append((k, f"too few valid depth pixels ({100 * frac:.1f} %)"))
            continue
        pyr = build_pyramid(d, K, opts)
        if prev_pyr is None:
            used.append(k)
            poses.append(np.eye(4))
            prev_pyr = pyr
            continue
        dt = stamps[k] - stamps[used[-1]]
        guess = _predict(prev_rel, dt_prev, dt)
        step = align(prev_pyr, pyr, guess, opts, masked_start=prev_rel is not None)
        if step.ok:
            xi = se3_log(step.relative)
            scale = dt * 30.0
            if np.linalg.norm(xi[:3]) > opts.max_step[0] * scale or np.linalg.norm(step.relative[:3, 3]) > (
                opts.max_step[1] * scale
            ):
                step = Step(guess, failed_covariance(), False, "implausible step (faster than max_step)", step.pairs)
        if not step.ok:
            step.relative = guess
            step.covariance = failed_covariance()
        used.append(k)
        rels.append(step.relative)
        covs.append(step.covariance)
        oks.append(step.ok)
        reasons.append(step.reason)
        poses.append(poses[-1] @ step.relative)
        if step.ok or prev_rel is None:
            prev_rel, dt_prev = step.relative, dt
        prev_pyr = pyr
    if len(used) < 2:
        why = "; ".join(f"frame {k}: {w}" for k, w in skipped[:3])
        raise JlawError(f"odometry needs at least 2 usable depth images, found {len(used)} ({why})")
    return StreamOdometry(
        stamps=stamps[used],
        frames=np.asarray(used, np.int64),
        poses=np.stack(poses),
        relatives=np.stack(rels),
        covariances=np.stack(covs),
        ok=np.asarray(oks, bool),
        reasons=reasons,
        skipped=skipped,
        seconds=time.perf_counter() - t0,
    )


def sigmas_of(covariances: np.ndarray) -> np.ndarray:
    """(N, 6) per-axis sigmas (square roots of the diagonals)."""
    return np.sqrt(np.maximum(np.diagonal(covariances, axis1=1, axis2=2), 0.0))


def max_step_ok(rel: np.ndarray) -> bool:  # pragma: no cover - helper kept for scripts
    return bool(np.isfinite(rel).all() and math.isfinite(float(np.linalg.det(rel[:3, :3]))))


__all__ = [
    "OdometryOptions",
    "Step",
    "StreamOdometry",
    "align",
    "build_pyramid",
    "depth_odometry",
    "downsample_depth",
    "scaled_K",
    "sigmas_of",
    "COVARIANCE_FLOOR",
    "FAILED_SIGMA",
]
