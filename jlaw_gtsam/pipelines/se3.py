"""The WildGS-style SE(3) pipeline: scenes -> models -> graphs -> solvers -> metrics.

Shared by the ``wildgs-*`` experiments and their tests.

Models (Phase 1 and 2 of the paper):

- a JEPA world model (CNN encoder E(o) on 64 px frames, D = 32 by default, and
  an MLP predictor P(z, a)) trained with `models.train.train_jepa` on the
  frames of the *train* scenes only. The action a_t is the **measured
  odometry** between frames t and t + 1 as a 6-vector twist
  ``se3_log(odometry[t])`` = [omega, v] (deployable: no ground truth);
- a pose-to-latent decoder h(x) (an `MLPDecoder` on the 12 pose features
  translation + rotation entries, wrapped as `PoseFeatureDecoder` so it takes
  (B, 4, 4) poses) trained with `train_decoder` on the train scenes'
  ground-truth (motion-capture stand-in) poses against the frozen encoder.

Both are cached as one checkpoint directory under the cache directory
(`jlaw_gtsam.core.settings.Settings.wildgs_cache`), keyed by a hash of the
scene set and the training settings.

Evaluation window on a test scene: frames [0, H). Latent targets are the
frozen encoder's embeddings z*_t = E(o_t) of every frame. **Observed**: every
``obs_stride``-th frame of the first ``1 - outage`` of the window (the
embeddings themselves); **hidden**: every other frame, and the whole final
``outage`` fraction of the window (a visual outage that runs to the end, so the
endpoint is hidden). Latent RMSE is computed over hidden frames only;
endpoint error is ||z_T-1 - z*_T-1||.

Revisits: `find_pose_revisits` on the ground-truth poses inside the window (every
``loop_stride``-th pair). They give latent loops z_i = z_j and pose loops with
measured relative pose = GT relative (x) Exp(noise), noise sigmas 0.005 rad /
0.02 m per axis.

Methods on one window:

- ``open-loop``: z_{t+1} = P(z_t, a_t) from z*_0;
- ``latent-fg`` / ``latent-fg+loops``: obs + pred (+ latent loops), LM;
- ``odometry``: dead-reckoned poses, latents h(x);
- ``pose-only`` (= the classical pose graph): prior + odometry + pose loops, LM,
  latents z_t = h(x_t);
- ``joint`` / ``joint-lbfgs``: LM, or the paper's L-BFGS (strong Wolfe), over X
  and Z of the coupled graph (obs + pred + latent loops + prior + odometry +
  pose loops + coupling);
- ``alternating`` / ``alternating+irls``: J-LAW block coordinate descent on the
  same coupled graph, each block solved by LM; ``alternating-lbfgs`` /
  ``alternating+irls-lbfgs``: the same with the paper's L-BFGS block solver;
- ``pose-only/scene-h-oracle`` and ``alternating/scene-h-oracle``: **oracle
  rows**: the same with h(x) fine-tuned (from the train-scene decoder) on the
  window's observed frames *with their ground-truth poses* (hidden frames are
  not used), its coupling sigma the fit's RMS residual. Ground-truth poses of
  the test window are not available to a deployed method.

Observations and latent loops are Cauchy-robust in the paper's form
(`jlaw_gtsam.factors.noise.robust_term`, ``EvalConfig.kernel``).
"""

from __future__ import annotations

import copy
import hashlib
import json
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import write_json_atomic
from jlaw_gtsam.core.lie import relative, se3_exp, se3_log
from jlaw_gtsam.core.values import stack_poses, stack_vectors
from jlaw_gtsam.data.revisits import find_pose_revisits
from jlaw_gtsam.data.scenes import generate_scenes, load_scenes
from jlaw_gtsam.eval.metrics import ate_rmse, endpoint_error, latent_rmse, translation_rmse
from jlaw_gtsam.eval.rpe import rpe
from jlaw_gtsam.factors.build import BuiltGraph, TermWeights, build_graph
from jlaw_gtsam.factors.noise import DEFAULT_CAUCHY, DEFAULT_KERNEL
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
from jlaw_gtsam.models.encoder import encode
from jlaw_gtsam.models.networks import PoseFeatureDecoder, pose_features
from jlaw_gtsam.models.world_model import build_world_model
from jlaw_gtsam.solvers.alternating import alternating
from jlaw_gtsam.solvers.baselines import joint, open_loop, pose_only
from jlaw_gtsam.solvers.lm import optimize
from jlaw_gtsam.training.decoder import train_decoder
from jlaw_gtsam.training.jepa import train_jepa

Say = Callable[[str], None]

METHODS = (
    "open-loop",
    "latent-fg",
    "latent-fg+loops",
    "odometry",
    "pose-only",
    "joint",
    "joint-lbfgs",
    "alternating",
    "alternating+irls",
    "alternating-lbfgs",
    "alternating+irls-lbfgs",
    "pose-only/scene-h-oracle",
    "alternating/scene-h-oracle",
)
#: methods that use ground-truth information of the test window (reported, labelled as oracle)
ORACLE_METHODS = ("pose-only/scene-h-oracle", "alternating/scene-h-oracle")


# ---------------------------------------------------------------- configuration


@dataclass
class ModelConfig:
    size: int = 64
    latent_dim: int = 32
    channels: tuple = (16, 32, 64, 64)
    projector_hidden: int = 128
    predictor_hidden: int = 128
    jepa_steps: int = 1500
    batch_size: int = 32
    num_projections: int = 256
    decoder_steps: int = 3000
    decoder_hidden: int = 128
    seed: int = 0


@dataclass
class EvalConfig:
    obs_stride: int = 2
    outage: float = 0.25
    loop_stride: int = 3
    loop_noise: tuple = (0.005, 0.005, 0.005, 0.02, 0.02, 0.02)
    rounds: int = 6
    scene_h_steps: int = 300
    obs_sigma: float = 0.02
    mot_sigmas: tuple = (0.0015, 0.0015, 0.0015, 0.002, 0.002, 0.002)
    methods: tuple = METHODS
    seed: int = 0
    #: coupling sigma of the train-scene h: "train" (its RMS on the train scenes) or "heldout" (its RMS on a
    #: train scene left out of its fit, leave-one-scene-out over the train scenes: h on an unseen sequence)
    couple_sigma_source: str = "train"
    #: robust observation and latent-loop terms (`TermWeights.kernel`); Cauchy scales on the raw residual
    kernel: str = DEFAULT_KERNEL
    obs_cauchy: float | None = DEFAULT_CAUCHY
    loop_cauchy: float | None = DEFAULT_CAUCHY
    #: L-BFGS iterations per block solve (alternating-lbfgs) and for the joint L-BFGS baseline
    lbfgs_block_iterations: int = 200
    lbfgs_joint_iterations: int = 2000

    def __post_init__(self):
        if self.couple_sigma_source not in ("train", "heldout"):
            raise JlawError(f"couple_sigma_source must be 'train' or 'heldout', got {self.couple_sigma_source!r}")
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown:
            raise JlawError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")

    def key(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True, default=list).encode()).hexdigest()[:10]


# ---------------------------------------------------------------- models


@dataclass
class WildModels:
    encoder: nn.Module
    predictor: nn.Module  # P(z, a), float64
    decoder: nn.Module  # h(x) on (B, 4, 4), float64
    stats: dict = field(default_factory=dict)
    path: str | None = None


def scene_frames(scene, size: int) -> np.ndarray:
    """(N, size, size, 3) uint8 frames of a loaded scene (resized with PIL when needed)."""
    first = scene.sequence.rgb(0)
    frames = np.stack([scene.sequence.rgb(i) for i in range(len(scene))])
    if first.shape[0] != size or first.shape[1] != size:
        from PIL import Image

        frames = np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in frames])
    return frames


def odometry_actions(odometry: np.ndarray) -> np.ndarray:
    """(N-1, 6) twists [omega, v] of the measured relative poses."""
    return np.stack([se3_log(o) for o in np.asarray(odometry, float)])


def _scene_identity(root: Path) -> dict:
    idx = json.loads((root / "index.json").read_text())
    return {
        "root": str(root.resolve()),
        "seed": idx.get("seed"),
        "frames": idx.get("frames"),
        "size": idx.get("size"),
        "scenes": idx.get("scenes"),
        "layout": idx.get("layout", "per-room"),
    }


def model_key(root: Path, cfg: ModelConfig) -> str:
    blob = json.dumps({"scenes": _scene_identity(root), "model": asdict(cfg)}, sort_keys=True, default=list)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _rms_residuals(predictor, decoder, data: list[SceneData]) -> dict:
    """Per-dimension RMS of P(z_t, a_t) - z_t+1 and of h(x_t) - z_t, and of z_i - z_j at revisits."""

    pr, dr, lr, idr = [], [], [], []
    with torch.no_grad():
        for d in data:
            z = torch.as_tensor(d.targets)
            a = torch.as_tensor(d.actions)
            pr.append((predictor(z[:-1], a) - z[1:]).numpy())
            idr.append((z[:-1] - z[1:]).numpy())
            dr.append((decoder(torch.as_tensor(d.poses)) - z).numpy())
            pairs = find_pose_revisits(d.poses)
            if pairs:
                i, j = np.array(pairs).T
                lr.append(d.targets[i] - d.targets[j])
    rms = lambda xs: float(np.sqrt(np.mean(np.concatenate(xs) ** 2))) if xs else None  # noqa: E731
    return {
        "pred_rms": rms(pr),
        "identity_rms": rms(idr),
        "decoder_rms": rms(dr),
        "loop_rms": rms(lr),
        "target_std": float(np.concatenate([d.targets for d in data]).std(axis=0).mean()),
    }


def train_models(train_scenes, cfg: ModelConfig, say: Say | None = None) -> tuple[WildModels, list[np.ndarray]]:
    """Phase 1 (JEPA on train frames, odometry-twist actions) and Phase 2 (h(x) on train GT poses)."""

    t0 = time.perf_counter()
    frames = [scene_frames(s, cfg.size) for s in train_scenes]
    acts = [np.concatenate([odometry_actions(s.odometry), np.zeros((1, 6))]).astype(np.float32) for s in train_scenes]
    model = build_world_model(
        6,
        encoder={
            "kind": "cnn",
            "image_size": cfg.size,
            "latent_dim": cfg.latent_dim,
            "channels": list(cfg.channels),
            "projector_hidden": cfg.projector_hidden,
        },
        predictor={"kind": "mlp", "hidden": cfg.predictor_hidden},
        seed=cfg.seed,
    )
    res = train_jepa(
        model,
        np.concatenate(frames),
        np.concatenate(acts),
        np.array([len(f) for f in frames]),
        steps=cfg.jepa_steps,
        batch_size=cfg.batch_size,
        num_projections=cfg.num_projections,
        num_threads=1,
        device="cpu",
        progress=False,
        val_fraction=0.0,
        seed=cfg.seed,
        eval_every=max(cfg.jepa_steps, 1),
        warmup_steps=min(50, cfg.jepa_steps // 4),
    )
    t1 = time.perf_counter()
    if say:
        say(f"JEPA: {cfg.jepa_steps} steps on {sum(len(f) for f in frames)} train frames in {t1 - t0:.0f} s")
    enc = model.encoder.eval()
    targets = [encode(enc, f) for f in frames]
    poses = np.concatenate([s.poses for s in train_scenes])
    dec = train_decoder(
        None,
        pose_features(torch.as_tensor(poses)).numpy(),
        targets=np.concatenate(targets),
        steps=cfg.decoder_steps,
        hidden=cfg.decoder_hidden,
        device="cpu",
        progress=False,
        seed=cfg.seed,
        val_fraction=0.0,
    )
    if say:
        say(
            f"decoder h(x): train MSE {dec.final['train_mse']:.4f} (target variance {dec.final['target_var']:.4f}) "
            f"in {time.perf_counter() - t1:.0f} s"
        )
    stats = {
        "jepa_seconds": t1 - t0,
        "decoder_seconds": time.perf_counter() - t1,
        "decoder_train_mse": dec.final["train_mse"],
        "jepa_final": {k: float(v) for k, v in res.final.items()},
    }
    return WildModels(enc, model.predictor, dec.model, stats), targets


def _finish(models: WildModels) -> WildModels:
    """float64 predictor and wrapped decoder for the graph (exact Jacobians)."""
    models.predictor = models.predictor.double().eval()
    models.decoder = PoseFeatureDecoder(models.decoder.double().eval()).eval()
    return models


def get_models(root, cfg: ModelConfig, cache_dir, say: Say | None = None, retrain: bool = False) -> WildModels:
    """The trained models for the scene set at ``root``: loaded from the cache, or trained and cached."""

    torch.set_num_threads(1)
    root = Path(root)
    cache = Path(cache_dir)
    path = cache / f"model-{model_key(root, cfg)}"
    if path.is_dir() and not retrain:
        ck = load_checkpoint(path)
        if say:
            say(f"models: cached checkpoint {path}")
        m = WildModels(ck["encoder"], ck["predictor"], ck["decoder"], dict(ck.meta.get("stats", {})), str(path))
        return _finish(m)
    train = load_scenes(root, "train", depth=False)
    if not train:
        raise JlawError(f"{root}: no train scenes")
    models, targets = train_models(train, cfg, say)
    _finish(models)
    data = [
        SceneData(s.meta.get("index", k), s.poses, s.odometry, odometry_actions(s.odometry), t)
        for k, (s, t) in enumerate(zip(train, targets))
    ]
    models.stats.update(_rms_residuals(models.predictor, models.decoder, data))
    cache.mkdir(parents=True, exist_ok=True)
    save_checkpoint(
        path,
        {"encoder": models.encoder, "predictor": models.predictor, "decoder": models.decoder.mlp},
        meta={
            "stats": models.stats,
            "config": json.loads(json.dumps(asdict(cfg), default=list)),
            "scenes": _scene_identity(root),
            "action": "odometry twist se3_log(odometry[t]) = [omega, v]",
        },
    )
    models.path = str(path)
    if say:
        say(f"models: trained and cached at {path}")
    return models


# ---------------------------------------------------------------- scenes


@dataclass
class SceneData:
    name: object
    poses: np.ndarray  # (N, 4, 4) ground truth
    odometry: np.ndarray  # (N-1, 4, 4) measured
    actions: np.ndarray  # (N-1, 6)
    targets: np.ndarray  # (N, D) frozen encoder embeddings


def prepare_scenes(
    root, models: WildModels, split: str = "test", limit: int | None = None, size: int = 64
) -> list[SceneData]:

    scenes = load_scenes(root, split, depth=False)[:limit]
    out = []
    for k, s in enumerate(scenes):
        z = encode(models.encoder, scene_frames(s, size))
        out.append(
            SceneData(f"scene_{int(s.meta.get('index', k)):02d}", s.poses, s.odometry, odometry_actions(s.odometry), z)
        )
    return out


def observation_mask(H: int, stride: int, outage: float) -> np.ndarray:
    obs = np.zeros(H, bool)
    cut = H - int(round(outage * H))
    obs[: cut : max(1, int(stride))] = True
    obs[0] = True
    return obs


# ---------------------------------------------------------------- one window


@dataclass
class WindowProblem:
    """Everything the methods share on one window: data, mask, revisits, weights and the coupled graph."""

    models: WildModels
    ev: EvalConfig
    P: np.ndarray  # (H, 4, 4) ground truth
    O: np.ndarray  # (H-1, 4, 4) measured odometry
    A: np.ndarray  # (H-1, 6) actions
    Zs: np.ndarray  # (H, D) encoder targets
    observed: np.ndarray
    pairs: list
    pose_loops: list
    weights: TermWeights
    coupled: object = None  # the coupled BuiltGraph, made on first use
    scene_h: tuple | None = None  # (decoder fitted on the window's observed frames, its RMS, seconds)

    @property
    def common(self) -> dict:
        return dict(
            steps=len(self.P),
            targets=self.Zs,
            observed=self.observed,
            weights=self.weights,
            predictor=self.models.predictor,
            actions=self.A,
        )

    def coupled_graph(self, decoder=None, weights=None) -> BuiltGraph:
        if decoder is None and self.coupled is not None:
            return self.coupled
        g = build_graph(
            decoder=decoder or self.models.decoder,
            latent_loops=self.pairs,
            odometry=self.O,
            prior_pose=self.P[0],
            pose_loops=self.pose_loops,
            **{**self.common, "weights": weights or self.weights},
        )
        if decoder is None:
            self.coupled = g
        return g

    def fitted_scene_h(self) -> tuple:
        if self.scene_h is None:
            t0 = time.perf_counter()
            obs = self.observed
            dec, rms = fit_scene_decoder(
                self.models.decoder, self.P[obs], self.Zs[obs], self.ev.scene_h_steps, self.ev.seed
            )
            self.scene_h = (dec, rms, time.perf_counter() - t0)
        return self.scene_h


#: method name -> fn(problem) -> (Z, X, seconds, report or None, extra metrics); evaluated in this order
Method = Callable[[WindowProblem], tuple]


def _open_loop(p: WindowProblem):
    t0 = time.perf_counter()
    return open_loop(p.models.predictor, p.Zs[0], p.A), None, time.perf_counter() - t0, None, {}


def _latent_fg(p: WindowProblem, loops: bool):
    if loops and not p.pairs:
        return None  # the same graph as latent-fg
    g = build_graph(latent_loops=p.pairs if loops else (), **p.common)
    est, rep = optimize(g.graph, g.initial)
    return stack_vectors(est, g.latent_keys()), None, rep.seconds, rep, {}


def _odometry(p: WindowProblem):
    g = p.coupled_graph()
    Xo = stack_poses(g.initial, g.pose_keys())
    with torch.no_grad():
        Zo = p.models.decoder(torch.as_tensor(Xo)).numpy()
    return Zo, Xo, 0.0, None, {}


def _solved(g, est, rep, extra_seconds=0.0, report=True, extra=None):
    return (
        stack_vectors(est, g.latent_keys()),
        stack_poses(est, g.pose_keys()),
        rep.seconds + extra_seconds,
        rep if report else None,
        extra or {},
    )


def _pose_only(p: WindowProblem):
    g = p.coupled_graph()
    return _solved(g, *pose_only(g.graph, g.initial), report=False)


def _joint(p: WindowProblem, solver: str = "lm"):
    g = p.coupled_graph()
    if solver == "lbfgs":
        return _solved(g, *joint(g.graph, g.initial, solver="lbfgs", max_iterations=p.ev.lbfgs_joint_iterations))
    return _solved(g, *joint(g.graph, g.initial))


def _alternating(p: WindowProblem, irls: bool, block_solver: str = "lm"):
    g = p.coupled_graph()
    est, rep = alternating(
        g.graph,
        g.initial,
        rounds=p.ev.rounds,
        irls=irls,
        block_solver=block_solver,
        lbfgs_params={"max_iterations": p.ev.lbfgs_block_iterations},
    )
    return _solved(g, est, rep)


def _scene_h_graph(p: WindowProblem):
    dec, rms, fit_s = p.fitted_scene_h()
    w_h = p.weights.replace(couple_sigma=max(rms, 0.02))
    return p.coupled_graph(decoder=dec, weights=w_h), rms, fit_s


def _pose_only_scene_h(p: WindowProblem):
    g, _, fit_s = _scene_h_graph(p)
    return _solved(g, *pose_only(g.graph, g.initial), extra_seconds=fit_s, report=False)


def _alternating_scene_h(p: WindowProblem):
    g, rms, fit_s = _scene_h_graph(p)
    return _solved(
        g,
        *alternating(g.graph, g.initial, rounds=p.ev.rounds),
        extra_seconds=fit_s,
        extra={"scene_h_rms": rms, "oracle": True},
    )


METHOD_FUNCTIONS: dict[str, Method] = {
    "open-loop": _open_loop,
    "latent-fg": lambda p: _latent_fg(p, False),
    "latent-fg+loops": lambda p: _latent_fg(p, True),
    "odometry": _odometry,
    "pose-only": _pose_only,
    "joint": _joint,
    "joint-lbfgs": lambda p: _joint(p, "lbfgs"),
    "alternating": lambda p: _alternating(p, False),
    "alternating+irls": lambda p: _alternating(p, True),
    "alternating-lbfgs": lambda p: _alternating(p, False, "lbfgs"),
    "alternating+irls-lbfgs": lambda p: _alternating(p, True, "lbfgs"),
    "pose-only/scene-h-oracle": _pose_only_scene_h,
    "alternating/scene-h-oracle": _alternating_scene_h,
}
assert tuple(METHOD_FUNCTIONS) == METHODS


def _metrics(P, Zs, hidden, Z=None, X=None, seconds=0.0, report=None) -> dict:
    r = {"seconds": float(seconds)}
    if Z is not None:
        r["latent_rmse"] = latent_rmse(Z, Zs, hidden)
        r["latent_rmse_all"] = latent_rmse(Z, Zs)
        r["endpoint_error"] = endpoint_error(Z, Zs)
    if X is not None:
        r["ate"] = ate_rmse(X, P)
        r["pose_rmse"] = translation_rmse(X, P)
        e = rpe(X, P, 1)
        r["rpe_trans"], r["rpe_rot_deg"] = e["trans_rmse"], e["rot_rmse_deg"]
    if report is not None:
        r["initial_error"], r["final_error"] = float(report.initial_error), float(report.final_error)
        r["converged"], r["iterations"] = bool(report.converged), int(report.iterations)
        if report.history:
            r["history"] = [float(h) for h in report.history]
    return r


def evaluate_window(models: WildModels, d: SceneData, H: int, ev: EvalConfig) -> dict:
    """The methods of ``ev`` on frames [0, H) of one scene; returns {method: {metric: value}} plus 'info'."""
    torch.set_num_threads(1)
    if H > len(d.poses):
        raise JlawError(f"{d.name}: window of {H} frames but the scene has {len(d.poses)}")
    P, O, A, Zs = d.poses[:H], d.odometry[: H - 1], d.actions[: H - 1], d.targets[:H]
    obs = observation_mask(H, ev.obs_stride, ev.outage)
    hidden = ~obs
    rng = np.random.default_rng(np.random.SeedSequence([ev.seed, H, zlib.crc32(str(d.name).encode())]))
    pairs = find_pose_revisits(P)[:: max(1, ev.loop_stride)].pairs()
    pose_loops = [(i, j, relative(P[i], P[j]) @ se3_exp(rng.normal(0, ev.loop_noise))) for i, j in pairs]
    st = models.stats
    w = TermWeights(
        obs_sigma=ev.obs_sigma,
        obs_cauchy=ev.obs_cauchy,
        pred_sigma=st["pred_rms"],
        couple_sigma=st["heldout_decoder_rms"] if ev.couple_sigma_source == "heldout" else st["decoder_rms"],
        loop_sigma=st.get("loop_rms") or 0.5,
        loop_cauchy=ev.loop_cauchy,
        mot_sigmas=tuple(ev.mot_sigmas),
        loop_x_sigmas=tuple(ev.loop_noise),
        kernel=ev.kernel,
    )
    problem = WindowProblem(models, ev, P, O, A, Zs, obs, pairs, pose_loops, w)
    out: dict = {}
    for name, fn in METHOD_FUNCTIONS.items():
        if name not in ev.methods:
            continue
        res = fn(problem)
        if res is None:  # latent-fg+loops without revisits: the same as latent-fg
            if "latent-fg" in out:
                out[name] = dict(out["latent-fg"])
            continue
        Z, X, seconds, report, extra = res
        out[name] = {**_metrics(P, Zs, hidden, Z, X, seconds, report), **extra}
    out["info"] = {"H": H, "observed": int(obs.sum()), "hidden": int(hidden.sum()), "loops": len(pairs)}
    return out


def heldout_decoder_rms(root, models: WildModels, cfg: ModelConfig, cache_dir, say: Say | None = None) -> float:
    """RMS of h on a train scene when h is fitted on the other train scenes (leave one scene out), cached."""

    cache = Path(cache_dir)
    f = cache / f"heldout-decoder-rms-{model_key(Path(root), cfg)}.json"
    if f.is_file():
        return float(json.loads(f.read_text())["rms"])
    data = prepare_scenes(root, models, "train", None, cfg.size)
    if len(data) < 2:
        raise JlawError("a held-out decoder sigma needs at least 2 train scenes")
    res = []
    for k in range(len(data)):
        rest = [d for i, d in enumerate(data) if i != k]
        feats = pose_features(torch.as_tensor(np.concatenate([d.poses for d in rest]))).numpy()
        dec = train_decoder(
            None,
            feats,
            targets=np.concatenate([d.targets for d in rest]),
            steps=cfg.decoder_steps,
            hidden=cfg.decoder_hidden,
            device="cpu",
            progress=False,
            seed=cfg.seed,
            val_fraction=0.0,
        )
        with torch.no_grad():
            pred = dec.model(pose_features(torch.as_tensor(data[k].poses)).float()).double().numpy()
        res.append(pred - data[k].targets)
    rms = float(np.sqrt(np.mean(np.concatenate(res) ** 2)))

    cache.mkdir(parents=True, exist_ok=True)
    write_json_atomic(f, {"rms": rms, "train_rms": models.stats.get("decoder_rms")})
    if say:
        say(f"h(x) held out (leave one train scene out): RMS {rms:.4f} per dimension")
    return rms


def fit_scene_decoder(
    decoder: nn.Module, poses: np.ndarray, targets: np.ndarray, steps: int, seed: int = 0
) -> tuple[nn.Module, float]:
    """A copy of h(x) fine-tuned (Adam, full batch) on (pose, embedding) pairs; returns (decoder, RMS residual)."""

    torch.manual_seed(seed)
    dec = copy.deepcopy(decoder).train()
    T, Z = torch.as_tensor(poses, dtype=torch.float64), torch.as_tensor(targets, dtype=torch.float64)
    opt = torch.optim.Adam(dec.parameters(), lr=1e-3)
    for _ in range(int(steps)):
        loss = torch.mean((dec(T) - Z) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    dec.eval()
    with torch.no_grad():
        rms = float(torch.sqrt(torch.mean((dec(T) - Z) ** 2)))
    return dec, rms


# ---------------------------------------------------------------- sweep with a results cache


def resolve_scene_root(quick: bool, cache_dir, scene_dir=None, say: Say | None = None) -> Path:
    """``scene_dir`` if given (a set made by ``jlaw scenes generate``), else a set generated (once) under
    ``cache_dir``."""
    if scene_dir is not None:
        root = Path(scene_dir)
        if not (root / "index.json").is_file():
            raise JlawError(f"scene directory {root}: no index.json (generate with 'jlaw scenes generate')")
        return root

    cache = Path(cache_dir)
    root = cache / "shared-room-8x600-64px"
    if quick and not (root / "index.json").is_file():
        root, frames = cache / "shared-room-8x160-64px", 160  # enough for the quick horizons (H <= 96)
    else:
        frames = 600
    if not (root / "index.json").is_file():
        cache.mkdir(parents=True, exist_ok=True)
        if say:
            say(
                f"generating 8 sequences of one room x {frames} frames at 64 px into {root} "
                "(give --scenes DIR to use another set)"
            )
        generate_scenes(root, frames=frames, size=64, scenes=8, depth=False, progress=False, say=say)
    return root


def sweep(
    horizons,
    *,
    cache_dir,
    quick: bool = False,
    seed: int = 0,
    say: Say | None = None,
    scenes: int | None = None,
    model_cfg: ModelConfig | None = None,
    eval_cfg: EvalConfig | None = None,
    root=None,
) -> dict:
    """Evaluate every method at every horizon on the test scenes; per-window results are cached on disk."""
    mc = model_cfg or ModelConfig(seed=seed)
    ev = eval_cfg or EvalConfig(seed=seed)
    cache = Path(cache_dir)
    root = Path(root) if root is not None else resolve_scene_root(quick, cache, say=say)
    t0 = time.perf_counter()
    models = get_models(root, mc, cache, say)
    n = scenes if scenes is not None else (2 if quick else None)
    data = prepare_scenes(root, models, "test", n, mc.size)
    key = model_key(root, mc)
    if ev.couple_sigma_source == "heldout":
        models.stats["heldout_decoder_rms"] = heldout_decoder_rms(root, models, mc, cache, say)
    ev_key = ev.key()
    rows = []
    for d in data:
        for H in horizons:
            if H > len(d.poses):
                continue
            f = cache / "windows" / f"{key}-{ev_key}-{d.name}-H{H}.json"
            if f.is_file():
                res = json.loads(f.read_text())
            else:
                t1 = time.perf_counter()
                res = evaluate_window(models, d, H, ev)

                f.parent.mkdir(parents=True, exist_ok=True)
                write_json_atomic(f, res)
                if say:
                    say(
                        f"{d.name} H={H}: "
                        + ", ".join(
                            f"{m} {res[m]['latent_rmse']:.3f}" for m in res if m != "info" and "latent_rmse" in res[m]
                        )
                        + f" ({time.perf_counter() - t1:.1f} s)"
                    )
            info = res.pop("info")
            for m, r in res.items():
                rows.append({"scene": d.name, "H": H, "method": m, **info, **r})
    config = {
        "quick": quick,
        "seed": seed,
        "scene_root": str(root),
        "test_scenes": [d.name for d in data],
        "horizons": list(horizons),
        "model": asdict(mc),
        "eval": asdict(ev),
        "model_path": models.path,
        "model_stats": models.stats,
        "seconds": time.perf_counter() - t0,
        "action": "measured odometry twist se3_log(odometry[t]) = [omega, v]",
    }
    return {"rows": rows, "config": json.loads(json.dumps(config, default=list))}


def summarize(rows: list[dict], metrics, methods=None, by=("H", "method")) -> list[dict]:
    """Mean and std over scenes for each (H, method)."""
    out = []
    keys = []
    for r in rows:
        k = tuple(r[b] for b in by)
        if k not in keys and (methods is None or r["method"] in methods):
            keys.append(k)
    for k in keys:
        sel = [r for r in rows if tuple(r[b] for b in by) == k]
        s = dict(zip(by, k))
        for m in metrics:
            v = np.array([r[m] for r in sel if m in r], float)
            if len(v):
                s[m] = float(v.mean())
                s[m + "_std"] = float(v.std())
        s["scenes"] = len(sel)
        out.append(s)
    return out
