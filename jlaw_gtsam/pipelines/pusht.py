"""PushT: recording -> frozen encoder targets -> windows -> latent factor graphs -> solve -> metrics.

Shared by the experiments ``pusht-table1`` / ``pusht-table3``, `jlaw demo`
and `jlaw smooth`; training is in `jlaw_gtsam.pipelines.pusht_train`.

Conventions
-----------
- A window holds ``H`` frames ``frameskip`` raw steps apart (the checkpoint's
  frameskip, 5 for the shipped one); its action ``a_t`` is the ``frameskip`` raw
  actions from frame t to frame t + 1 concatenated (the predictor's input);
  see `jlaw_gtsam.data.windows`.
- Targets are the frozen encoder's embeddings ``E(o_t)`` of every raw row,
  computed once per episode (`load_episodes`).
- Term weights are a `TermWeights`; `pusht_weights` builds one from the paper's
  weights (a loop or coupling of weight ``w`` is as strong as ``w``
  observations: ``sigma = weight_to_sigma(w, obs_sigma)``).
- Everything a worker needs to solve a window is plain data: the graph is
  built inside the worker from the arrays and the checkpoint path
  (``gtsam.CustomFactor`` cannot be pickled).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import Z
from jlaw_gtsam.core.values import stack_vectors
from jlaw_gtsam.data.actions import (
    RELATIVE,
    UNKNOWN,
    ActionConvention,
    agent_xy,
    contradiction,
    convert_actions,
    expand_stats,
    fit_action_stats,
    model_convention,
    parse_action_stats,
    recording_convention,
    stats_warnings,
)
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.data.revisits import find_state_revisits
from jlaw_gtsam.data.windows import Episode, Window, cut_window, random_mask, split_episodes, spread, window_starts
from jlaw_gtsam.eval.metrics import latent_rmse
from jlaw_gtsam.factors.build import TermWeights, build_graph
from jlaw_gtsam.factors.evaluation import decode_measurements, predict_latents
from jlaw_gtsam.factors.jacobians import fast_tangents
from jlaw_gtsam.factors.noise import gaussian
from jlaw_gtsam.factors.proprio import proprio_coupling_factors
from jlaw_gtsam.models.checkpoint import load_checkpoint
from jlaw_gtsam.models.encoder import encode
from jlaw_gtsam.models.lewm import is_lewm_checkpoint, load_lewm, read_lewm_config, resolve_lewm_weights
from jlaw_gtsam.models.predictor import model_action_stats, transition_network
from jlaw_gtsam.solvers.baselines import open_loop
from jlaw_gtsam.solvers.lm import LMParams, optimize
from jlaw_gtsam.solvers.report import SolveReport

ASSETS = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_CHECKPOINT = ASSETS / "pusht_ckpt"
SAMPLE_RECORDING = ASSETS / "pusht_sample.h5"
REVISIT_GAP_STEPS = 20  # raw steps between two frames of a revisit (find_state_revisits' min_gap)

Say = Callable[[str], None]


# --------------------------------------------------------------------------- the frozen model


@dataclass
class PushTModel:
    """The frozen networks of a checkpoint: encoder E, transition P(z, a) and proprio decoder h(s)."""

    encoder: Any
    predictor: Any  # the P(z, a) module the graph calls (float64)
    decoder: Any | None  # h(proprio) (float64), None when the checkpoint has none
    frameskip: int
    image_size: int
    latent_dim: int
    action_dim: int  # the predictor's (frameskip x raw action dim)
    path: str
    kind: str = "jlaw"  # "jlaw" (a `jlaw train` checkpoint) or "lewm" (a LeWM / stable-worldmodel checkpoint)
    action_mean: np.ndarray | None = None  # the predictor's action z-scoring (action_dim,)
    action_std: np.ndarray | None = None
    action_convention: ActionConvention | None = None


#: resolved checkpoint path -> (its files' stamp, the model); a checkpoint rewritten in place is loaded again
_MODELS: dict[str, tuple[tuple, PushTModel]] = {}


def resolve_checkpoint(path=None) -> Path:
    """A jlaw checkpoint directory, or the weights file of a LeWM / stable-worldmodel checkpoint (a ``.pt`` file
    or a folder with one, see `jlaw_gtsam.models.lewm.resolve_lewm_weights`); default the shipped one."""
    p = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if is_lewm_checkpoint(p):
        return resolve_lewm_weights(p)
    if p.is_file():
        raise JlawError(f"checkpoint {p} is a file: give a jlaw checkpoint directory, a LeWM folder or its .pt file")
    if not p.is_dir():
        raise JlawError(
            f"no checkpoint directory {p}" + ("" if path is not None else " (the shipped checkpoint is missing)")
        )
    return p


def _content_stamp(p: Path) -> tuple:
    """What changes when a checkpoint's files change: each file's name, inode, size and mtime."""
    files = [p] if p.is_file() else sorted(f for f in p.iterdir() if f.is_file())
    stats = [(f.name, f.stat()) for f in files]
    return tuple((name, st.st_ino, st.st_size, st.st_mtime_ns) for name, st in stats)


def load_model(path=None, action_stats=None) -> PushTModel:
    """Load (once per process, and again when its files change) a checkpoint: a `jlaw train pusht` directory
    (default the shipped one) or a LeWM.

    ``action_stats``: (mean, std) of the predictor's inputs replacing the checkpoint's (a LeWM keeps none).
    """
    p = resolve_checkpoint(path)
    key = str(p.resolve())
    if action_stats is not None:
        mean, std = (np.asarray(v, np.float64).reshape(-1) for v in action_stats)
        key += "|" + ",".join(f"{v:.17g}" for v in np.r_[mean, std])
    stamp = _content_stamp(p)
    cached = _MODELS.get(key)
    if cached is not None and cached[0] == stamp:
        return cached[1]
    if p.is_file():  # a LeWM
        wm = load_lewm(p, *(action_stats or (None, None)))
        cfg = read_lewm_config(p)
        enc, pred_mod, dec, frameskip = wm.encoder, wm.predictor, None, wm.frameskip
        kind, meta = "lewm", {k[5:]: v for k, v in cfg.items() if k in ("jlaw_action_convention", "jlaw_action_scale")}
    else:
        ck = load_checkpoint(p)
        if "encoder" not in ck.components or "predictor" not in ck.components:
            raise JlawError(f"checkpoint {p} needs an encoder and a predictor; it has {sorted(ck.components)}")
        if action_stats is not None:
            ck.predictor.set_action_stats(*action_stats)
        enc, pred_mod, dec, frameskip = ck.encoder, ck.predictor, ck.components.get("decoder"), ck.frameskip
        kind, meta = "jlaw", ck.meta
    # values in float64, Jacobians through float32 GEMMs (factors/jacobians.py: 1.7x on the shipped predictor)
    pred = fast_tangents(transition_network(pred_mod).to(torch.float64).eval())
    if dec is not None:
        dec = fast_tangents(dec.to(torch.float64).eval())
    enc = enc.eval()
    mean, std = model_action_stats(pred_mod)
    model = PushTModel(
        enc,
        pred,
        dec,
        frameskip,
        int(getattr(enc, "image_size", 64)),
        int(enc.latent_dim),
        int(pred_mod.action_dim),
        str(p.resolve()),
        kind,
        mean,
        std,
        model_convention(meta, mean, std),
    )
    _MODELS[key] = (stamp, model)
    return model


def encode_pixels(model: PushTModel, pixels, batch_size: int = 256) -> np.ndarray:
    """E(o) for (N, H, W, 3) uint8 frames of any size (the encoder resizes to its input size)."""
    if len(pixels) == 0:
        raise JlawError("no frames to encode")
    with torch.no_grad():
        return encode(model.encoder, np.asarray(pixels), batch_size=batch_size)


# --------------------------------------------------------------------------- actions against the model


def _warn(msg: str) -> None:
    import warnings

    warnings.warn(msg, UserWarning, stacklevel=3)


def recording_actions(rec, convert: ActionConvention | None = None) -> np.ndarray:
    """Every row's action of an open recording, converted to ``convert`` (as ``load_episodes`` does) if given."""
    if convert is None:
        return np.asarray(rec.column("action"), float)
    xy = "state" if "state" in rec.columns else "proprio"
    parts = []
    for e in range(rec.num_episodes):
        d = rec.episode(e, ["action", xy])
        parts.append(convert_actions(d["action"], agent_xy(d, f"{rec.path} episode {e}"), convert, convert.scale))
    return np.concatenate(parts)


def prepare_actions(
    rec, model: PushTModel, action_stats=None, convert: bool = False, say: Say | None = None, warn: Say | None = None
) -> tuple[PushTModel, ActionConvention | None, tuple[np.ndarray, np.ndarray] | None]:
    """Match a recording's actions to a model: conventions, conversion and action statistics.

    Warns (``warn``, default ``warnings.warn``) when the recording's convention differs from the model's and
    ``convert`` is off, when the recording's attribute contradicts its values, and when its actions lie far
    outside the model's statistics (`jlaw_gtsam.data.actions.stats_warnings`). ``convert``: convert the actions
    exactly to the model's convention (both must be known; needs a state or proprio column).
    ``action_stats``: ``"auto"`` (LeWM's normaliser on this recording), a JSON file or ``M1,M2:S1,S2`` (see
    `jlaw_gtsam.data.actions.parse_action_stats`); a LeWM without statistics of its own defaults to auto.
    Returns the model to use (with the statistics), the conversion target (or None) and the statistics set.
    """
    say, warn = say or (lambda m: None), warn or _warn
    name = Path(rec.path).name
    ckpt = Path(model.path).name
    rconv = recording_convention(rec)
    mconv = model.action_convention or ActionConvention(UNKNOWN, None, "no convention recorded")
    odd = contradiction(rec, rconv)
    if odd:
        warn(odd)
    target = None
    if convert:
        if UNKNOWN in (rconv.name, mconv.name):
            raise JlawError(
                f"--convert-actions: {name} has {rconv.describe()} and {ckpt} {mconv.describe()}; both must be known"
            )
        if rconv.name == mconv.name:
            say(f"--convert-actions: {name} and {ckpt} both use {rconv.name} actions; nothing to convert")
        else:
            if "state" not in rec.columns and "proprio" not in rec.columns:
                raise JlawError(f"--convert-actions: {name} has no state or proprio column to take the agent xy from")
            scale = rconv.scale if rconv.name == RELATIVE else mconv.scale
            target = ActionConvention(mconv.name, scale, f"converted from {rconv.name}")
            say(
                f"converting the {rconv.name} actions of {name} to {mconv.name} (scale {scale:g}) "
                f"with each row's agent xy"
            )
    elif UNKNOWN not in (rconv.name, mconv.name) and rconv.name != mconv.name:
        warn(
            f"{name} has {rconv.describe()} but {ckpt} was trained on {mconv.describe()}; "
            f"pass --convert-actions to convert them exactly"
        )
    actions = recording_actions(rec, target)
    identity = model.action_mean is None or (np.all(model.action_mean == 0) and np.all(model.action_std == 1))
    if action_stats is None and model.kind == "lewm" and identity:
        action_stats = "auto"
        say(f"{ckpt} keeps no action statistics: z-scoring actions with {name}'s own (as LeWM's normaliser)")
    stats = None
    if action_stats is not None:
        parsed = parse_action_stats(action_stats)
        if isinstance(parsed, str):
            mean, std = fit_action_stats(actions, model.frameskip)
        else:
            mean, std = expand_stats(*parsed, model.frameskip, model.action_dim)
        if len(mean) != model.action_dim:
            raise JlawError(
                f"{name}: actions have {actions.shape[1]} dimensions, but the checkpoint's predictor takes "
                f"{model.action_dim} = frameskip {model.frameskip} x {model.action_dim // model.frameskip}"
            )
        stats = (mean, std)
        model = load_model(model.path, stats)
        say(
            f"action statistics: mean {np.round(mean[: actions.shape[1]], 4).tolist()}, "
            f"std {np.round(std[: actions.shape[1]], 4).tolist()} (per raw action, tiled x{model.frameskip})"
        )
    far = stats_warnings(actions, model.action_mean, model.action_std)
    if far:
        warn(f"{name}: {far}; check the action convention (--convert-actions) or give --action-stats")
    return model, target, stats


# --------------------------------------------------------------------------- episodes and windows


def load_episodes(
    recording, model: PushTModel, episodes=None, say: Say | None = None, convert: ActionConvention | None = None
) -> dict[int, Episode]:
    """Read and encode episodes of a recording (a path or an open ``Recording``).

    ``convert``: the convention to convert the recording's actions to (with ``convert.scale``), exactly, from
    each row's agent xy (`jlaw_gtsam.data.actions.convert_actions`); None keeps them as recorded.
    """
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
            if convert is not None:
                act = convert_actions(act, agent_xy(d, f"{rec.path} episode {e}"), convert, convert.scale)
            if act.shape[1] * model.frameskip != model.action_dim:
                raise JlawError(
                    f"{rec.path}: actions have {act.shape[1]} dimensions, but the checkpoint's "
                    f"predictor takes {model.action_dim} = frameskip {model.frameskip} x "
                    f"{model.action_dim // model.frameskip}"
                )
            out[e] = Episode(
                e,
                encode_pixels(model, d["pixels"]),
                act,
                None if "proprio" not in d else np.asarray(d["proprio"], float),
                None if "state" not in d else np.asarray(d["state"], float),
            )
            if say:
                say(f"encoded episode {e} ({len(act)} steps)")
        return out
    finally:
        if own:
            rec.close()


def state_revisits(state, min_gap: int) -> list[tuple[int, int]]:
    """Revisit pairs inside one window from its state rows (`find_state_revisits` tolerances)."""
    return find_state_revisits(np.asarray(state, float), min_gap=min_gap, across=False).pairs()


def pusht_window(ep: Episode, start: int, length: int, frameskip: int) -> Window | None:
    """A window with its state-derived revisits (frames at least ``REVISIT_GAP_STEPS`` raw steps apart)."""
    w = cut_window(ep, start, length, frameskip)
    if w is not None and w.state is not None:
        w.revisits = state_revisits(w.state, min_gap=max(1, int(np.ceil(REVISIT_GAP_STEPS / frameskip))))
    return w


def make_windows(episodes: dict[int, Episode], length: int, frameskip: int, stride: int, which=None) -> list[Window]:
    out = []
    for e in sorted(episodes) if which is None else which:
        ep = episodes[int(e)]
        for s in window_starts(len(ep.action), length, frameskip, stride):
            w = pusht_window(ep, int(s), length, frameskip)
            if w is not None:
                out.append(w)
    return out


# --------------------------------------------------------------------------- solving one window


def pusht_weights(obs_sigma: float, pred_sigma: float, **paper_weights) -> TermWeights:
    """The PushT latent graph's weights: Gaussian observations, loops and coupling by paper weight."""
    return TermWeights.from_weights(obs_sigma, pred_sigma, **paper_weights)


def solve_window(
    model: PushTModel,
    w: Window,
    observed,
    weights: TermWeights,
    *,
    loops=(),
    landmarks=(),
    prototypes=None,
    coupling_proprio=None,
    coupling_steps=None,
    max_iterations: int = 30,
) -> tuple[np.ndarray, SolveReport]:
    """MAP latents (H, D) of one window: observations at ``observed`` + transitions [+ loops, landmarks, coupling].

    ``landmarks``: (t, k) associations; ``prototypes``: optional {k: m_k prior mean} (a map); a landmark
    without a prototype has no prior. ``coupling_proprio``: (H, S) measurements for
    ``ProprioCouplingFactor`` at ``coupling_steps`` (default all steps), sigma ``weights.couple_sigma``.
    """
    H, D = w.targets.shape
    obs = np.asarray(observed, bool)
    targets = np.where(obs[:, None], w.targets, np.nan)
    used = {int(k) for _, k in landmarks}
    priors = None if prototypes is None else {k: v for k, v in prototypes.items() if k in used}
    built = build_graph(
        steps=H,
        predictor=model.predictor,
        targets=targets,
        observed=obs,
        actions=w.actions,
        latent_loops=list(loops),
        landmarks=list(landmarks),
        landmark_priors=priors,
        weights=weights,
    )
    g, v = built.graph, built.initial
    if coupling_proprio is not None:
        if model.decoder is None:
            raise JlawError(f"checkpoint {model.path} has no decoder: coupling needs one")
        steps = np.arange(H) if coupling_steps is None else np.asarray(coupling_steps, int)
        noise = gaussian(D, weights.couple_sigma)
        for f in proprio_coupling_factors(
            model.decoder, [Z(int(t)) for t in steps], np.asarray(coupling_proprio, float)[steps], noise
        ):
            g.add(f, "couple")
    est, rep = optimize(g, v, LMParams(max_iterations=max_iterations))
    return stack_vectors(est, built.latent_keys()), rep


def rollout(model: PushTModel, z0, actions) -> np.ndarray:
    return open_loop(model.predictor, z0, actions)


def one_step(model: PushTModel, targets, actions) -> np.ndarray:
    """z_0 = E(o_0), z_{t+1} = P(E(o_t), a_t): prediction from observed inputs."""
    nxt, _ = predict_latents(model.predictor, np.asarray(targets[:-1], float), np.asarray(actions, float), False)
    return np.concatenate([np.asarray(targets[:1], float), nxt])


def decode_proprio(model: PushTModel, proprio) -> np.ndarray:
    if model.decoder is None:
        raise JlawError(f"checkpoint {model.path} has no decoder")
    return decode_measurements(model.decoder, np.asarray(proprio, float), model.latent_dim)


def transition_residual_sigma(model: PushTModel, windows: list[Window]) -> float:
    """RMS per element of E(o_{t+1}) - P(E(o_t), a_t) over the given windows."""
    res = [one_step(model, w.targets, w.actions)[1:] - w.targets[1:] for w in windows]
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2)))


# --------------------------------------------------------------------------- experiment data

WINDOW_LENGTH = 16  # frames per window (80 raw steps at frameskip 5)
EVAL_EPISODES = 30  # full runs: episodes recorded for evaluation (split 40 / 20 / 40 %)
EVAL_SPLIT = (0.4, 0.2, 0.4)


def eval_recording(quick: bool, seed: int, cache_dir: Path, say: Say | None = None) -> Path:
    """The recording the PushT experiments run on.

    quick: the shipped sample (6 episodes). Full: ``EVAL_EPISODES`` episodes recorded
    once by ``jlaw record pusht --episodes 30 --steps 300 --seed 5000+seed`` into ``cache_dir``
    (the settings' cache), never episodes the checkpoint was trained on (it was trained on seed 0).
    """
    if quick:
        if not SAMPLE_RECORDING.is_file():
            raise JlawError(f"the shipped sample recording {SAMPLE_RECORDING} is missing")
        return SAMPLE_RECORDING
    path = Path(cache_dir) / f"pusht_eval_{EVAL_EPISODES}x300_seed{5000 + seed}.h5"
    if not path.is_file():
        from jlaw_gtsam.data.pusht import record_pusht  # gym-pusht: only when a recording must be made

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


def prepare(
    quick: bool = False,
    seed: int = 0,
    *,
    cache_dir: Path | None = None,
    recording=None,
    checkpoint=None,
    say: Say | None = None,
    test_stride: int | None = None,
    max_test: int | None = -1,
    max_val: int | None = -1,
) -> ExperimentData:
    """Encode the evaluation recording and cut train / val / test windows (split by episode)."""
    say = say or (lambda m: None)
    model = load_model(checkpoint)
    if recording is None and cache_dir is None and not quick:
        raise JlawError("the full PushT experiments need a cache directory for their recording (or recording=)")
    rec_path = Path(recording) if recording is not None else eval_recording(quick, seed, cache_dir, say)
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
    say(
        f"{rec_path.name}: {len(episodes)} episodes encoded in {time.perf_counter() - t0:.1f} s; windows of {H} "
        f"frames x frameskip {k}: train {len(train)}, val {len(val)}, test {len(test)} (stride {stride})"
    )
    cfg = {
        "recording": rec_path.name,
        "checkpoint": Path(model.path).name,
        "window_length": H,
        "frameskip": k,
        "test_stride": stride,
        "split": {n: getattr(split, n).tolist() for n in ("train", "val", "test")},
        "windows": {"train": len(train), "val": len(val), "test": len(test)},
        "quick": bool(quick),
        "seed": seed,
    }
    return ExperimentData(model, str(rec_path), split, train, val, test, cfg)


def select_obs_sigma(
    model: PushTModel,
    val: list[Window],
    pred_sigma: float,
    hide_prob: float = 0.5,
    factors=(0.1, 0.25, 0.5, 1.0, 2.0),
    seed: int = 0,
    say: Say | None = None,
    obs_cauchy: float | None = None,
    kernel: str | None = None,
) -> tuple[float, list[dict]]:
    """obs sigma (a multiple of pred sigma) of least masked RMSE on validation windows.

    The grid grows (x / 2.5 per step, `jlaw_gtsam.pipelines.selection.select`) while the best multiple sits
    at its edge; the returned table's rows say ``at_edge`` when it still does.
    """
    from jlaw_gtsam.pipelines.selection import Axis, select

    masks = random_mask((len(val), WINDOW_LENGTH), hide_prob, seed=seed + 7)
    extra = {"obs_cauchy": obs_cauchy} | ({} if kernel is None else {"kernel": kernel})

    def score(combos):
        out = []
        for c in combos:
            wts = pusht_weights(c["factor"] * pred_sigma, pred_sigma, **extra)
            errs = [
                latent_rmse(solve_window(model, w, m, wts)[0], w.targets, ~m) for w, m in zip(val, masks) if (~m).any()
            ]
            out.append(float(np.mean(errs)))
            if say:
                say(f"  val: obs sigma {c['factor']:g} x pred sigma -> masked RMSE {out[-1]:.4f}")
        return out

    sel = select([Axis("factor", sorted(factors), step=2.5, high=100.0)], score)
    grid = [
        {"obs_sigma": r["factor"] * pred_sigma, "val_masked_rmse": r["score"], "at_edge": bool(sel.at_edge)}
        for r in sel.table
    ]
    return sel.best["factor"] * pred_sigma, grid
