"""`jlaw smooth SEQ_DIR`: one J-LAW graph over a whole recorded SE(3) sequence, batch or online.

Input: a TUM-layout directory (`jlaw_gtsam.data.sequence`: ``rgb.txt``,
``odometry.txt``; ``depth.txt`` + intrinsics for metric loops;
``groundtruth.txt`` only for the anchor and the printed metrics) and a
checkpoint of ``jlaw train tum``. Every frame t of rgb.txt gets a pose x_t and
a latent z_t; the graph holds

- **Φ_obs**: z_t against the frozen encoder's embedding E(o_t) (Cauchy-robust);
- **Φ_pred**: z_t+1 - P(z_t, a_t), a_t the measured odometry twist;
- **Φ_mot**: x_t+1 against x_t ∘ odometry_t (sigmas from the checkpoint);
- **Φ_couple**: z_t - h(x_t) (sigma: the checkpoint's calibrated per-dimension sigmas, h(x)'s held-out error
  inflated by its autocorrelation time, `jlaw_gtsam.factors.calibration`);
- **Φ_loop**: z_i = z_j for every revisit the checkpoint's place model
  proposes from latents and odometry alone (`jlaw_gtsam.models.places`; Cauchy);
- **Φ_loop^X**: x_i^-1 x_j = T for the proposals that pass geometric
  verification on depth (`jlaw_gtsam.slam.loop_closure`; no depth, no pose loops).
  ``loop_proposals`` says whose proposals are verified: ``both`` (default: the
  place model's and the geometric ones of `jlaw_gtsam.slam.proposals`, from the
  dead-reckoned poses alone), ``place`` or ``geometric``. The geometric ones
  enter the pose loops only (a latent loop or landmark needs the place model);
  the depth image nearest each RGB frame (`Sequence.nearest_depth`) is
  verified, its clock offset corrected by the odometry step at that frame;
- **Φ_lmk**: latent landmarks m_k that persist over the whole sequence, one per
  group of frames the proposals tie together (a proposal (i, j) puts j in i's
  landmark, or starts a new one);
- a prior on x_0 at the anchor: the first ground-truth pose when
  groundtruth.txt has one (``--anchor auto``; the frame h(x) was trained in),
  else the identity.

Every factor belongs to the frame at which it becomes known (a loop to its
later frame), and proposals and verification at frame j use frames <= j
only, so the batch graph is exactly the union of the online steps.

Solvers: ``alternating`` (J-LAW block coordinate descent, IRLS on the
coupling; default), ``joint`` (LM over everything), ``pose-only`` (the pose
factors alone, z_t = h(x_t)), ``pose-graph`` (prior + odometry + verified pose
loops: the classical baseline on the same data, no latents). ``online``
feeds the frames one at a time to `IncrementalSmoother` (iSAM2, or its
fixed-lag smoother with ``lag``), keeps the estimate of every frame as it was
when the frame arrived, and ends with the batch solve of the options' solver
on the whole graph started at iSAM2's last estimate (`solve_whole`: the batch
optimum of the same options; with a lag, each frame's last estimate before it
left the window).

Uncertainty: ``pose_sigma`` (N, 6: rad, rad, rad, m, m, m in the pose's own
frame, GTSAM's tangent) and ``latent_sigma`` (N, D): marginal standard
deviations of the Laplace approximation at the solution of the **full**
graph (robust kernels at their current weights), from ``gtsam.Marginals`` on
the batched linearization (batch) or iSAM2's ``marginalCovariance`` (online).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gtsam
import h5py
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import Sidecar, atomic_path, package_version, write_outputs
from jlaw_gtsam.core.io import check_outputs as guard_outputs
from jlaw_gtsam.core.keys import M, X, Z
from jlaw_gtsam.core.lie import dead_reckon, relative, se3_log
from jlaw_gtsam.core.values import stack_poses, stack_vectors
from jlaw_gtsam.data.calibration import depth_camera
from jlaw_gtsam.data.sequence import Sequence, load_sequence
from jlaw_gtsam.data.tum import read_depth, trajectory_text
from jlaw_gtsam.data.tum_download import interpolate_poses
from jlaw_gtsam.eval.metrics import ate_rmse
from jlaw_gtsam.eval.rpe import rpe
from jlaw_gtsam.factors.coupling import CouplingFactor
from jlaw_gtsam.factors.graph import Graph
from jlaw_gtsam.factors.jacobians import fast_tangents
from jlaw_gtsam.factors.latent import landmark_factor, latent_loop_factor, observation_factor
from jlaw_gtsam.factors.noise import gaussian, maybe_robust
from jlaw_gtsam.factors.pose import motion_factor, pose_loop_factor, pose_prior
from jlaw_gtsam.factors.transition import TransitionFactor
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.models.checkpoint import load_checkpoint
from jlaw_gtsam.models.encoder import encode
from jlaw_gtsam.models.networks import PoseFeatureDecoder
from jlaw_gtsam.models.places import PlaceModel
from jlaw_gtsam.pipelines.recording_odometry import with_computed_odometry
from jlaw_gtsam.pipelines.sequence_train import KIND
from jlaw_gtsam.slam.loop_closure import LoopVerifier, VerifyOptions
from jlaw_gtsam.slam.proposals import SOURCES, GeometricProposals, union
from jlaw_gtsam.solvers.alternating import alternating
from jlaw_gtsam.solvers.baselines import joint, pose_only
from jlaw_gtsam.solvers.incremental import IncrementalSmoother
from jlaw_gtsam.solvers.lm import LMParams, optimize

Say = Callable[[str], None]
SOLVERS = ("alternating", "joint", "pose-only", "pose-graph")
ANCHORS = ("auto", "groundtruth", "identity")
FORMAT = "jlaw-smoothed-sequence/1"
#: online progress is saved to the sidecar every this many frames (for --resume)
ONLINE_CHUNK = 25


# ---------------------------------------------------------------- options and model


@dataclass
class SequenceOptions:
    solver: str = "alternating"
    irls: bool = True
    rounds: int = 6
    online: bool = False
    lag: int | None = None
    latent_loops: bool = True
    landmarks: bool = True
    pose_loops: bool = True
    marginals: bool = True
    anchor: str = "auto"
    obs_cauchy: float = 2.0
    loop_cauchy: float = 1.0
    obs_sigma: float | None = None  # None: 0.5 x the checkpoint's prediction sigma
    couple_sigma: float | None = None  # None: the checkpoint's calibrated per-dimension sigmas
    couple_scale: float | None = None  # information x scale of the calibrated coupling; None: the checkpoint's
    #: iSAM2's relinearization threshold: the latents are of unit scale, and at GTSAM's usual 0.01 every step
    #: relinearizes nearly every learned factor of the chain (each one a Python callback)
    relinearize_threshold: float = 0.1
    relinearize_skip: int = 1
    max_iterations: int = 100
    loop_proposals: str = "both"  # whose proposals are verified: both, place (the learned model), geometric

    def validate(self) -> SequenceOptions:
        if self.solver not in SOLVERS:
            raise JlawError(f"--solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.anchor not in ANCHORS:
            raise JlawError(f"--anchor must be one of {', '.join(ANCHORS)}, got {self.anchor!r}")
        if self.loop_proposals not in SOURCES:
            raise JlawError(f"--loop-proposals must be one of {', '.join(SOURCES)}, got {self.loop_proposals!r}")
        if self.lag is not None and not self.online:
            raise JlawError("--lag needs --online")
        if self.lag is not None and int(self.lag) < 2:
            raise JlawError(f"--lag must be at least 2 frames, got {self.lag}")
        if self.online and self.solver not in ("alternating", "joint", "pose-graph"):
            raise JlawError(f"--online runs the joint graph (or the pose graph); --solver {self.solver} is batch only")
        if int(self.rounds) < 1 or int(self.max_iterations) < 1:
            raise JlawError("--rounds and --max-iterations must be at least 1")
        for name in ("obs_cauchy", "loop_cauchy", "obs_sigma", "couple_sigma"):
            v = getattr(self, name)
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise JlawError(f"--{name.replace('_', '-')} must be positive, got {v}")
        if self.couple_scale is not None and not (self.couple_scale >= 0 and math.isfinite(self.couple_scale)):
            raise JlawError(f"--couple-scale must be >= 0 (0: no coupling), got {self.couple_scale}")
        if not self.relinearize_threshold >= 0:
            raise JlawError(f"--relinearize-threshold must be >= 0, got {self.relinearize_threshold}")
        if int(self.relinearize_skip) < 1:
            raise JlawError(f"--relinearize-skip must be at least 1, got {self.relinearize_skip}")
        return self

    @property
    def with_latents(self) -> bool:
        return self.solver != "pose-graph"


@dataclass
class SequenceModel:
    """The networks and calibration of a ``jlaw train tum`` checkpoint, ready for the graph (float64)."""

    path: Path
    encoder: torch.nn.Module
    predictor: torch.nn.Module
    decoder: torch.nn.Module  # h(x) on (B, 4, 4)
    places: PlaceModel
    verify: VerifyOptions
    sigmas: dict
    image_size: int
    meta: dict

    @property
    def latent_dim(self) -> int:
        return int(self.places.latent_dim)


def load_sequence_model(path) -> SequenceModel:
    ck = load_checkpoint(path)
    meta = ck.meta
    if meta.get("kind") != KIND:
        raise JlawError(
            f"checkpoint {path} is not an SE(3) sequence checkpoint (kind {meta.get('kind')!r}); "
            "make one with 'jlaw train tum SEQ_DIR... -o CKPT'"
        )
    try:
        places = PlaceModel.from_dict(meta["places"])
        verify = VerifyOptions(**meta.get("verify", {}))
        sigmas = dict(meta["sigmas"])
        size = int(meta["image_size"])
    except (KeyError, TypeError, ValueError) as exc:
        raise JlawError(f"checkpoint {path}: malformed meta ({exc})") from None
    enc = ck.encoder.float().eval()
    if getattr(enc, "latent_dim", None) != places.latent_dim:
        raise JlawError(f"checkpoint {path}: encoder latent dim {enc.latent_dim} != place model {places.latent_dim}")
    return SequenceModel(
        Path(path),
        enc,
        fast_tangents(ck.predictor.double().eval()),  # float64 values, float32 Jacobian GEMMs
        fast_tangents(PoseFeatureDecoder(ck.decoder.double().eval()).eval()),
        places,
        verify,
        sigmas,
        size,
        meta,
    )


# ---------------------------------------------------------------- preparation: latents, proposals, loops


@dataclass
class Prepared:
    """Everything the graph is made of (saved to the sidecar for --resume)."""

    timestamps: np.ndarray  # (N,)
    targets: np.ndarray  # (N, D) frozen encoder embeddings
    odometry: np.ndarray  # (N-1, 4, 4)
    actions: np.ndarray  # (N-1, 6)
    anchor: np.ndarray  # (4, 4)
    dead_reckoned: np.ndarray  # (N, 4, 4) anchor composed with the odometry
    proposals: np.ndarray  # (P, 3) i, j, probability
    stages: np.ndarray  # (P,) verification stage of each proposal
    pose_loops: np.ndarray  # (K, 2) verified
    loop_relative: np.ndarray  # (K, 4, 4)
    landmarks: np.ndarray  # (A, 2) frame, landmark id
    anchor_source: str = "identity"
    odometry_covariance: np.ndarray | None = None  # (N-1, 6, 6) per step when computed from depth, else None
    proposal_source: np.ndarray | None = None  # (P,) "place", "geometric" or "both"; None: all the place model's

    def place_proposals(self) -> np.ndarray:
        """The proposals the place model made (those the latent loops and landmarks use)."""
        if self.proposal_source is None:
            return self.proposals
        return self.proposals[np.asarray(self.proposal_source) != "geometric"].reshape(-1, 3)

    def arrays(self) -> dict:
        return {k: v for k, v in asdict(self).items() if isinstance(v, np.ndarray)}

    @classmethod
    def from_npz(cls, f) -> Prepared:
        return cls(**{k: f[k] for k in f.files if k != "anchor_source"}, anchor_source=str(f["anchor_source"]))


def landmark_assignments(proposals) -> list[tuple[int, int]]:
    """(frame, landmark) pairs: each proposal (i, j) puts j in i's landmark, or starts one with both."""
    of: dict[int, int] = {}
    out = []
    for i, j in ((int(p[0]), int(p[1])) for p in proposals):
        if i not in of:
            of[i] = len(set(of.values()))
            out.append((i, of[i]))
        if j not in of:
            of[j] = of[i]
            out.append((j, of[j]))
    return out


def prepare(seq: Sequence, model: SequenceModel, opts: SequenceOptions, say: Say | None = None) -> Prepared:
    if seq.odometry is None:
        raise JlawError(f"{seq.root}: no odometry.txt")
    if opts.anchor == "groundtruth" and not (seq.gt_mask is not None and seq.gt_mask[0]):
        raise JlawError(f"{seq.root}: --anchor groundtruth needs a ground-truth pose for the first frame")
    use_gt = opts.anchor in ("auto", "groundtruth") and seq.gt_mask is not None and bool(seq.gt_mask[0])
    anchor = seq.groundtruth[0] if use_gt else np.eye(4)
    t0 = time.perf_counter()
    targets = encode(model.encoder, seq.frames(model.image_size))
    dr = dead_reckon(anchor, seq.odometry)
    place = model.places.propose(targets, dr) if opts.loop_proposals in ("both", "place") else []
    geometric = []
    if opts.loop_proposals in ("both", "geometric") and opts.pose_loops and seq.has_depth:
        geometric = geometric_proposals(model).propose(dr)
    props, sources = union(place, geometric)
    stages, loops, rel = [], [], []
    if opts.pose_loops and seq.has_depth:
        cam = depth_camera(seq)
        files, dstamps = seq.nearest_depth()

        def depth_of(k: int):
            return None if files[k] is None else read_depth(files[k], seq.depth_scale)

        offsets = depth_offsets(seq.timestamps, dr, dstamps)
        ver = LoopVerifier(cam.K, depth_of, dr, model.verify.for_width(cam.width), depth_offsets=offsets)
        for i, j, _ in props:
            c = ver.check(i, j)
            stages.append(c.stage)
            if c.stage == "accepted":
                loops.append((i, j))
                rel.append(c.relative)
    else:
        stages = ["no-depth" if opts.pose_loops else "off"] * len(props)
    prep = Prepared(
        timestamps=seq.timestamps,
        targets=targets,
        odometry=seq.odometry,
        actions=np.stack([se3_log(o) for o in seq.odometry]),
        anchor=anchor,
        dead_reckoned=dr,
        proposals=np.asarray(props, float).reshape(-1, 3),
        stages=np.asarray(stages, dtype="U16"),
        pose_loops=np.asarray(loops, np.int64).reshape(-1, 2),
        loop_relative=np.asarray(rel, float).reshape(-1, 4, 4),
        landmarks=np.asarray(landmark_assignments(place) if opts.landmarks else [], np.int64).reshape(-1, 2),
        anchor_source="groundtruth (first pose)" if use_gt else "identity",
        odometry_covariance=seq.odometry_covariance,
        proposal_source=np.asarray(sources, dtype="U10"),
    )
    if say:
        why = "" if seq.has_depth else " (no depth: no pose loops)"
        n_geo = sum(s != "place" for s in sources)
        say(
            f"{seq.name}: {len(seq)} frames encoded, {len(props)} loop proposals ({len(place)} place model, "
            f"{n_geo} geometric), {len(loops)} verified pose loops{why}, "
            f"{len({int(k) for _, k in prep.landmarks})} landmarks ({time.perf_counter() - t0:.1f} s)"
        )
    return prep


def geometric_proposals(model: SequenceModel) -> GeometricProposals:
    """The geometric proposals' rules: the place model's query stride and minimum gap, short hops of at most half
    that gap, the defaults otherwise."""
    gap = int(model.places.min_gap)
    return GeometricProposals(min_gap=gap, stride=int(model.places.stride), skip=min(GeometricProposals.skip, gap // 2))


def depth_offsets(stamps: np.ndarray, poses: np.ndarray, depth_stamps: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ``X_k^-1 X_d(k)``: the pose of frame k's depth image (taken at ``depth_stamps[k]``, NaN: none)
    in its camera, from ``poses`` at frames k - 1 and k only (constant-velocity extrapolation past frame k), so
    a loop verified at frame j uses no later frame; identity where the stamps agree."""
    out = np.tile(np.eye(4), (len(stamps), 1, 1))
    for k, s in enumerate(np.asarray(depth_stamps, float)):
        if not np.isfinite(s) or abs(s - stamps[k]) < 1e-9 or len(stamps) < 2:
            continue
        a = max(0, k - 1)
        b = a + 2
        Q = interpolate_poses(stamps[a:b], poses[a:b], np.array([s]))[0]
        out[k] = relative(poses[k], Q)
    return out


# ---------------------------------------------------------------- the graph, frame by frame


@dataclass
class Terms:
    """The noise models of every term (shared by all factors of a term)."""

    obs: object
    pred: object
    mot: object
    couple: object
    loop: object
    loop_x: object
    lmk: object
    prior: object
    sigmas: dict = field(default_factory=dict)


def term_models(model: SequenceModel, opts: SequenceOptions) -> Terms:
    s = model.sigmas
    D = model.latent_dim
    pred = float(s["pred"])
    obs = opts.obs_sigma or 0.5 * pred
    scale = 1.0  # the checkpoint's choice on its held-out sequence, or --couple-scale; 0: no coupling
    if opts.couple_sigma:
        couple = float(opts.couple_sigma)
    elif s.get("couple_per_dim") and len(s["couple_per_dim"]) == D:  # calibrated (factors.calibration)
        scale = float(s.get("couple_scale", 1.0) if opts.couple_scale is None else opts.couple_scale)
        couple = [float(v) / math.sqrt(scale) if scale > 0 else float(v) for v in s["couple_per_dim"]]
    else:  # checkpoints written before the calibration: the held-out RMS
        couple = float(s["couple"])
    loop = float(s.get("loop") or 1.0)
    sig = {
        "obs": obs,
        "obs_cauchy": opts.obs_cauchy,
        "pred": pred,
        "couple": couple,
        "couple_scale": scale,
        "loop": loop,
        "loop_cauchy": opts.loop_cauchy,
        "lmk": loop / math.sqrt(2.0),
        "mot": list(s["mot"]),
        "loop_x": list(s["loop_x"]),
        "prior_x": 1e-3,
    }
    return Terms(
        obs=maybe_robust(D, obs, opts.obs_cauchy),
        pred=gaussian(D, pred),
        mot=gaussian(6, np.asarray(s["mot"], float)),
        couple=None if scale == 0 else gaussian(D, np.asarray(couple, float)),
        loop=maybe_robust(D, loop, opts.loop_cauchy),
        loop_x=gaussian(6, np.asarray(s["loop_x"], float)),
        lmk=gaussian(D, sig["lmk"]),
        prior=gaussian(6, 1e-3),
        sigmas=sig,
    )


class FrameGraph:
    """The factors and new variables of each frame (see the module docstring)."""

    def __init__(self, prep: Prepared, model: SequenceModel, opts: SequenceOptions):
        self.prep, self.model, self.opts = prep, model, opts
        self.terms = term_models(model, opts)
        n = len(prep.timestamps)
        self.loops_at: dict[int, list[int]] = {}
        for k, (_, j) in enumerate(prep.pose_loops):
            self.loops_at.setdefault(int(j), []).append(k)
        self.latent_loops_at: dict[int, list[int]] = {}
        place = prep.place_proposals()
        if opts.with_latents and opts.latent_loops:
            for i, j, _ in place:
                self.latent_loops_at.setdefault(int(j), []).append(int(i))
        #: frame j -> (frame, landmark, new) of the landmark factors that arrive with j (see landmark_assignments)
        self.lmk_at: dict[int, list[tuple[int, int, bool]]] = {}
        if opts.with_latents and opts.landmarks:
            of: dict[int, int] = {}
            for i, j in ((int(q[0]), int(q[1])) for q in place):
                entries = []
                if i not in of:
                    of[i] = len(set(of.values()))
                    entries.append((i, of[i], True))
                if j not in of:
                    of[j] = of[i]
                    entries.append((j, of[j], False))
                self.lmk_at.setdefault(j, []).extend(entries)
        self.n = n
        cov = prep.odometry_covariance  # computed odometry: a noise model per step
        self.mot_at = None if cov is None else [gtsam.noiseModel.Gaussian.Covariance(np.asarray(c, float)) for c in cov]

    def step(self, t: int, graph: Graph, values: gtsam.Values, pose_guess: np.ndarray | None = None) -> None:
        """Add frame t's factors to ``graph`` and its new variables to ``values``."""
        p, tm, lat = self.prep, self.terms, self.opts.with_latents
        values.insert(X(t), gtsam.Pose3(p.dead_reckoned[t] if pose_guess is None else pose_guess))
        if t == 0:
            graph.add(pose_prior(X(0), p.anchor, noise_model=tm.prior), "prior")
        else:
            mot = tm.mot if self.mot_at is None else self.mot_at[t - 1]
            graph.add(motion_factor(X(t - 1), X(t), p.odometry[t - 1], noise_model=mot), "mot")
        for k in self.loops_at.get(t, []):
            i = int(p.pose_loops[k, 0])
            graph.add(pose_loop_factor(X(i), X(t), p.loop_relative[k], noise_model=tm.loop_x), "loop_x")
        if not lat:
            return
        values.insert(Z(t), np.asarray(p.targets[t], float))
        graph.add(observation_factor(Z(t), p.targets[t], noise_model=tm.obs), "obs")
        if t > 0:
            graph.add(TransitionFactor(self.model.predictor, Z(t - 1), Z(t), p.actions[t - 1], tm.pred), "pred")
        if tm.couple is not None:  # None: the checkpoint's validation chose no coupling (scale 0)
            graph.add(CouplingFactor(self.model.decoder, X(t), Z(t), tm.couple), "couple")
        D = self.model.latent_dim
        for i in self.latent_loops_at.get(t, []):
            graph.add(latent_loop_factor(Z(i), Z(t), D, noise_model=tm.loop), "loop")
        for s, k, new in self.lmk_at.get(t, []):
            if new:
                values.insert(M(k), 0.5 * (p.targets[s] + p.targets[t]))
            graph.add(landmark_factor(Z(s), M(k), D, noise_model=tm.lmk), "lmk")

    def whole(self) -> tuple[Graph, gtsam.Values]:
        g, v = Graph(), gtsam.Values()
        for t in range(self.n):
            self.step(t, g, v)
        return g, v


# ---------------------------------------------------------------- solving


@dataclass
class Solution:
    poses: np.ndarray  # (N, 4, 4)
    latents: np.ndarray | None  # (N, D)
    landmarks: np.ndarray | None  # (K, D)
    report: dict
    values: gtsam.Values | None = None
    graph: gtsam.NonlinearFactorGraph | None = None
    smoother: IncrementalSmoother | None = None


def solve_batch(fg: FrameGraph, say: Say | None = None) -> Solution:
    graph, initial = fg.whole()
    est, report = solve_whole(fg, graph, initial, say)
    return _solution(fg, est, report, graph)


def solve_whole(fg: FrameGraph, graph, initial: gtsam.Values, say: Say | None = None) -> tuple[gtsam.Values, dict]:
    """The whole graph by the options' solver from ``initial``: the batch solve, and the online finish (from
    iSAM2's estimate), so both end on the same kind of optimum and the finish costs at most one batch solve."""
    opts = fg.opts
    params = LMParams(max_iterations=opts.max_iterations)
    t0 = time.perf_counter()
    if opts.solver == "pose-graph":
        est, rep = optimize(graph, initial, params)
        rep.method = "pose-graph"
    elif opts.solver == "joint":
        est, rep = joint(graph, initial, params)
    elif opts.solver == "pose-only":
        est, rep = pose_only(graph, initial, params)
    elif fg.terms.couple is None:  # no coupling: poses and latents are two separate problems, one LM solves both
        est, rep = joint(graph, initial, params)
        rep.method = "joint LM (no coupling: scale 0 chosen on the checkpoint's held-out sequence)"
    else:

        def tick(k, err):
            if say:
                say(f"  round {k}/{opts.rounds}: objective {err:.6g}")

        est, rep = alternating(graph, initial, rounds=opts.rounds, irls=opts.irls, lm_params=params, progress=tick)
    report = {
        "method": rep.method,
        "iterations": int(rep.iterations),
        "initial_error": float(rep.initial_error),
        "final_error": float(rep.final_error),
        "seconds": time.perf_counter() - t0,
        "factors": int(graph.size()),
        "terms": {k: float(v) for k, v in rep.terms.items()},
    }
    return est, report


def _solution(fg: FrameGraph, est: gtsam.Values, report: dict, graph) -> Solution:
    n = fg.n
    poses = stack_poses(est, [X(t) for t in range(n)])
    lat = stack_vectors(est, [Z(t) for t in range(n)]) if fg.opts.with_latents else None
    ks = sorted({int(k) for _, k in fg.prep.landmarks}) if fg.opts.with_latents else []
    lmk = stack_vectors(est, [M(k) for k in ks]) if ks else None
    return Solution(poses, lat, lmk, report, est, graph)


def marginal_sigmas(graph, values: gtsam.Values, n: int, with_latents: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """(pose_sigma (n, 6), latent_sigma (n, D) or None): sqrt of the diagonal of each variable's marginal
    covariance, from gtsam.Marginals on the batched linearization at ``values``."""
    lin = BatchLinearizer(graph).linearize(values)
    marg = gtsam.Marginals(lin, values)
    ps = np.stack([np.sqrt(np.diag(marg.marginalCovariance(X(t)))) for t in range(n)])
    ls = np.stack([np.sqrt(np.diag(marg.marginalCovariance(Z(t)))) for t in range(n)]) if with_latents else None
    return ps, ls


def _start_smoother(fg: FrameGraph) -> IncrementalSmoother:
    lag = None if fg.opts.lag is None else float(fg.opts.lag)
    return IncrementalSmoother(
        relinearize_threshold=fg.opts.relinearize_threshold, relinearize_skip=fg.opts.relinearize_skip, lag=lag
    )


def solve_online(
    fg: FrameGraph,
    sidecar: Path | None = None,
    resume: dict | None = None,
    progress: bool = False,
    say: Say | None = None,
) -> tuple[Solution, dict]:
    """Feed the frames one at a time; returns the final solution and the per-frame online arrays
    (``online_pose``, ``online_latent``, ``online_step_seconds``).

    Without a lag the final solution is the batch solve of the options' solver (`solve_whole`) on the whole
    graph started from the smoother's last estimate. With a lag, each frame's final estimate is its
    last one before the fixed-lag smoother marginalised it, and factors that reach further back than the lag
    (old loops and landmark members) cannot be added: they are dropped and counted."""
    n, lat, lag = fg.n, fg.opts.with_latents, fg.opts.lag
    sm = _start_smoother(fg)
    online_pose = np.zeros((n, 4, 4))
    online_lat = np.zeros((n, fg.model.latent_dim)) if lat else None
    last_pose_est, last_lat_est = np.zeros((n, 4, 4)), (np.zeros((n, fg.model.latent_dim)) if lat else None)
    secs = np.zeros(n)
    start, dropped = 0, 0
    saved = None
    if resume is not None and lag is None:  # replay the saved frames' steps: the same smoother state
        start = int(resume["done"])
        saved = resume["online_pose"][:start]
        secs[:start] = resume["online_step_seconds"][:start]
        if say:
            say(f"resuming the online pass at frame {start} of {n} (replaying its first {start} steps)")
    bar = None
    if progress:
        from jlaw_gtsam.core.progress import progress_bar

        bar = progress_bar(total=n, initial=start, unit="frame", desc="online")
    last_pose = None
    window: set[int] = set()
    try:
        for t in range(n):
            g, v = Graph(), gtsam.Values()
            guess = None if last_pose is None else last_pose @ fg.prep.odometry[t - 1]
            fg.step(t, g, v, guess)
            if lag is not None:  # only factors on variables still in the window (or new) can be added
                g, d = _within(g, window | set(v.keys()))
                dropped += d
            t0 = time.perf_counter()
            out = sm.step(g, v, float(t), estimate="new" if lag is None else "all")
            if t >= start:
                secs[t] = time.perf_counter() - t0
            online_pose[t] = out.atPose3(X(t)).matrix()
            last_pose = online_pose[t]
            if lat:
                online_lat[t] = out.atVector(Z(t))
            if lag is not None:
                window = set(out.keys())
                for k in window:
                    sym = gtsam.Symbol(k)
                    if sym.chr() == ord("x"):
                        last_pose_est[sym.index()] = out.atPose3(k).matrix()
                    elif sym.chr() == ord("z"):
                        last_lat_est[sym.index()] = out.atVector(k)
            if saved is not None and t + 1 == start and say and not np.allclose(online_pose[:start], saved, atol=1e-9):
                say(f"the replayed first {start} online steps differ from the saved ones (another GTSAM build?)")
            if bar is not None and t >= start:
                bar.update(1)
            if lag is None and sidecar is not None and ((t + 1) % ONLINE_CHUNK == 0) and t + 1 < n:
                _save_online(sidecar, sm, t + 1, online_pose, online_lat, secs)
    finally:
        if bar is not None:
            bar.close()
    srt = np.sort(secs[start:])
    report = {
        "method": "online (iSAM2)" if lag is None else f"online (fixed lag {lag})",
        "step_seconds_median": float(np.median(srt)) if len(srt) else float("nan"),
        "step_seconds_p95": float(srt[min(len(srt) - 1, max(0, math.ceil(0.95 * len(srt)) - 1))])
        if len(srt)
        else float("nan"),
        "step_seconds_max": float(srt[-1]) if len(srt) else float("nan"),
        "resumed_at": start,
        "relinearize_threshold": fg.opts.relinearize_threshold,
        "relinearize_skip": fg.opts.relinearize_skip,
        "dropped_factors": dropped,
    }
    t0 = time.perf_counter()
    if lag is None:
        graph, _ = fg.whole()
        est, fin = solve_whole(fg, graph, sm.estimate(), say)
        report.update(finish_method=fin["method"], finish_iterations=fin["iterations"], final_error=fin["final_error"])
        sol = _solution(fg, est, report, graph)
    else:
        sol = Solution(last_pose_est, last_lat_est, None, report)
    report["finish_seconds"] = time.perf_counter() - t0
    sol.smoother = sm
    online = {"online_pose": online_pose, "online_step_seconds": secs}
    if lat:
        online["online_latent"] = online_lat
    return sol, online


def _within(graph: Graph, keys: set) -> tuple[Graph, int]:
    """The factors of ``graph`` whose variables are all in ``keys``, and how many were left out."""
    out, dropped = Graph(), 0
    for i in range(graph.size()):
        f = graph.at(i)
        if all(k in keys for k in f.keys()):
            out.add(f, graph.term(i))
        else:
            dropped += 1
    return out, dropped


def _save_online(sidecar: Path, sm: IncrementalSmoother, done: int, pose, lat, secs) -> None:
    est = sm.estimate()
    vkeys = [int(k) for k in est.keys() if gtsam.Symbol(k).chr() != ord("x")]
    payload = {
        "done": np.int64(done),
        "online_pose": pose[:done],
        "online_step_seconds": secs[:done],
        "estimate_pose": stack_poses(est, [X(t) for t in range(done)]),
        "vector_keys": np.asarray(vkeys, np.int64),
        "vector_values": stack_vectors(est, vkeys) if vkeys else np.zeros((0, 0)),
    }
    if lat is not None:
        payload["online_latent"] = lat[:done]
    _savez(sidecar / "online.npz", **payload)


def _load_online(sidecar: Path) -> dict | None:
    f = sidecar / "online.npz"
    if not f.is_file():
        return None
    with np.load(f) as z:
        out = {k: z[k] for k in z.files}
    out["done"] = int(out["done"])
    return out


def online_marginals(sm: IncrementalSmoother, n: int, with_latents: bool, lag) -> tuple:
    if lag is not None:  # marginalised variables have no marginal left in the smoother
        keep = [t for t in range(n) if sm.estimate().exists(X(t))]
    else:
        keep = list(range(n))
    ps = np.full((n, 6), np.nan)
    ls = None
    for t in keep:
        ps[t] = np.sqrt(np.diag(sm.marginal_covariance(X(t))))
    if with_latents:
        ls = None
        for t in keep:
            s = np.sqrt(np.diag(sm.marginal_covariance(Z(t))))
            if ls is None:
                ls = np.full((n, len(s)), np.nan)
            ls[t] = s
    return ps, ls


# ---------------------------------------------------------------- metrics


def trajectory_metrics(est: np.ndarray, seq: Sequence) -> dict | None:
    """ATE (SE(3)-aligned translation RMSE, evo_ape's definition) and 1-frame RPE against ground truth,
    on the frames that have a ground-truth pose; None without ground truth."""
    if not seq.has_groundtruth or int(seq.gt_mask.sum()) < 3:
        return None
    m = seq.gt_mask
    e, r = est[m], seq.groundtruth[m]
    out = {"ate": ate_rmse(e, r), "frames": int(m.sum())}
    if len(e) >= 2:
        rp = rpe(e, r, 1)
        out["rpe_trans"], out["rpe_rot_deg"] = rp["trans_rmse"], rp["rot_rmse_deg"]
    return out


def proposal_counts(prep: Prepared) -> dict:
    """Proposals and accepted pose loops per source ("place", "geometric", "both")."""
    src = prep.proposal_source if prep.proposal_source is not None else np.full(len(prep.proposals), "place")
    src = np.asarray(src, str)
    acc = np.asarray(prep.stages, str) == "accepted"
    return {
        k: {"proposed": int((src == k).sum()), "accepted": int(((src == k) & acc).sum())}
        for k in ("place", "geometric", "both")
    }


def loop_errors(prep: Prepared, seq: Sequence) -> dict | None:
    """The accepted pose loops against the ground-truth relative poses (frames with a ground-truth pose only):
    translation errors [m] (median, max, how many above 2 cm), for the report only."""
    if not seq.has_groundtruth or not len(prep.pose_loops):
        return None
    m, G = seq.gt_mask, seq.groundtruth
    e = [
        float(np.linalg.norm(se3_log(relative(T, relative(G[i], G[j])))[3:]))
        for (i, j), T in zip(prep.pose_loops, prep.loop_relative)
        if m[i] and m[j]
    ]
    if not e:
        return None
    return {
        "loops": len(e),
        "median": float(np.median(e)),
        "max": float(np.max(e)),
        "above_2cm": int(np.sum(np.asarray(e) > 0.02)),
    }


# ---------------------------------------------------------------- the command's work


def _savez(path: Path, **arrays) -> None:
    """A sidecar piece, atomically; a full disk or another IO failure is one error naming the piece."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


KEY_PARTS = {
    "input": "another input (or its files changed)",
    "checkpoint": "another checkpoint (or its files changed)",
    "options": "other options",
    "version": "another jlaw_gtsam version",
}


def run_key_parts(seq: Sequence, model: SequenceModel, opts: SequenceOptions) -> dict:
    """What a run's result depends on, by content: the sequence's list files and every image it lists, every
    file of the checkpoint directory, every option and the package version (see docs/sequences.md)."""
    from jlaw_gtsam.pipelines.smooth import checkpoint_digest

    inp = seq.fingerprint()
    if seq.odometry_info:  # computed from the depth stream: its options and code version too
        inp = {"files": inp, "computed_odometry": seq.odometry_info["key"]}
    parts = {
        "input": inp,
        "checkpoint": checkpoint_digest(model.path),
        "options": asdict(opts),
        "version": package_version(),
    }
    return json.loads(json.dumps(parts, sort_keys=True, default=str))


def _run_key(parts: dict) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]


def _differs(old: dict | None, parts: dict) -> str:
    old = old if isinstance(old, dict) else {}
    diff = [KEY_PARTS[p] for p in KEY_PARTS if old.get(p) != parts[p]]
    return ", ".join(diff) or "another run"


def output_bytes(frames: int, latent_dim: int) -> int:
    """A generous estimate of the output's and the sidecar's size (checked against the free space up front)."""
    return int(2**18 + frames * (8 * 16 * 4 + 8 * 12 + 4 * 8 * latent_dim) * 2)


def check_outputs(
    out: Path,
    trajectory: Path | None,
    force: bool,
    resume: bool,
    inputs: list[Path],
    checkpoint: Path | None = None,
    need_bytes: int = 0,
) -> None:
    """Every output of a sequence run checked before any work (`jlaw_gtsam.core.io.check_outputs`): never an
    input's file (the sequence, every file of the checkpoint), never inside them, a writable directory with
    room, no existing file without --force / --resume."""
    if out.suffix not in (".h5", ".hdf5"):
        raise JlawError(f"-o {out}: the output must end in .h5 or .hdf5")
    ck = None if checkpoint is None else Path(checkpoint)
    guard_outputs(
        {"-o": out, "--trajectory": trajectory},
        input_files=[ck] if ck is not None and ck.is_file() else [],
        input_dirs=[*inputs, *([ck] if ck is not None and ck.is_dir() else [])],
        force=None,
        need_bytes=need_bytes,
        work_dirs=[out.with_name(out.name + ".partial")],
    )
    for p in [out] + ([trajectory] if trajectory is not None else []):
        if p.exists() and not force and not resume:
            raise JlawError(f"{p} exists; pass --force to replace it")


def smooth_sequence(
    input_dir,
    output_path,
    *,
    checkpoint,
    trajectory=None,
    options: SequenceOptions | None = None,
    resume: bool = False,
    force: bool = False,
    progress: bool = False,
    say: Say | None = None,
    camera: str | None = None,
) -> dict:
    """Smooth the sequence in ``input_dir`` into ``output_path`` (HDF5) and optionally a TUM trajectory file;
    returns a summary dict (see the module docstring for the graph and the datasets). Without odometry.txt the
    odometry is computed from the depth stream (`jlaw_gtsam.pipelines.recording_odometry`; ``camera``:
    ``--camera``), cached beside the output."""
    torch.set_num_threads(1)
    say = say or (lambda m: None)
    opts = (options or SequenceOptions()).validate()
    inp, out = Path(input_dir), Path(output_path)
    traj = Path(trajectory) if trajectory is not None else None
    if out.suffix not in (".h5", ".hdf5"):
        raise JlawError(f"-o {out}: the output must end in .h5 or .hdf5")
    seq = load_sequence(inp, require_odometry=False)
    model = load_sequence_model(checkpoint)
    check_outputs(out, traj, force, resume, [inp], Path(checkpoint), output_bytes(len(seq), model.latent_dim))
    # after the output checks: computing the odometry is the long part of a download's preparation
    seq = with_computed_odometry(seq, cache_dir=out.resolve().parent, camera=camera, say=say)
    t_start = time.perf_counter()
    parts = run_key_parts(seq, model, opts)
    key = _run_key(parts)
    if out.exists() and not force:  # --resume keeps a finished output of this very run, nothing else
        done = _finished(out)
        if resume and done is not None and done[0] == key and (traj is None or traj.exists()):
            say(f"{out}: already complete, kept (--resume)")
            return done[1]
        why = f" (made with {_differs(done[2], parts)})" if resume and done is not None else ""
        raise JlawError(f"{out} exists{why}; pass --force to replace it")
    side = Sidecar(out, "jlaw smooth").acquire()
    try:
        return _smooth_locked(seq, model, opts, (key, parts), side, inp, out, traj, resume, progress, say, t_start)
    finally:
        side.release(remove_if_empty="*.npz")


def _finished(out: Path) -> tuple[str, dict, dict | None] | None:
    """(run key, summary, key parts) of a finished output of this pipeline, or None."""
    try:
        with h5py.File(out, "r") as f:
            if f.attrs.get("format") != FORMAT:
                return None
            parts = json.loads(f.attrs["run_key_parts"]) if "run_key_parts" in f.attrs else None
            return str(f.attrs["run_key"]), json.loads(f.attrs["summary"]), parts
    except (OSError, KeyError, ValueError):
        return None


def _smooth_locked(seq, model, opts, key_parts, side, inp, out, traj, resume, progress, say, t_start) -> dict:
    key, parts = key_parts
    sidecar = side.path
    old = side.manifest()
    if old is None:
        side.write_manifest({"key": key, "parts": parts})
    elif not resume:
        raise JlawError(f"{sidecar} holds an unfinished run; pass --resume to continue it or remove it")
    elif old.get("key") != key:
        raise JlawError(f"{sidecar} was made with {_differs(old.get('parts'), parts)}; remove it to restart")
    if (sidecar / "prepared.npz").is_file():
        with np.load(sidecar / "prepared.npz") as f:
            prep = Prepared.from_npz(f)
        say(f"{seq.name}: resuming with the saved latents and loops")
    else:
        prep = prepare(seq, model, opts, say)
        _savez(sidecar / "prepared.npz", **prep.arrays(), anchor_source=np.array(prep.anchor_source))
    fg = FrameGraph(prep, model, opts)
    n = fg.n
    extra: dict = {}
    t_solve = time.perf_counter()
    if opts.online:
        sol, extra = solve_online(fg, sidecar, _load_online(sidecar) if resume else None, progress, say)
        sol.report["seconds"] = time.perf_counter() - t_solve
        say(
            f"{seq.name}: online, {n} steps: median {1000 * sol.report['step_seconds_median']:.0f} ms, p95 "
            f"{1000 * sol.report['step_seconds_p95']:.0f} ms per frame; finish {sol.report['finish_seconds']:.1f} s"
        )
    else:
        sol = solve_batch(fg, say)
        say(
            f"{seq.name}: {sol.report['method']}, {sol.report['factors']} factors, error "
            f"{sol.report['initial_error']:.6g} -> {sol.report['final_error']:.6g} in {sol.report['seconds']:.1f} s"
        )
    pose_sigma = latent_sigma = None
    marg_s = 0.0
    if opts.marginals:
        t0 = time.perf_counter()
        if opts.online and opts.lag is not None:
            pose_sigma, latent_sigma = online_marginals(sol.smoother, n, opts.with_latents, opts.lag)
        else:
            pose_sigma, latent_sigma = marginal_sigmas(sol.graph, sol.values, n, opts.with_latents)
        marg_s = time.perf_counter() - t0
        say(f"{seq.name}: marginals of {n} poses{' and latents' if opts.with_latents else ''} in {marg_s:.1f} s")
    metrics = {}
    if seq.has_groundtruth:
        metrics["loops"] = loop_errors(prep, seq)
        metrics["smoothed"] = trajectory_metrics(sol.poses, seq)
        metrics["odometry"] = trajectory_metrics(prep.dead_reckoned, seq)
        if opts.online:
            metrics["online"] = trajectory_metrics(extra["online_pose"], seq)
    summary = {
        "input": str(inp),
        "output": str(out),
        "trajectory": None if traj is None else str(traj),
        "frames": n,
        "solver": sol.report["method"],
        "proposals": int(len(prep.proposals)),
        "proposals_by_source": proposal_counts(prep),
        "loop_proposals": opts.loop_proposals,
        "geometric_proposals": geometric_proposals(model).as_dict(),
        "pose_loops": int(len(prep.pose_loops)),
        "landmarks": int(len({int(k) for _, k in prep.landmarks})),
        "anchor": prep.anchor_source,
        "solve": sol.report,
        "marginals_seconds": marg_s,
        "seconds": time.perf_counter() - t_start,
        "metrics": metrics,
        "sigmas": fg.terms.sigmas,
        "odometry_source": (seq.odometry_info or {}).get("source", "odometry.txt"),
        **({"computed_odometry": seq.odometry_info} if seq.odometry_info else {}),
    }
    text = None
    if traj is not None:  # every output made in memory first, then written and renamed together
        text = trajectory_text(
            prep.timestamps,
            sol.poses,
            header=f"jlaw smooth {seq.name}: {sol.report['method']} (checkpoint {model.path.name})",
        )
    image = _h5_image(out, seq, model, opts, prep, sol, extra, pose_sigma, latent_sigma, summary, key_parts)
    # OUT.h5 (the "finished" mark) is renamed last
    write_outputs([(traj, None if text is None else text.encode()), (out, image)])
    side.remove()
    return summary


def _h5_image(out, seq, model, opts, prep: Prepared, sol: Solution, extra, pose_sigma, latent_sigma, summary, kp):
    """The output file's bytes, built in memory (h5py's core driver): HDF5 itself never writes to disk, so a
    full disk is one plain OSError of the final write."""
    key, parts = kp
    with h5py.File(f"{out.name}.in-memory", "w", driver="core", backing_store=False) as f:
        f.create_dataset("timestamp", data=prep.timestamps)
        f.create_dataset("pose", data=sol.poses)
        f.create_dataset("odometry_pose", data=prep.dead_reckoned)
        if sol.latents is not None:
            f.create_dataset("latent", data=sol.latents.astype(np.float32))
        f.create_dataset("target", data=prep.targets.astype(np.float32))
        if pose_sigma is not None:
            f.create_dataset("pose_sigma", data=pose_sigma)
        if latent_sigma is not None:
            f.create_dataset("latent_sigma", data=latent_sigma)
        for k, v in extra.items():
            f.create_dataset(k, data=v)
        g = f.create_group("loops")
        g.create_dataset("proposals", data=prep.proposals[:, :2].astype(np.int64))
        g.create_dataset("probability", data=prep.proposals[:, 2])
        g.create_dataset("stage", data=prep.stages.astype("S16"))
        src = prep.proposal_source if prep.proposal_source is not None else ["place"] * len(prep.proposals)
        g.create_dataset("source", data=np.asarray(src, dtype="S10"))
        g.create_dataset("pose_loops", data=prep.pose_loops)
        g.create_dataset("relative", data=prep.loop_relative)
        lg = f.create_group("landmarks")
        lg.create_dataset("assignments", data=prep.landmarks)
        if sol.landmarks is not None:
            lg.create_dataset("latent", data=sol.landmarks.astype(np.float32))
        if seq.has_groundtruth:
            f.create_dataset("groundtruth", data=seq.groundtruth)
            f.create_dataset("groundtruth_mask", data=seq.gt_mask)
        f.attrs["format"] = FORMAT
        f.attrs["run_key"] = key
        f.attrs["run_key_parts"] = json.dumps(parts, sort_keys=True)
        f.attrs["source"] = str(seq.root)
        f.attrs["checkpoint"] = str(model.path)
        f.attrs["options"] = json.dumps(asdict(opts), default=str)
        f.attrs["summary"] = json.dumps(summary, default=_json_default)
        f.attrs["pose_sigma_units"] = "rad, rad, rad, m, m, m (GTSAM Pose3 tangent [omega, v], body frame)"
        f.flush()
        return bytes(f.id.get_file_image())


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ---------------------------------------------------------------- many inputs


def smooth_job(item: dict) -> dict:
    """One sequence of a many-input run (a top-level function, so worker processes and Ray can call it)."""
    return smooth_sequence(
        item["input"],
        item["output"],
        checkpoint=item["checkpoint"],
        trajectory=item["trajectory"],
        options=SequenceOptions(**item["options"]),
        resume=item["resume"],
        force=item["force"],
        progress=False,
        say=None,
        camera=item.get("camera"),
    )


__all__ = [
    "SequenceOptions",
    "SequenceModel",
    "load_sequence_model",
    "Prepared",
    "prepare",
    "FrameGraph",
    "solve_batch",
    "solve_online",
    "marginal_sigmas",
    "online_marginals",
    "trajectory_metrics",
    "smooth_sequence",
    "smooth_job",
    "landmark_assignments",
    "SOLVERS",
    "FORMAT",
]
