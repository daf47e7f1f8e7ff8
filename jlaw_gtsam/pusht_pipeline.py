"""PushT: recording -> frozen encoder targets -> windows -> latent factor graphs -> solve -> metrics.

Shared by `jlaw train pusht`, the experiments ``pusht-table1`` / ``pusht-table3``,
`jlaw demo` and `jlaw smooth`.

Conventions
-----------
- A window holds ``H`` frames ``frameskip`` raw steps apart (the checkpoint's
  frameskip, 5 for the shipped one); its action ``a_t`` is the ``frameskip`` raw
  actions from frame t to frame t + 1 concatenated (the predictor's input).
- Targets are the frozen encoder's embeddings ``E(o_t)`` of every raw row,
  computed once per recording (`encode_recording`).
- Term weights are sigmas. The observation and transition sigmas are scalars
  (isotropic); a loop of paper weight ``w`` uses ``sigma = weight_to_sigma(w,
  obs_sigma)``, i.e. weight 1 is as strong as one observation.
- Everything a worker needs to solve a window is plain data (`WindowJob`): the
  graph is built inside the worker from the arrays and the checkpoint path
  (``gtsam.CustomFactor`` cannot be pickled).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from jlaw_gtsam.errors import JlawError

ASSETS = Path(__file__).resolve().parent / "assets"
DEFAULT_CHECKPOINT = ASSETS / "pusht_ckpt"
SAMPLE_RECORDING = ASSETS / "pusht_sample.h5"


# --------------------------------------------------------------------------- training (jlaw train pusht)

def train_pusht(recording, out, *, steps: int = 1500, decoder_steps: int = 1500, batch_size: int = 64,
                frameskip: int = 5, image_size: int = 64, latent_dim: int = 64, seed: int = 0, split_seed: int = 0,
                threads: int = 1, device: str = "auto", progress: bool = True,
                say: Callable[[str], None] | None = None) -> dict:
    """Phase 1 (JEPA + SIGReg) and Phase 2 (proprio decoder) on the train episodes; writes a checkpoint dir."""
    import torch

    from jlaw_gtsam.data.recording import Recording
    from jlaw_gtsam.data.windows import split_episodes
    from jlaw_gtsam.models.checkpoint import save_checkpoint
    from jlaw_gtsam.models.encoder import encode
    from jlaw_gtsam.models.train import (TrainConfig, _resize_uint8, build_world_model, evaluate_jepa,
                                         train_decoder, transition_network)

    say = say or (lambda m: None)
    torch.set_num_threads(int(threads))
    with Recording.open(recording, require=("pixels", "action", "proprio")) as rec:
        if rec.num_episodes < 3:
            raise JlawError(f"{recording}: need at least 3 episodes for the train/val/test split, "
                            f"got {rec.num_episodes}")
        split = split_episodes(rec, seed=split_seed)
        eps = np.concatenate([split.train, split.val])
        parts = [rec.episode(int(e), ["pixels", "action", "proprio"]) for e in eps]
        n_train = len(split.train)
    ep_len = np.array([len(p["action"]) for p in parts])
    pixels = np.concatenate([p["pixels"] for p in parts])
    actions = np.concatenate([p["action"] for p in parts]).astype(np.float32)
    proprio = np.concatenate([p["proprio"] for p in parts]).astype(np.float32)
    actions = np.where(np.isfinite(actions), actions, 0.0)  # a NaN final action is never used as an input
    pixels = _resize_uint8(pixels, image_size)
    tr_rows = int(ep_len[:n_train].sum())
    say(f"phase 1: {n_train} train episodes ({tr_rows} steps), frameskip {frameskip}, {steps} steps")
    model = build_world_model(action_dim=actions.shape[1], encoder={"image_size": image_size,
                                                                     "latent_dim": latent_dim},
                              frameskip=frameskip, seed=seed)
    cfg = TrainConfig(steps=steps, batch_size=batch_size, device=device, num_threads=threads, seed=seed,
                      progress=progress, val_fraction=0.0, eval_every=10 ** 9)
    t0 = time.perf_counter()
    res = train_jepa_on(model, pixels[:tr_rows], actions[:tr_rows], ep_len[:n_train], cfg)
    t1 = time.perf_counter()
    model = res.model.to("cpu").eval()
    val = evaluate_jepa(model, pixels[tr_rows:], actions[tr_rows:], ep_len[n_train:])
    say(f"phase 1 done in {t1 - t0:.0f} s: val pred MSE {val['pred_mse']:.4f}, identity {val['identity_mse']:.4f}")
    z = encode(model.encoder, pixels)
    dec = train_decoder(None, proprio[:tr_rows], targets=z[:tr_rows], steps=decoder_steps, device=device,
                        seed=seed, progress=progress).model.to("cpu").eval()
    with torch.no_grad():
        dval = float(((dec(torch.from_numpy(proprio[tr_rows:])).double().numpy() - z[tr_rows:]) ** 2).mean())
    t2 = time.perf_counter()
    say(f"phase 2 done in {t2 - t1:.0f} s: val MSE {dval:.4f} (latent variance {z.var(axis=0).mean():.4f})")
    info = {"recording": Path(recording).name, "train_episodes": split.train.tolist(),
            "val_episodes": split.val.tolist(), "test_episodes": split.test.tolist(), "split_seed": split_seed,
            "seed": seed, "steps": steps, "decoder_steps": decoder_steps, "batch_size": batch_size,
            "image_size": image_size, "latent_dim": latent_dim, "frameskip": frameskip,
            "phase1_seconds": t1 - t0, "phase2_seconds": t2 - t1, "val_pred_mse": val["pred_mse"],
            "val_identity_mse": val["identity_mse"], "val_transition_mse": val["transition_mse"],
            "decoder_val_mse": dval, "decoder_input": "proprio (agent xy, agent velocity)"}
    save_checkpoint(out, {"encoder": model.encoder, "predictor": model.predictor, "decoder": dec},
                    meta={"frameskip": frameskip, "train": info})
    return info


def train_jepa_on(model, pixels, actions, ep_len, cfg):
    from jlaw_gtsam.models.train import train_jepa

    return train_jepa(model, pixels, actions, ep_len, config=cfg)



# --------------------------------------------------------------------------- the frozen model

@dataclass
class PushTModel:
    """The frozen networks of a checkpoint: encoder E, transition P(z, a) and proprio decoder h(s)."""

    encoder: Any
    predictor: Any          # the P(z, a) module the graph calls (float64)
    decoder: Any | None     # h(proprio) (float64), None when the checkpoint has none
    frameskip: int
    image_size: int
    latent_dim: int
    action_dim: int         # the predictor's (frameskip x raw action dim)
    path: str


_MODELS: dict[str, PushTModel] = {}


def resolve_checkpoint(path=None) -> Path:
    p = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not p.is_dir():
        raise JlawError(f"no checkpoint directory {p}" + ("" if path is not None else
                                                            " (the shipped checkpoint is missing)"))
    return p


def load_model(path=None) -> PushTModel:
    """Load (once per process) a checkpoint written by `jlaw train pusht`; default the shipped one."""
    import torch

    from jlaw_gtsam.models.checkpoint import load_checkpoint
    from jlaw_gtsam.models.predictor import transition_network

    p = resolve_checkpoint(path)
    key = str(p.resolve())
    if key in _MODELS:
        return _MODELS[key]
    ck = load_checkpoint(p)
    if "encoder" not in ck.components or "predictor" not in ck.components:
        raise JlawError(f"checkpoint {p} needs an encoder and a predictor; it has {sorted(ck.components)}")
    fs = int(ck.meta.get("frameskip", ck.config.get("frameskip", 1)))
    pred = transition_network(ck.predictor).to(torch.float64).eval()
    dec = ck.components.get("decoder")
    if dec is not None:
        dec = dec.to(torch.float64).eval()
    enc = ck.encoder.eval()
    model = PushTModel(enc, pred, dec, fs, int(getattr(enc, "image_size", 64)), int(enc.latent_dim),
                       int(getattr(ck.predictor, "action_dim")), key)
    _MODELS[key] = model
    return model


def encode_pixels(model: PushTModel, pixels, batch_size: int = 256) -> np.ndarray:
    """E(o) for (N, H, W, 3) uint8 frames of any size (the encoder resizes to its input size)."""
    import torch

    from jlaw_gtsam.models.encoder import encode

    if len(pixels) == 0:
        raise JlawError("no frames to encode")
    with torch.no_grad():
        return encode(model.encoder, np.asarray(pixels), batch_size=batch_size)


# --------------------------------------------------------------------------- episodes and windows

@dataclass
class Episode:
    index: int
    targets: np.ndarray     # (T, D) E(o_t) for every raw row
    action: np.ndarray      # (T, A) raw actions
    proprio: np.ndarray | None
    state: np.ndarray | None


def load_episodes(recording, model: PushTModel, episodes=None, say=None) -> dict[int, Episode]:
    """Read and encode episodes of a recording (a path or an open ``Recording``)."""
    from jlaw_gtsam.data.recording import Recording

    own = not hasattr(recording, "episode")
    rec = Recording.open(recording, require=("pixels", "action")) if own else recording
    try:
        eps = range(rec.num_episodes) if episodes is None else [int(e) for e in episodes]
        out = {}
        for e in eps:
            if not 0 <= e < rec.num_episodes:
                raise JlawError(f"{rec.path}: episode {e} out of range (it has {rec.num_episodes})")
            cols = [c for c in ("pixels", "action", "proprio", "state") if c in rec.columns]
            d = rec.episode(e, cols)
            act = np.asarray(d["action"], float)
            if act.shape[1] * model.frameskip != model.action_dim:
                raise JlawError(f"{rec.path}: actions have {act.shape[1]} dimensions, but the checkpoint's "
                                f"predictor takes {model.action_dim} = frameskip {model.frameskip} x "
                                f"{model.action_dim // model.frameskip}")
            out[e] = Episode(e, encode_pixels(model, d["pixels"]), act,
                             None if "proprio" not in d else np.asarray(d["proprio"], float),
                             None if "state" not in d else np.asarray(d["state"], float))
            if say:
                say(f"encoded episode {e} ({len(act)} steps)")
        return out
    finally:
        if own:
            rec.close()


@dataclass
class Window:
    """H frames ``frameskip`` raw steps apart, as plain arrays (picklable)."""

    episode: int
    start: int              # raw step of frame 0 within the episode
    rows: np.ndarray        # (H,) raw steps within the episode
    targets: np.ndarray     # (H, D)
    actions: np.ndarray     # (H - 1, frameskip * A)
    proprio: np.ndarray | None = None
    state: np.ndarray | None = None
    revisits: list = field(default_factory=list)   # state-derived (i, j) frame pairs

    @property
    def length(self) -> int:
        return len(self.rows)


def window_starts(T: int, length: int, frameskip: int, stride: int) -> np.ndarray:
    span = (length - 1) * frameskip + 1
    return np.arange(0, T - span + 1, stride) if T >= span else np.zeros(0, np.int64)


def cut_window(ep: Episode, start: int, length: int, frameskip: int, revisit_gap_steps: int = 20) -> Window | None:
    rows = start + frameskip * np.arange(length)
    raw = ep.action[start:start + (length - 1) * frameskip]
    acts = raw.reshape(length - 1, frameskip * ep.action.shape[1])
    if not np.all(np.isfinite(acts)):
        return None
    w = Window(ep.index, int(start), rows, ep.targets[rows], acts,
               None if ep.proprio is None else ep.proprio[rows], None if ep.state is None else ep.state[rows])
    if w.state is not None:
        w.revisits = state_revisits(w.state, min_gap=max(1, int(np.ceil(revisit_gap_steps / frameskip))))
    return w


def state_revisits(state, min_gap: int) -> list[tuple[int, int]]:
    """Revisit pairs inside one window from its state rows (`find_revisits` tolerances)."""
    from jlaw_gtsam.data.pusht import find_revisits

    r = find_revisits(np.asarray(state, float), min_gap=min_gap, across=False)
    return [(int(i), int(j)) for i, j in r.rows]


def make_windows(episodes: dict[int, Episode], length: int, frameskip: int, stride: int,
                 which=None) -> list[Window]:
    out = []
    for e in (sorted(episodes) if which is None else which):
        ep = episodes[int(e)]
        for s in window_starts(len(ep.action), length, frameskip, stride):
            w = cut_window(ep, int(s), length, frameskip)
            if w is not None:
                out.append(w)
    return out


# --------------------------------------------------------------------------- solving one window

@dataclass
class Weights:
    """Sigmas of the PushT latent graph (isotropic)."""

    obs_sigma: float = 0.1
    pred_sigma: float = 0.1
    loop_weight: float = 20.0        # paper weight, sigma = obs_sigma / sqrt(w)
    loop_cauchy: float | None = 0.5
    lmk_sigma: float = 0.3
    lmk_prior_sigma: float = 0.3     # prior of a landmark at its map prototype
    couple_weight: float = 1.0       # sigma = obs_sigma / sqrt(w)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def solve_window(model: PushTModel, w: Window, observed, weights: Weights, *, loops=(), landmarks=(),
                 prototypes=None, coupling_proprio=None, coupling_steps=None, max_iterations: int = 30):
    """MAP latents (H, D) of one window: observations at ``observed`` + transitions [+ loops, landmarks, coupling].

    ``landmarks``: (t, k) associations; ``prototypes``: optional {k: m_k prior mean} (a map); a landmark
    without a prototype has no prior.
    ``coupling_proprio``: (H, S) measurements for ``ProprioCouplingFactor`` at ``coupling_steps``
    (default all steps).
    """
    from jlaw_gtsam.factors.latent import latent_prior
    from jlaw_gtsam.factors.learned import proprio_coupling_factors
    from jlaw_gtsam.factors.noise import gaussian, weight_to_sigma
    from jlaw_gtsam.graph import TermWeights, build_graph
    from jlaw_gtsam.keys import M, Z
    from jlaw_gtsam.solvers.lm import LMParams, optimize
    from jlaw_gtsam.values import stack_vectors

    H, D = w.targets.shape
    obs = np.asarray(observed, bool)
    tw = TermWeights(obs_sigma=weights.obs_sigma, obs_cauchy=None, pred_sigma=weights.pred_sigma,
                     loop_sigma=weight_to_sigma(weights.loop_weight, weights.obs_sigma),
                     loop_cauchy=weights.loop_cauchy, lmk_sigma=weights.lmk_sigma)
    targets = np.where(obs[:, None], w.targets, np.nan)
    built = build_graph(steps=H, predictor=model.predictor, targets=targets, observed=obs, actions=w.actions,
                        latent_loops=list(loops), landmarks=list(landmarks), weights=tw)
    g, v, terms = built.graph, built.initial, list(built.terms)
    for k in sorted({int(k) for _, k in landmarks}):
        if prototypes is None or k not in prototypes:
            continue  # a landmark of this window only: initialised at its members' mean, no prior
        g.add(latent_prior(M(k), prototypes[k], sigma=weights.lmk_prior_sigma))
        terms.append("prior")
        v.update(M(k), np.asarray(prototypes[k], float))
    if coupling_proprio is not None:
        if model.decoder is None:
            raise JlawError(f"checkpoint {model.path} has no decoder: coupling needs one")
        steps = np.arange(H) if coupling_steps is None else np.asarray(coupling_steps, int)
        noise = gaussian(D, weight_to_sigma(weights.couple_weight, weights.obs_sigma))
        for f in proprio_coupling_factors(model.decoder, [Z(int(t)) for t in steps],
                                          np.asarray(coupling_proprio, float)[steps], noise):
            g.add(f)
            terms.append("couple")
    est, rep = optimize(g, v, LMParams(max_iterations=max_iterations), terms=terms)
    return stack_vectors(est, built.latent_keys()), rep


def rollout(model: PushTModel, z0, actions) -> np.ndarray:
    from jlaw_gtsam.solvers.baselines import open_loop

    return open_loop(model.predictor, z0, actions)


def one_step(model: PushTModel, targets, actions) -> np.ndarray:
    """z_0 = E(o_0), z_{t+1} = P(E(o_t), a_t): prediction from observed inputs."""
    from jlaw_gtsam.factors.learned import predict_latents

    nxt, _ = predict_latents(model.predictor, np.asarray(targets[:-1], float), np.asarray(actions, float), False)
    return np.concatenate([np.asarray(targets[:1], float), nxt])


def decode_proprio(model: PushTModel, proprio) -> np.ndarray:
    from jlaw_gtsam.factors.learned import decode_measurements

    if model.decoder is None:
        raise JlawError(f"checkpoint {model.path} has no decoder")
    return decode_measurements(model.decoder, np.asarray(proprio, float), model.latent_dim)


def transition_residual_sigma(model: PushTModel, windows: list[Window]) -> float:
    """RMS per element of E(o_{t+1}) - P(E(o_t), a_t) over the given windows."""
    res = [one_step(model, w.targets, w.actions)[1:] - w.targets[1:] for w in windows]
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2)))


# --------------------------------------------------------------------------- experiment data

WINDOW_LENGTH = 16       # frames per window (80 raw steps at frameskip 5)
EVAL_EPISODES = 30       # full runs: episodes recorded for evaluation (split 40 / 20 / 40 %)
EVAL_SPLIT = (0.4, 0.2, 0.4)


def cache_dir() -> Path:
    return Path(os.environ.get("JLAW_CACHE", Path.home() / ".cache" / "jlaw_gtsam")).expanduser()


def eval_recording(quick: bool, seed: int, say=None) -> Path:
    """The recording the PushT experiments run on.

    quick: the shipped sample (6 episodes). Full: ``EVAL_EPISODES`` episodes recorded
    once by ``jlaw record pusht --episodes 30 --steps 300 --seed 5000+seed`` into the cache
    (``$JLAW_CACHE``, default ~/.cache/jlaw_gtsam), never episodes the checkpoint was trained on
    (it was trained on seed 0).
    """
    if quick:
        if not SAMPLE_RECORDING.is_file():
            raise JlawError(f"the shipped sample recording {SAMPLE_RECORDING} is missing")
        return SAMPLE_RECORDING
    path = cache_dir() / f"pusht_eval_{EVAL_EPISODES}x300_seed{5000 + seed}.h5"
    if not path.is_file():
        from jlaw_gtsam.data.pusht import record_pusht

        path.parent.mkdir(parents=True, exist_ok=True)
        if say:
            say(f"recording {EVAL_EPISODES} evaluation episodes into {path} (once)")
        record_pusht(path, episodes=EVAL_EPISODES, steps=300, seed=5000 + seed, progress=False)
    return path


@dataclass
class ExperimentData:
    model: PushTModel
    recording: str
    split: Any
    train: list[Window]
    val: list[Window]
    test: list[Window]
    config: dict


def prepare(quick: bool = False, seed: int = 0, *, recording=None, checkpoint=None, say=None,
            test_stride: int | None = None, max_test: int | None = -1, max_val: int | None = -1) -> ExperimentData:
    """Encode the evaluation recording and cut train / val / test windows (split by episode)."""
    from jlaw_gtsam.data.windows import split_episodes

    say = say or (lambda m: None)
    model = load_model(checkpoint)
    rec_path = Path(recording) if recording is not None else eval_recording(quick, seed, say)
    t0 = time.perf_counter()
    episodes = load_episodes(rec_path, model)
    for e in episodes.values():
        if e.state is None or e.proprio is None:
            raise JlawError(f"{rec_path}: the PushT experiments need the state and proprio columns")
    fr = (0.34, 0.33, 0.33) if len(episodes) < 10 else EVAL_SPLIT
    split = split_episodes(len(episodes), fr, seed=seed)
    H, k = WINDOW_LENGTH, model.frameskip
    stride = test_stride or (8 if quick else 2)
    test = make_windows(episodes, H, k, stride, split.test)
    max_test = (40 if quick else 1000) if max_test == -1 else max_test
    max_val = (8 if quick else 60) if max_val == -1 else max_val
    test = spread(test, max_test)  # evenly through the test episodes
    val = spread(make_windows(episodes, H, k, 4, split.val), max_val)
    train = make_windows(episodes, H, k, 4 if quick else 5, split.train)
    say(f"{rec_path.name}: {len(episodes)} episodes encoded in {time.perf_counter() - t0:.1f} s; windows of {H} "
        f"frames x frameskip {k}: train {len(train)}, val {len(val)}, test {len(test)} (stride {stride})")
    cfg = {"recording": rec_path.name, "checkpoint": Path(model.path).name, "window_length": H, "frameskip": k,
           "test_stride": stride, "split": {n: getattr(split, n).tolist() for n in ("train", "val", "test")},
           "windows": {"train": len(train), "val": len(val), "test": len(test)}, "quick": bool(quick),
           "seed": seed}
    return ExperimentData(model, str(rec_path), split, train, val, test, cfg)


def spread(items: list, n: int | None) -> list:
    """At most ``n`` items evenly spaced through ``items`` (all of them when n is None)."""
    if n is None or len(items) <= n:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round()]


def map_items(fn, items, workers=None, say=None, label="windows"):
    """``[fn(i) for i in items]`` through `jlaw_gtsam.parallel.map_windows` when available."""
    try:
        from jlaw_gtsam.parallel import map_windows
    except ImportError:  # pragma: no cover - parallel.py is optional
        return [fn(i) for i in items]
    n = int(os.environ.get("JLAW_WORKERS", "1")) if workers is None else workers
    return map_windows(fn, items, workers=n)


def bootstrap_ci(diff, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of paired differences and its percentile bootstrap interval (resampling windows)."""
    d = np.asarray(diff, float)
    d = d[np.isfinite(d)]
    if not len(d):
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (n_boot, len(d)))].mean(axis=1)
    a = (1 - level) / 2
    return float(d.mean()), float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def select_obs_sigma(model: PushTModel, val: list[Window], pred_sigma: float, hide_prob: float = 0.5,
                     factors=(0.1, 0.25, 0.5, 1.0, 2.0), seed: int = 0, say=None) -> tuple[float, list[dict]]:
    """obs sigma (a multiple of pred sigma) of least masked RMSE on validation windows."""
    from jlaw_gtsam.data.windows import random_mask
    from jlaw_gtsam.eval.metrics import latent_rmse

    masks = random_mask((len(val), WINDOW_LENGTH), hide_prob, seed=seed + 7)
    grid = []
    for f in factors:
        wts = Weights(obs_sigma=f * pred_sigma, pred_sigma=pred_sigma)
        errs = [latent_rmse(solve_window(model, w, m, wts)[0], w.targets, ~m) for w, m in zip(val, masks)
                if (~m).any()]
        grid.append({"obs_sigma": f * pred_sigma, "val_masked_rmse": float(np.mean(errs))})
        if say:
            say(f"  val: obs sigma {f:g} x pred sigma -> masked RMSE {grid[-1]['val_masked_rmse']:.4f}")
    best = min(grid, key=lambda r: r["val_masked_rmse"])
    return best["obs_sigma"], grid


def loop_components(pairs) -> list[tuple[int, int]]:
    """Landmark associations (t, k) from loop pairs: each connected component of the pairs is one landmark."""
    parent: dict[int, int] = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in pairs:
        ri, rj = find(int(i)), find(int(j))
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    roots = sorted({find(t) for t in parent})
    ids = {r: k for k, r in enumerate(roots)}
    return sorted((t, ids[find(t)]) for t in parent)
