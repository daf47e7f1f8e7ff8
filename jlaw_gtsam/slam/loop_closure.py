"""Geometric verification of proposed loop closures on depth images: which proposals become pose loops.

A proposal (i, j) (from the learned place model or the geometric proposals of
`jlaw_gtsam.slam.proposals`) becomes a metric loop ``X_i^-1 X_j = T`` when all
four checks pass, in this order:

1. **alignment** of depth image j onto depth image i converges.
   ``method="pyramid"`` is the odometry's coarse-to-fine robust aligner
   (`jlaw_gtsam.slam.rgbd_odometry.align`: a depth pyramid, Tukey weights, a
   shrinking pairing gate) with up to 4 levels (`VerifyOptions.pyramid_options`:
   40 to 320 px wide for 640 x 480, 32 and 64 px for the 64 px stand-in scenes;
   the coarsest with the widest gate, `VerifyOptions.coarse_gate`) and **several starts**: the
   dead-reckoned relative pose and that pose shifted by ``+-start_offset`` and
   ``+-2 start_offset`` metres along each axis (a revisit after a long path is
   off by tens of centimetres, mostly in translation). Every start is aligned
   on the two coarsest levels; the one that pairs the most points within 2 cm
   there is refined over the whole pyramid. ``method="icp"`` is the earlier
   single-level ICP of `jlaw_gtsam.slam.icp` from the dead-reckoned pose alone.
   ``method="auto"`` (the default) takes the pyramid for images at least
   `PYRAMID_MIN_WIDTH` (320) pixels wide and ICP below: on a rendered revisit
   (14 cm, 2.4 degrees apart; aligned from the true pose) the pyramid came
   within 4-5 mm at 320 x 240 with Kinect-like noise but 3-5 cm at 64 x 48 on
   clean depth (its normals are smoothed over 5 x 5 pixels, too wide there),
   where ICP is at a fraction of a millimetre on the 64 px stand-in scenes;
2. **drift**: the result moves frame j from its dead-reckoned place (relative
   to frame i) by at most ``max_correction + correction_per_metre * L``, ``L``
   the dead-reckoned path length from i to j (5 cm + 5 % by default: the
   odometry cannot have drifted more). An alignment that slid along a weakly
   constrained direction moves the frame farther than that; on three generated
   640 x 480 downloads this check rejected 17-32 proposals each, among them a
   short hop (`jlaw_gtsam.slam.proposals`) 30 mm off that passed every other
   check;
3. **forward-backward**: the alignment of i onto j, started at the inverse of
   that result, converges too and comes back within ``fb_translation`` metres
   of it (a slide along a wall or onto a moving object rarely does);
4. **consistency** with an earlier verified proposal (i', j') at most
   ``window`` frames before it (``j - j' <= window``, ``|i - i'| <= window``):
   ``(odometry i->i') T' (odometry j'->j)`` agrees with T within
   ``consistency_translation`` metres and ``consistency_angle_deg`` (the
   odometry over a few frames is accurate, so two true loops of one revisit
   agree; wrong alignments seldom agree with each other). With
   ``direct_consistency`` (the default with the pyramid method) the two
   short hops i -> i' and j' -> j are measured by aligning their depth images
   directly (started at the odometry; the odometry itself where that fails)
   against the ``consistency_checks`` latest such loops: the frame-to-frame
   odometry of a 640 x 480 Kinect-like stream was measured 15 mm off over 5
   frames (median; 34 mm at p90, errors correlated from frame to frame), so
   two true loops 5 frames apart disagreed by 1-15 cm through it, while the
   depth images of nearby frames overlap and align to a few millimetres
   (median 2.3 mm over 10 frames, 3.4 mm over 20). This is a causal
   version of pairwise consistency maximisation: the first loop of a revisit
   is not kept, and a proposal is judged only against earlier ones, so batch
   and online smoothing keep the same loops.

**Depth on another clock** (a TUM download: the depth image nearest an RGB
frame was taken up to ~30 ms away from it): ``depth_offsets[i]`` is the pose
of the depth image's camera in frame i's camera (``X_i^-1 X_d(i)``, from the
odometry; identity when the stamps agree). The alignment runs between the
depth cameras, started at ``off_i^-1 (D_i^-1 D_j) off_j``, and its result is
moved back to the RGB frames, ``T = off_i T_d off_j^-1``.

Pure numpy; the caller hands in depth images (or a function reading them).
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import relative, se3_log
from jlaw_gtsam.slam.icp import IcpResult, icp, projective_pairs
from jlaw_gtsam.slam.rgbd_odometry import Level, OdometryOptions, Step, align, build_pyramid

METHODS = ("auto", "pyramid", "icp")
#: ``method="auto"``: the pyramid aligner for depth images at least this wide, ICP below (see the docstring)
PYRAMID_MIN_WIDTH = 320
#: pyramids kept in memory by a verifier (a revisit's frames are asked for several times in a row)
PYRAMID_CACHE = 48


@dataclass
class VerifyOptions:
    icp_iterations: int = 40
    max_distance: float = 0.3
    min_distance: float = 0.03
    fb_translation: float = 0.005
    window: int = 40
    consistency_translation: float = 0.01
    consistency_angle_deg: float = 1.0
    stride: int = 1
    method: str = "auto"
    levels: int = 4  # pyramid levels (one above the odometry's three)
    coarse_gate: float = 0.4  # pairing gate of the coarsest level [m] (the odometry's gates below it)
    start_offset: float = 0.12  # [m]; 0: the dead-reckoned start only
    min_coarsest: int = 32  # no pyramid level narrower than this many pixels (at 20 too few have normals)
    #: with the pyramid method: the frames i -> i' and j' -> j of the consistency check aligned directly (their
    #: depth images), not composed from the odometry (see the module docstring); at most this many earlier loops
    direct_consistency: bool = True
    consistency_checks: int = 4
    #: the alignment may move frame j from its dead-reckoned place (relative to i) by at most this much plus
    #: ``correction_per_metre`` times the dead-reckoned path length from i to j [m]: what the odometry can drift
    max_correction: float = 0.05
    correction_per_metre: float = 0.05

    def __post_init__(self):
        if self.method not in METHODS:
            raise JlawError(f"loop verification method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if int(self.levels) < 2:
            raise JlawError(f"loop verification needs at least 2 pyramid levels, got {self.levels}")

    def as_dict(self) -> dict:
        return asdict(self)

    def method_for(self, width: int) -> str:
        """The method used on images ``width`` pixels wide ("auto" resolved)."""
        if self.method != "auto":
            return self.method
        return "pyramid" if int(width) >= PYRAMID_MIN_WIDTH else "icp"

    def for_width(self, width: int) -> VerifyOptions:
        """These options for depth images ``width`` pixels wide: ICP on every (width // 160)-th pixel at least
        (a 640 x 480 download is verified at 160 x 120, as the 64-128 px stand-in scenes are at full size)."""
        return replace(self, stride=max(int(self.stride), int(width) // 160))

    def pyramid_options(self, width: int, height: int) -> OdometryOptions:
        """The aligner's options for ``width`` x ``height`` images: the odometry's finest level (`OdometryOptions.
        for_size`), and as many levels up to ``levels`` as keep the coarsest at least ``min_coarsest`` pixels wide
        (at least 2); the coarsest level's gate is ``coarse_gate``, the finer ones the odometry's finest gates
        (0.15, 0.06, 0.03 m for 4 levels)."""
        o = OdometryOptions().for_size(width, height)
        n = 2
        while n < int(self.levels) and width // (o.base * 2**n) >= int(self.min_coarsest):
            n += 1
        gates = (float(self.coarse_gate),) + tuple(o.gates)[-(n - 1) :]
        iterations = (15,) + (12, 8, 6)[-(n - 1) :]
        f = o.base * 2 ** (n - 1)
        pairs = min(OdometryOptions().min_pairs, max(30, (width // f) * (height // f) // 8))
        return dataclasses.replace(o, levels=n, gates=gates, iterations=iterations, min_pairs=pairs)


@dataclass
class Candidate:
    i: int
    j: int
    relative: np.ndarray | None  # the aligned relative pose (None when it could not run: no depth)
    stage: str  # "no-depth", "icp" (alignment failed), "drift", "forward-backward", "consistency", "accepted"
    icp: IcpResult | Step | None = None


def inlier_count(target: Level, source: Level, T: np.ndarray, distance: float = 0.02) -> int:
    """Source points of one pyramid level that, moved by ``T``, land within ``distance`` of their projective
    partner in the target (point-to-plane, and within 3 ``distance`` point to point)."""
    p, idx, uu, vv = projective_pairs(target.K, target.ok, source.points, T)
    q, n = target.V[vv, uu], target.N[vv, uu]
    r = np.abs(np.sum(n * (p[idx] - q), axis=1))
    d = np.linalg.norm(p[idx] - q, axis=1)
    return int(np.sum((r < distance) & (d < 3 * distance)))


def starts_around(guess: np.ndarray, offset: float) -> list[np.ndarray]:
    """``guess`` and it shifted by +-offset and +-2 offset along each axis of the target camera."""
    out = [np.array(guess, float)]
    if offset <= 0:
        return out
    for ax in range(3):
        for s in (-2.0, -1.0, 1.0, 2.0):
            T = np.array(guess, float)
            T[ax, 3] += s * offset
            out.append(T)
    return out


def align_loop(
    target: list[Level], source: list[Level], guess: np.ndarray, opts: OdometryOptions, offset: float
) -> Step:
    """Multi-start coarse-to-fine alignment of a loop pair (see the module docstring): a `Step`."""
    if offset > 0:
        c = 2
        coarse = dataclasses.replace(opts, levels=c, iterations=opts.iterations[:c], gates=opts.gates[:c])
        best = None
        for T0 in starts_around(guess, offset):
            s = align(target[:c], source[:c], T0, coarse, masked_start=False)
            if not s.ok:
                continue
            score = inlier_count(target[c - 1], source[c - 1], s.relative)
            if best is None or score > best[0]:
                best = (score, s.relative)
        if best is not None:
            guess = best[1]
    return align(target, source, guess, opts, masked_start=False)


@dataclass
class LoopVerifier:
    """Feeds proposals in order of j; `check` returns each one's verdict (see the module docstring)."""

    camera_K: np.ndarray
    depth_of: Callable[[int], np.ndarray | None]
    odometry_poses: np.ndarray  # (N, 4, 4) dead-reckoned poses
    options: VerifyOptions = field(default_factory=VerifyOptions)
    verified: list = field(default_factory=list)  # (i, j, T) that passed alignment and forward-backward
    depth_offsets: np.ndarray | None = None  # (N, 4, 4) X_i^-1 X_d(i), or None (depth on the RGB stamps)
    _pyramids: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _hops: dict = field(default_factory=dict, repr=False)
    _path: np.ndarray | None = field(default=None, repr=False)

    def _offset(self, k: int) -> np.ndarray:
        return np.eye(4) if self.depth_offsets is None else np.asarray(self.depth_offsets[k], float)

    def _pyramid(self, k: int, depth: np.ndarray, opts: OdometryOptions) -> list[Level]:
        if k in self._pyramids:
            self._pyramids.move_to_end(k)
            return self._pyramids[k]
        p = build_pyramid(depth, self.camera_K, opts)
        self._pyramids[k] = p
        while len(self._pyramids) > PYRAMID_CACHE:
            self._pyramids.popitem(last=False)
        return p

    def _align(self, i, j, di, dj, T0) -> tuple[bool, np.ndarray, object, np.ndarray | None]:
        """(converged, forward result, its record, backward result or None) between depth cameras i and j."""
        o = self.options
        if o.method_for(di.shape[1]) == "icp":
            fwd = icp(di, dj, self.camera_K, T0, iterations=o.icp_iterations, max_distance=o.max_distance,
                      min_distance=o.min_distance, stride=o.stride)  # fmt: skip
            if not fwd.converged:
                return False, fwd.relative, fwd, None
            back = icp(dj, di, self.camera_K, np.linalg.inv(fwd.relative), iterations=max(1, o.icp_iterations // 2),
                       max_distance=o.min_distance, min_distance=o.min_distance, stride=o.stride)  # fmt: skip
            return True, fwd.relative, fwd, back.relative
        popts = o.pyramid_options(di.shape[1], di.shape[0])
        pi, pj = self._pyramid(i, di, popts), self._pyramid(j, dj, popts)
        fwd = align_loop(pi, pj, T0, popts, o.start_offset)
        if not fwd.ok:
            return False, fwd.relative, fwd, None
        back = align(pj, pi, np.linalg.inv(fwd.relative), popts, masked_start=False)
        return True, fwd.relative, fwd, back.relative if back.ok else None

    def _hop(self, a: int, b: int) -> np.ndarray:
        """``X_a^-1 X_b`` of two nearby frames: their depth images aligned (pyramid method, ``direct_consistency``),
        started at the odometry, or the odometry itself where that fails or cannot run."""
        D = self.odometry_poses
        odo = relative(D[a], D[b])
        o = self.options
        if a == b or not o.direct_consistency:
            return odo
        if (a, b) in self._hops:
            return self._hops[(a, b)]
        da, db = self.depth_of(a), self.depth_of(b)
        T = odo
        if da is not None and db is not None and o.method_for(da.shape[1]) == "pyramid":
            oa, ob = self._offset(a), self._offset(b)
            popts = o.pyramid_options(da.shape[1], da.shape[0])
            pa, pb = self._pyramid(a, da, popts), self._pyramid(b, db, popts)
            s = align(pa, pb, np.linalg.inv(oa) @ odo @ ob, popts, masked_start=False)
            if s.ok:
                T = oa @ s.relative @ np.linalg.inv(ob)
        self._hops[(a, b)] = T
        return T

    def check(self, i: int, j: int) -> Candidate:
        if self.verified and j < self.verified[-1][1]:
            raise JlawError(f"proposals must come in order of j: ({i}, {j}) after j = {self.verified[-1][1]}")
        o = self.options
        di, dj = self.depth_of(i), self.depth_of(j)
        if di is None or dj is None:
            return Candidate(i, j, None, "no-depth")
        D = self.odometry_poses
        oi, oj = self._offset(i), self._offset(j)
        T0 = np.linalg.inv(oi) @ relative(D[i], D[j]) @ oj
        ok, Td, rec, back = self._align(i, j, di, dj, T0)
        T = oi @ Td @ np.linalg.inv(oj)
        if not ok:
            return Candidate(i, j, T, "icp", rec)
        if self._path is None:
            steps = np.linalg.norm(np.diff(np.asarray(D, float)[:, :3, 3], axis=0), axis=1)
            self._path = np.concatenate([[0.0], np.cumsum(steps)])
        moved = np.linalg.norm((np.linalg.inv(relative(D[i], D[j])) @ T)[:3, 3])
        if moved > o.max_correction + o.correction_per_metre * abs(self._path[j] - self._path[i]):
            return Candidate(i, j, T, "drift", rec)
        if back is None or np.linalg.norm(se3_log(Td @ back)[3:]) > o.fb_translation:
            return Candidate(i, j, T, "forward-backward", rec)
        agree = False
        tried = 0
        for i2, j2, T2 in reversed(self.verified):
            if j - j2 > o.window or tried >= int(o.consistency_checks):
                break
            if abs(i - i2) > o.window:
                continue
            tried += 1
            pred = self._hop(i, i2) @ T2 @ self._hop(j2, j)
            d = se3_log(relative(pred, T))
            if (
                np.linalg.norm(d[3:]) <= o.consistency_translation
                and np.degrees(np.linalg.norm(d[:3])) <= o.consistency_angle_deg
            ):
                agree = True
                break
        self.verified.append((i, j, T))
        return Candidate(i, j, T, "accepted" if agree else "consistency", rec)


__all__ = ["VerifyOptions", "Candidate", "LoopVerifier", "align_loop", "inlier_count", "starts_around", "METHODS"]
