"""`jlaw train tum`: the SE(3) world model, pose decoder and place model from TUM-layout sequences.

- **Phase 1**: a CNN encoder E(o) and a residual MLP predictor P(z, a) trained
  jointly with the JEPA loss + SIGReg (`jlaw_gtsam.training.jepa.train_jepa`) on
  every frame but the held-out ones (below); the action a_t is the **measured odometry** between frames t and
  t + 1 as a twist ``se3_log(T_t^-1 T_t+1) = [omega, v]`` (from ``odometry.txt``;
  without one, computed from ``depth.txt`` as `jlaw smooth` does,
  `jlaw_gtsam.pipelines.recording_odometry`, cached beside the checkpoint; a
  sequence with neither uses its ground-truth relative poses instead). Two
  additions make the embedding a function of where the camera is rather than of
  the recording (docs/sequences.md, "h(x) transfer"): the **pose-aware term**
  (``pose_weight``, default 1: the fraction of the embedding's variance that an
  MLP of the ground-truth pose features does not explain) and **augmentation**
  (``augment``: per clip a colour gain / offset and random occluding rectangles,
  as lighting and moving objects change between recordings).
- **Phase 2**: the pose decoder h(x) (an MLP on the 12 pose features,
  translation + rotation entries) fitted to the frozen encoder's embeddings at
  the ground-truth poses (`train_decoder`). Its error on a new recording is
  measured on **held-out frames** (`heldout_rows`: the last sequence, or the last
  25 % of a single one) that neither Phase 1 nor that h saw; the coupling sigma
  smoothing uses is that error per dimension inflated by its autocorrelation
  time (`jlaw_gtsam.factors.calibration`: the error of h is nearly the same from
  one frame to the next, so N coupling factors carry the information of N / tau
  independent ones), as the train RMS would be far too confident in a room h
  has not seen.
- **Place model** (`jlaw_gtsam.models.places`): revisit pairs of the training
  sequences (`find_pose_revisits` on their ground truth) against random non-revisit
  pairs (half of them near in space, the hard ones), a logistic pair classifier
  on latents; threshold by F1 on the last sequence's pairs. Its proposals are
  then verified on the training sequences as smoothing will do
  (`jlaw_gtsam.slam.loop_closure`, when they have depth and intrinsics), and the
  per-axis spread of the accepted loops against ground truth gives the loop sigmas.
- **Sigmas** the smoother reads from the checkpoint: prediction (train RMS of
  P(z_t, a_t) - z_t+1), coupling (held-out h RMS; per dimension, calibrated), latent loop (RMS of z_i - z_j
  at revisits), odometry (per-axis RMS of the odometry against ground-truth
  relative poses), pose loop (above).

Everything goes into one checkpoint directory (safetensors + config.json, see
`jlaw_gtsam.models.checkpoint`); the numbers above are in its meta.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import dead_reckon, relative, se3_log
from jlaw_gtsam.data.calibration import depth_camera
from jlaw_gtsam.data.revisits import find_pose_revisits
from jlaw_gtsam.data.sequence import Sequence, load_sequence
from jlaw_gtsam.factors.calibration import calibrated_sigmas, choose_scale
from jlaw_gtsam.models.checkpoint import save_checkpoint
from jlaw_gtsam.models.encoder import encode
from jlaw_gtsam.models.networks import PoseFeatureDecoder, pose_features
from jlaw_gtsam.models.places import PlaceModel, fit_place_model
from jlaw_gtsam.models.world_model import build_world_model
from jlaw_gtsam.pipelines.recording_odometry import with_computed_odometry
from jlaw_gtsam.slam.loop_closure import LoopVerifier, VerifyOptions
from jlaw_gtsam.training.decoder import train_decoder
from jlaw_gtsam.training.jepa import train_jepa

Say = Callable[[str], None]
KIND = "jlaw-se3-sequence"
ACTION = "measured odometry twist se3_log(T_t^-1 T_t+1) = [omega, v]"
#: sigmas used when the training data cannot measure them (rad x3, m x3)
DEFAULT_MOT_SIGMAS = (0.002, 0.002, 0.002, 0.005, 0.005, 0.005)
DEFAULT_LOOP_X_SIGMAS = (0.01, 0.01, 0.01, 0.02, 0.02, 0.02)
#: floors of measured sigmas (a perfect simulator must not make the graph infinitely confident)
MOT_SIGMA_FLOOR = (1e-4, 1e-4, 1e-4, 2e-4, 2e-4, 2e-4)
LOOP_X_SIGMA_FLOOR = (1.5e-3, 1.5e-3, 1.5e-3, 3e-3, 3e-3, 3e-3)


@dataclass
class TumTrainConfig:
    steps: int = 1500
    decoder_steps: int = 3000
    batch_size: int = 32
    image_size: int = 64
    latent_dim: int = 32
    channels: tuple = (16, 32, 64, 64)
    projector_hidden: int = 128
    predictor_hidden: int = 128
    decoder_hidden: int = 128
    num_projections: int = 256
    place_min_gap: int = 90
    place_stride: int = 5
    negatives_per_sequence: int = 400
    pose_weight: float = 1.0  # the pose-aware encoder term (training.jepa); 0: plain JEPA + SIGReg
    augment: bool = True  # colour and occlusion augmentation of Phase 1's clips (training.jepa.augment_clips)
    seed: int = 0
    device: str = "auto"

    def validate(self) -> TumTrainConfig:
        for name in ("steps", "decoder_steps", "place_min_gap", "place_stride", "negatives_per_sequence"):
            if int(getattr(self, name)) < 1:
                raise JlawError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.batch_size < 2:
            raise JlawError(f"--batch-size must be at least 2, got {self.batch_size}")
        if not 16 <= self.image_size <= 512:
            raise JlawError(f"--image-size must be between 16 and 512, got {self.image_size}")
        if self.latent_dim < 1:
            raise JlawError(f"--latent-dim must be positive, got {self.latent_dim}")
        if not (self.pose_weight >= 0 and np.isfinite(self.pose_weight)):
            raise JlawError(f"--pose-weight must be a non-negative number, got {self.pose_weight}")
        return self


@dataclass
class TrainSequence:
    seq: Sequence
    frames: np.ndarray  # (N, S, S, 3) uint8 at the encoder's size
    actions: np.ndarray  # (N-1, 6)
    poses: np.ndarray  # (N, 4, 4) ground truth
    odometry: np.ndarray  # (N-1, 4, 4) the measured (or ground-truth) relative poses
    odometry_source: str
    targets: np.ndarray | None = None  # (N, D) after Phase 1


def load_training_sequences(
    dirs, image_size: int, say: Say | None = None, *, camera: str | None = None, cache_dir=None
) -> list[TrainSequence]:
    """Every directory as a training sequence: all frames need a ground-truth pose. Without odometry.txt the
    odometry is computed from depth.txt into ``cache_dir`` (``camera``: ``--camera``)."""
    out = []
    names = set()
    for d in dirs:
        s = load_sequence(d, require_odometry=False, require_groundtruth=True)
        if camera is not None or (s.odometry is None and (s.root / "depth.txt").is_file()):
            if cache_dir is None:
                raise JlawError(f"{d}: no odometry.txt: computing it from depth.txt needs a cache directory")
            s = with_computed_odometry(s, cache_dir=cache_dir, camera=camera, say=say)
        if s.name in names:
            raise JlawError(f"{d}: two training sequences are named {s.name!r}")
        names.add(s.name)
        if not s.gt_mask.all():
            missing = int((~s.gt_mask).sum())
            raise JlawError(
                f"{d}: {missing} of {len(s)} frames of rgb.txt have no ground-truth pose within the association "
                "tolerance; training needs a pose for every frame"
            )
        if s.odometry is not None:
            odo, src = s.odometry, (s.odometry_info or {}).get("source", "odometry.txt")
        else:
            odo = np.stack([relative(s.groundtruth[k], s.groundtruth[k + 1]) for k in range(len(s) - 1)])
            src = "groundtruth.txt (no odometry.txt)"
        out.append(TrainSequence(s, s.frames(image_size), np.stack([se3_log(o) for o in odo]), s.groundtruth, odo, src))
        if say:
            say(f"{s.root}: {len(s)} frames, actions from {src}, depth {'yes' if s.has_depth else 'no'}")
    if not out:
        raise JlawError("no training sequences given")
    return out


def _fit_decoder(feats, targets, cfg: TumTrainConfig, progress: bool):
    return train_decoder(
        None,
        feats,
        targets=targets,
        steps=cfg.decoder_steps,
        hidden=cfg.decoder_hidden,
        device=cfg.device,
        progress=progress,
        seed=cfg.seed,
        val_fraction=0.0,
    ).model.to("cpu")


def _rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def heldout_rows(data: list[TrainSequence]) -> list[slice]:
    """Per sequence, the frames no part of Phase 1 or of h's fit may see, so that h's error on them is the error
    on a new recording of the room: the whole last sequence, or with a single sequence its last 25 %."""
    if len(data) >= 2:
        return [slice(0, 0)] * (len(data) - 1) + [slice(None)]
    return [slice(max(2, int(0.75 * len(data[0].poses))), None)]


def phase1_rows(data: list[TrainSequence]) -> list[slice]:
    """The complement of `heldout_rows`: the frames Phase 1 trains on."""
    if len(data) >= 2:
        return [slice(None)] * (len(data) - 1) + [slice(0, 0)]
    return [slice(0, heldout_rows(data)[0].start)]


def heldout_decoder_error(data: list[TrainSequence], cfg: TumTrainConfig, progress: bool) -> dict:
    """Per dimension, the error of h on the held-out frames (`heldout_rows`: never seen by the encoder, the
    pose-aware term or h): h fitted on the other frames, with its calibration (`factors.calibration`)."""
    held = heldout_rows(data)
    if len(data) >= 2:
        method = f"h fitted on the other sequences, tested on {data[-1].seq.name} (held out of all training)"
        fit = [(d, slice(None)) for d in data[:-1]]
        test = data[-1], slice(None)
    else:
        method = "h fitted on the first 75 % of the one sequence, tested on its last 25 % (held out of all training)"
        fit = [(data[0], slice(0, held[0].start))]
        test = data[0], held[0]
    feats = pose_features(torch.as_tensor(np.concatenate([d.poses[sl] for d, sl in fit]))).numpy()
    dec = _fit_decoder(feats, np.concatenate([d.targets[sl] for d, sl in fit]), cfg, progress).double().eval()
    d, sl = test
    with torch.no_grad():
        r = PoseFeatureDecoder(dec)(torch.as_tensor(d.poses[sl])).numpy() - d.targets[sl]
    cal = calibrated_sigmas([r])
    return {
        "method": method,
        "rms": _rms(r),
        "per_sequence": {d.seq.name: _rms(r)},
        "target_std": float(d.targets[sl].std(axis=0).mean()),
        "calibration": cal.as_dict(),
    }, dec


def place_pairs(d: TrainSequence, cfg: TumTrainConfig, rng: np.random.Generator, label_distance, label_angle):
    """(zi, zj, labels) of one sequence: every ground-truth revisit, and non-revisit pairs (half near in space)."""
    P = d.poses
    rv = find_pose_revisits(P, max_distance=label_distance, max_angle_deg=label_angle, min_gap=cfg.place_min_gap)
    pos = rv.pairs()
    n = len(P)
    if n <= cfg.place_min_gap:
        return np.zeros((0, d.targets.shape[1])), np.zeros((0, d.targets.shape[1])), np.zeros(0)
    pos_i = np.array([i for i, _ in pos], np.int64).reshape(-1)
    pos_j = np.array([j for _, j in pos], np.int64).reshape(-1)
    axis = P[:, :3, 2]
    neg_i, neg_j = [], []
    near_wanted = cfg.negatives_per_sequence // 2
    tries = 0
    while len(neg_i) < cfg.negatives_per_sequence and tries < 50 * cfg.negatives_per_sequence:
        tries += 1
        j = int(rng.integers(cfg.place_min_gap, n))
        i = int(rng.integers(0, j - cfg.place_min_gap + 1))
        dist = np.linalg.norm(P[i, :3, 3] - P[j, :3, 3])
        ang = np.degrees(np.arccos(np.clip(axis[i] @ axis[j], -1, 1)))
        if dist <= 2 * label_distance and ang <= 2 * label_angle:
            continue  # a revisit or too close to call
        near = dist <= 3 * label_distance
        if not near and len(neg_i) < near_wanted and tries < 25 * cfg.negatives_per_sequence:
            continue  # fill the near half first (the hard negatives the gate lets through)
        neg_i.append(i)
        neg_j.append(j)
    i = np.r_[pos_i, np.asarray(neg_i, np.int64)]
    j = np.r_[pos_j, np.asarray(neg_j, np.int64)]
    y = np.r_[np.ones(len(pos_i)), np.zeros(len(neg_i))]
    return d.targets[i], d.targets[j], y


def train_places(data: list[TrainSequence], cfg: TumTrainConfig, say: Say | None = None) -> tuple[PlaceModel, dict]:
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 17]))
    label_distance, label_angle = 0.3, 20.0
    pairs = [place_pairs(d, cfg, rng, label_distance, label_angle) for d in data]
    stack = lambda ps: tuple(np.concatenate([p[k] for p in ps]) for k in range(3))  # noqa: E731
    train_p = stack(pairs[:-1]) if len(data) >= 2 else stack(pairs)
    val_p = stack(pairs[-1:]) if len(data) >= 2 else None
    tr_y = train_p[2]
    if not len(tr_y) or tr_y.min() == tr_y.max():
        raise JlawError(
            f"the training sequences have {int(tr_y.sum())} revisits (ground-truth poses within {label_distance} m and "
            f"{label_angle} deg, at least {cfg.place_min_gap} frames apart) among {len(tr_y)} pairs: the place model "
            "needs both revisits and non-revisits (longer sequences that come back to earlier places)"
        )
    model = fit_place_model(
        train_p,
        val_p if val_p is not None and 0 < val_p[2].sum() < len(val_p[2]) else None,
        min_gap=cfg.place_min_gap,
        stride=cfg.place_stride,
        label_distance=label_distance,
        label_angle_deg=label_angle,
    )
    ev = {}
    for name, p in (("train", train_p), ("val", val_p)):
        if p is None or not len(p[2]):
            continue
        pred = model.loop.prob(p[0], p[1]) >= model.loop.threshold
        y = p[2] > 0.5
        tp = int(np.sum(pred & y))
        ev[name] = {
            "pairs": int(len(y)),
            "revisits": int(y.sum()),
            "precision": tp / max(1, int(pred.sum())),
            "recall": tp / max(1, int(y.sum())),
        }
    if say:
        v = ev.get("val", ev["train"])
        say(
            f"place model: threshold {model.loop.threshold:.2f}, pair precision {v['precision']:.2f} / recall "
            f"{v['recall']:.2f} ({'last sequence' if 'val' in ev else 'training pairs'})"
        )
    return model, ev


def proposal_quality(proposals, P: np.ndarray, model: PlaceModel) -> dict:
    """Precision of proposals against ground truth (a proposal is right when it is a revisit by the labels'
    definition)."""
    good = 0
    for i, j, _ in proposals:
        d = np.linalg.norm(P[i, :3, 3] - P[j, :3, 3])
        a = np.degrees(np.arccos(np.clip(P[i, :3, 2] @ P[j, :3, 2], -1, 1)))
        good += bool(d <= model.label_distance and a <= model.label_angle_deg)
    return {"proposals": len(proposals), "true_revisits": good, "precision": good / max(1, len(proposals))}


def calibrate_loops(data: list[TrainSequence], model: PlaceModel, opts: VerifyOptions, say: Say | None = None):
    """Run the smoother's proposal + verification on the training sequences; per-axis loop sigmas from the
    accepted loops' errors against ground truth (robust spread, floored). Returns (sigmas, report)."""
    errors, report = [], {}
    for d in data:
        s = d.seq
        dr = dead_reckon(d.poses[0], d.odometry)
        props = model.propose(d.targets, dr)
        rep = proposal_quality(props, d.poses, model)
        if s.has_depth and s.odometry is not None:
            cam = depth_camera(s)
            ver = LoopVerifier(cam.K, s.depth, dr, opts.for_width(cam.width))
            acc = []
            for i, j, _ in props:
                c = ver.check(i, j)
                if c.stage == "accepted":
                    e = se3_log(relative(c.relative, relative(d.poses[i], d.poses[j])))
                    acc.append(e)
            errors += acc
            err_t = [float(np.linalg.norm(e[3:])) for e in acc]
            rep.update(
                {
                    "accepted": len(acc),
                    "accepted_translation_error_median": float(np.median(err_t)) if err_t else None,
                    "accepted_within_2cm": int(np.sum(np.asarray(err_t) < 0.02)),
                }
            )
        report[s.name] = rep
    if len(errors) >= 6:
        E = np.abs(np.asarray(errors))
        sig = 1.4826 * np.median(E, axis=0)
        sigmas = tuple(float(max(a, b)) for a, b in zip(sig, LOOP_X_SIGMA_FLOOR))
        source = f"robust spread of {len(errors)} accepted training loops against ground truth (floored)"
    else:
        sigmas, source = DEFAULT_LOOP_X_SIGMAS, "default (fewer than 6 accepted training loops with depth)"
    if say:
        props = sum(r["proposals"] for r in report.values())
        good = sum(r["true_revisits"] for r in report.values())
        acc = sum(r.get("accepted", 0) for r in report.values())
        say(
            f"loop proposals on the training sequences: {props} ({good} true revisits), {acc} verified; sigmas {source}"
        )
    return sigmas, {"source": source, "per_sequence": report}


#: information scales of the calibrated coupling tried on the held-out sequence (0: no coupling)
COUPLE_SCALES = (0.0, 0.3, 1.0, 3.0)


def choose_coupling_scale(data, encoder, predictor, held_decoder, places, verify, sigmas: dict, image_size, say=None):
    """Smooth the held-out sequence (`heldout_rows`) as `jlaw smooth` does, with h fitted without it and the
    calibrated coupling at each scale of `COUPLE_SCALES` (0 = no coupling), and keep the scale of the lowest ATE
    (`factors.calibration.choose_scale`): coupling enters only where it helped on a recording h had not seen.
    Returns (scale, report); scale 1 without a held-out sequence (one training sequence)."""
    from jlaw_gtsam.factors.jacobians import fast_tangents
    from jlaw_gtsam.pipelines.sequence import (
        FrameGraph,
        SequenceModel,
        SequenceOptions,
        prepare,
        solve_batch,
        trajectory_metrics,
    )

    if len(data) < 2:
        return 1.0, {"source": "not chosen (one training sequence: no held-out sequence to smooth)"}
    held = data[-1]
    model = SequenceModel(
        Path("."),
        encoder,
        fast_tangents(predictor),
        fast_tangents(PoseFeatureDecoder(held_decoder).eval()),
        places,
        verify,
        dict(sigmas),
        image_size,
        {},
    )
    opts = SequenceOptions(marginals=False).validate()
    prep = prepare(held.seq, model, opts)
    ate = {}
    for sc in COUPLE_SCALES:
        model.sigmas = {**sigmas, "couple_scale": sc}
        sol = solve_batch(FrameGraph(prep, model, opts))
        ate[sc] = float(trajectory_metrics(sol.poses, held.seq)["ate"])
    scale = choose_scale(ate)
    if say:
        say(
            f"coupling scale on the held-out {held.seq.name}: ATE "
            + ", ".join(f"{sc:g}: {v:.4f} m" for sc, v in ate.items())
            + f" -> {scale:g}"
        )
    return scale, {
        "source": f"lowest ATE of `jlaw smooth` on the held-out {held.seq.name} (h fitted without it)",
        "ate": {f"{sc:g}": v for sc, v in ate.items()},
        "odometry_ate": float(trajectory_metrics(prep.dead_reckoned, held.seq)["ate"]),
        "chosen": scale,
    }


def motion_sigmas(data: list[TrainSequence]) -> tuple[tuple, str]:
    res = [
        se3_log(relative(d.odometry[k], relative(d.poses[k], d.poses[k + 1])))
        for d in data
        if not d.odometry_source.startswith("groundtruth")
        for k in range(len(d.odometry))
    ]
    if len(res) < 10:
        return DEFAULT_MOT_SIGMAS, "default (no odometry.txt in the training sequences)"
    rms = np.sqrt(np.mean(np.square(res), axis=0))
    return tuple(float(max(a, b)) for a, b in zip(rms, MOT_SIGMA_FLOOR)), "per-axis RMS of odometry vs ground truth"


def train_tum(
    dirs,
    out,
    config: TumTrainConfig | None = None,
    *,
    verify: VerifyOptions | None = None,
    progress: bool = True,
    say: Say | None = None,
    threads: int = 1,
    camera: str | None = None,
) -> dict:
    """Train everything on the sequences in ``dirs`` and write the checkpoint directory ``out``; returns its meta.
    Computed odometry (sequences without odometry.txt) is cached in the directory of ``out``."""
    cfg = (config or TumTrainConfig()).validate()
    verify = verify or VerifyOptions()
    torch.set_num_threads(int(threads))
    t0 = time.perf_counter()
    data = load_training_sequences(dirs, cfg.image_size, say, camera=camera, cache_dir=Path(out).resolve().parent)
    used = [(d, sl) for d, sl in zip(data, phase1_rows(data)) if len(d.frames[sl])]
    frames = np.concatenate([d.frames[sl] for d, sl in used])
    acts = np.concatenate([np.r_[d.actions, np.zeros((1, 6))][sl] for d, sl in used]).astype(np.float32)
    ep_len = np.array([len(d.frames[sl]) for d, sl in used])
    feats = None
    if cfg.pose_weight > 0:
        feats = np.concatenate([pose_features(torch.as_tensor(d.poses[sl])).numpy() for d, sl in used])
    model = build_world_model(
        6,
        encoder={
            "kind": "cnn",
            "image_size": cfg.image_size,
            "latent_dim": cfg.latent_dim,
            "channels": list(cfg.channels),
            "projector_hidden": cfg.projector_hidden,
        },
        predictor={"kind": "mlp", "hidden": cfg.predictor_hidden},
        seed=cfg.seed,
    )
    if say:
        pose = f" + pose-aware term (weight {cfg.pose_weight:g})" if cfg.pose_weight > 0 else ""
        say(
            f"phase 1: JEPA + SIGReg{pose}, {cfg.steps} steps on {len(frames)} frames of {len(used)} sequence(s) "
            f"({sum(len(d.frames) for d in data) - len(frames)} frames held out to measure h(x)'s error)"
        )
    res = train_jepa(
        model,
        frames,
        acts,
        ep_len,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        num_projections=cfg.num_projections,
        num_threads=int(threads),
        device=cfg.device,
        progress=progress,
        val_fraction=0.0,
        seed=cfg.seed,
        eval_every=max(cfg.steps, 1),
        warmup_steps=min(50, cfg.steps // 4),
        pose_weight=cfg.pose_weight,
        augment=cfg.augment,
        frame_features=feats,
    )
    t1 = time.perf_counter()
    enc = res.model.encoder.to("cpu").eval()
    predictor = res.model.predictor.to("cpu").double().eval()
    for d in data:
        d.targets = encode(enc, d.frames)
    if say:
        say(f"phase 1 done in {t1 - t0:.0f} s; phase 2: pose decoder h(x), {cfg.decoder_steps} steps")
    feats = pose_features(torch.as_tensor(np.concatenate([d.poses for d in data]))).numpy()
    dec = _fit_decoder(feats, np.concatenate([d.targets for d in data]), cfg, progress).double().eval()
    held, held_dec = heldout_decoder_error(data, cfg, progress)
    t2 = time.perf_counter()
    stats = residual_stats(predictor, PoseFeatureDecoder(dec), data, cfg.place_min_gap)
    stats["heldout_decoder_rms"] = held["rms"]
    if say:
        say(
            f"phase 2 done in {t2 - t1:.0f} s: h(x) RMS {stats['decoder_rms']:.3f} on its training frames, "
            f"{held['rms']:.3f} held out ({held['method']}); latent std {stats['target_std']:.3f}"
        )
    places, place_eval = train_places(data, cfg, say)
    loop_sigmas, loop_report = calibrate_loops(data, places, verify, say)
    mot, mot_source = motion_sigmas(data)
    sigmas = {
        "pred": stats["pred_rms"],
        "couple": held["rms"],
        "couple_source": f"held-out h(x) RMS ({held['method']})",
        "couple_per_dim": held["calibration"]["sigmas"],
        "couple_per_dim_source": "held-out h(x) RMS per dimension x sqrt(its autocorrelation time in frames) "
        "(factors.calibration)",
        "loop": stats["loop_rms"] if stats["loop_rms"] == stats["loop_rms"] else 1.0,
        "mot": list(mot),
        "mot_source": mot_source,
        "loop_x": list(loop_sigmas),
        "loop_x_source": loop_report["source"],
    }
    t3 = time.perf_counter()
    if data[-1].seq.odometry is not None:
        scale, scale_report = choose_coupling_scale(
            data, enc, predictor, held_dec, places, verify, sigmas, cfg.image_size, say
        )
    else:
        scale, scale_report = 1.0, {"source": "not chosen (the held-out sequence has no odometry)"}
    sigmas["couple_scale"] = scale
    sigmas["couple_scale_source"] = scale_report["source"]
    t4 = time.perf_counter()
    meta = {
        "kind": KIND,
        "frameskip": 1,
        "image_size": cfg.image_size,
        "action": ACTION,
        "decoder_input": "pose features (translation, rotation entries) of the camera-to-world pose",
        "config": _plain(asdict(cfg)),
        "train": {
            "sequences": [str(d.seq.root.resolve()) for d in data],
            "frames": [len(d.frames) for d in data],
            "phase1_frames": int(len(frames)),
            "odometry_source": [d.odometry_source for d in data],
            "phase1_seconds": t1 - t0,
            "phase2_seconds": t2 - t1,
            "places_seconds": t3 - t2,
            "coupling_scale_seconds": t4 - t3,
            "jepa_final": {k: float(v) for k, v in res.final.items()},
        },
        "metrics": {**stats, "heldout_decoder": held, "coupling_scale": scale_report},
        "sigmas": sigmas,
        "places": places.to_dict(),
        "places_eval": {"pairs": place_eval, "proposals": loop_report["per_sequence"]},
        "verify": verify.as_dict(),
    }
    save_checkpoint(Path(out), {"encoder": enc, "predictor": predictor, "decoder": dec}, meta=_plain(meta))
    return meta


def residual_stats(predictor, decoder, data: list[TrainSequence], min_gap: int = 90) -> dict:
    """Per-dimension RMS on the training sequences: P(z_t, a_t) - z_t+1, z_t - z_t+1, h(x_t) - z_t, z_i - z_j at
    ground-truth revisits; and the embeddings' std."""
    pr, idr, dr, lr = [], [], [], []
    with torch.no_grad():
        for d in data:
            z = torch.as_tensor(d.targets)
            pr.append((predictor(z[:-1], torch.as_tensor(d.actions)) - z[1:]).numpy())
            idr.append((z[:-1] - z[1:]).numpy())
            dr.append((decoder(torch.as_tensor(d.poses)) - z).numpy())
            pairs = find_pose_revisits(d.poses, min_gap=min_gap).pairs()
            if pairs:
                i, j = np.array(pairs).T
                lr.append(d.targets[i] - d.targets[j])
    return {
        "pred_rms": _rms(np.concatenate(pr)),
        "identity_rms": _rms(np.concatenate(idr)),
        "decoder_rms": _rms(np.concatenate(dr)),
        "loop_rms": _rms(np.concatenate(lr)) if lr else float("nan"),
        "target_std": float(np.concatenate([d.targets for d in data]).std(axis=0).mean()),
    }


def _plain(obj):
    """JSON-safe: tuples to lists, numpy scalars to Python, NaN to None."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and obj != obj:
        return None
    return obj


__all__ = ["TumTrainConfig", "train_tum", "KIND", "ACTION", "load_training_sequences", "heldout_decoder_error"]
