"""Batch smoothing of a PushT recording: every step's latent from windowed J-LAW latent graphs.

Each episode is cut into ``frameskip`` phase chains (raw steps phi, phi + k, phi + 2k, ...),
and each chain into windows of ``window`` frames (the last one moved back to end
with the chain; a step covered twice keeps the first window's estimate), so that
every raw step gets exactly one smoothed latent. Each window is solved by
Levenberg-Marquardt on observations (at the steps the mask keeps) + transitions
[+ state-derived revisit loops, landmarks of a place map built from the
recording's own states, proprio coupling at the hidden steps].

Output (HDF5, written to a temporary file and renamed): ``latent`` (N, D) float32,
``target`` (N, D) (the encoder's E(o_t)), ``observed`` (N,) bool, ``episode_idx``,
``step_idx``, ``ep_len``, ``ep_offset`` over the smoothed episodes, one row per step,
and a group ``windows`` of per-window arrays (episode, phase, start, length, latent
RMSE over all and over hidden steps, iterations, final error, seconds). The input
is opened read-only. While running, finished windows are kept in
``OUT.h5.partial/`` (one ``.npz`` per window plus ``options.json``); ``resume=True``
continues from them, and the sidecar is removed once the output is in place.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import atomic_path
from jlaw_gtsam.core.parallel import map_windows
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.data.windows import covering_windows, outage_mask, random_mask
from jlaw_gtsam.eval.metrics import latent_rmse
from jlaw_gtsam.pipelines.places import build_place_map, state_places
from jlaw_gtsam.pipelines.pusht import (
    load_episodes,
    load_model,
    one_step,
    prepare_actions,
    pusht_weights,
    pusht_window,
    resolve_checkpoint,
    solve_window,
)


@dataclass
class SmoothOptions:
    window: int = 16
    mask: str = "none"  # none | random:P | outage:N
    mask_seed: int = 0
    loops: str = "none"  # none | state
    landmarks: bool = False
    coupling: bool = False
    couple_weight: float = 3.0
    obs_sigma: float | None = None  # None: 0.5 x pred sigma
    pred_sigma: float | None = None  # None: RMS one-step residual on the recording's observed steps
    loop_weight: float = 20.0
    loop_cauchy: float = 0.5
    max_iterations: int = 30

    def validate(self) -> SmoothOptions:
        if int(self.window) < 2:
            raise JlawError(f"--window must be at least 2 frames, got {self.window}")
        parse_mask(self.mask, self.window, 0)
        if self.loops not in ("none", "state"):
            raise JlawError(f"--loops must be none or state, got {self.loops!r}")
        for name in ("couple_weight", "loop_weight", "loop_cauchy"):
            if not getattr(self, name) > 0:
                raise JlawError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        for name in ("obs_sigma", "pred_sigma"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise JlawError(f"--{name.replace('_', '-')} must be positive, got {v}")
        if self.max_iterations < 1:
            raise JlawError(f"--max-iterations must be at least 1, got {self.max_iterations}")
        return self


def parse_mask(spec: str, length: int, seed: int) -> np.ndarray:
    """Observed mask (length,) for a mask spec: ``none``, ``random:P`` (hide prob), ``outage:N`` (last N)."""
    spec = str(spec)
    if spec == "none":
        return np.ones(length, bool)
    kind, _, arg = spec.partition(":")
    try:
        if kind == "random":
            p = float(arg)
            if not 0 <= p <= 1:
                raise ValueError
            return random_mask(length, p, seed=seed)
        if kind == "outage":
            n = int(arg)
            if n < 0:
                raise ValueError
            return outage_mask(length, min(n, length - 1))
    except (ValueError, TypeError):
        pass
    raise JlawError(f"--mask must be none, random:P with P in [0, 1], or outage:N with N >= 0; got {spec!r}")


def _options_key(opts: SmoothOptions, extra: dict) -> str:
    blob = json.dumps({**opts.__dict__, **extra}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def smooth_job(item) -> dict:
    """Solve one window (in a worker) and store its result in the sidecar; returns its metrics."""
    t0 = time.perf_counter()
    model = load_model(item["checkpoint"], item.get("action_stats"))
    w, obs = item["window"], item["observed"]
    z, rep = solve_window(
        model,
        w,
        obs,
        pusht_weights(**item["weights"]),
        loops=item["loops"],
        landmarks=item["landmarks"],
        prototypes=item["prototypes"],
        coupling_proprio=w.proprio if item["coupling"] else None,
        coupling_steps=np.flatnonzero(~obs) if item["coupling"] else None,
        max_iterations=item["max_iterations"],
    )
    hid = ~obs
    res = {
        "latent": z.astype(np.float32),
        "rmse_all": latent_rmse(z, w.targets),
        "rmse_hidden": latent_rmse(z, w.targets, hid) if hid.any() else float("nan"),
        "iterations": rep.iterations,
        "error": rep.final_error,
        "seconds": time.perf_counter() - t0,
    }
    path = Path(item["sidecar"]) / f"w{item['index']:06d}.npz"
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **res)
    os.replace(tmp, path)
    return {k: v for k, v in res.items() if k != "latent"}


def smooth_recording(
    input_path,
    output_path,
    *,
    checkpoint=None,
    episodes=None,
    options: SmoothOptions | None = None,
    workers: int | None = 1,
    resume: bool = False,
    force: bool = False,
    progress=None,
    say=None,
    action_stats=None,
    convert_actions: bool = False,
    warn=None,
) -> dict:
    """Smooth ``input_path`` into ``output_path``; returns a summary dict.

    ``checkpoint``: a jlaw checkpoint directory (default the shipped one) or a LeWM / stable-worldmodel one.
    ``action_stats``, ``convert_actions``, ``warn``: see `jlaw_gtsam.pipelines.pusht.prepare_actions`.
    """
    say = say or (lambda m: None)
    opts = (options or SmoothOptions()).validate()
    inp, out = Path(input_path), Path(output_path)
    if out.suffix not in (".h5", ".hdf5"):
        raise JlawError(f"-o {out}: the output must end in .h5 or .hdf5")
    if not out.resolve().parent.is_dir():
        raise JlawError(f"output directory {out.resolve().parent} does not exist")
    if inp.exists() and out.exists() and out.resolve() == inp.resolve():
        raise JlawError("the output must not be the input (the input is never modified)")
    if out.exists() and not force:
        raise JlawError(f"{out} exists; pass --force to replace it")
    sidecar = out.with_name(out.name + ".partial")
    ckpt = resolve_checkpoint(checkpoint)
    model = load_model(ckpt)
    t0 = time.perf_counter()
    with Recording.open(inp, require=("pixels", "action")) as rec:
        eps = list(range(rec.num_episodes)) if episodes is None else sorted({int(e) for e in episodes})
        for e in eps:
            if not 0 <= e < rec.num_episodes:
                raise JlawError(f"{inp}: episode {e} out of range (it has {rec.num_episodes} episodes)")
        if opts.coupling and "proprio" not in rec.columns:
            raise JlawError(f"{inp}: --coupling needs a proprio column")
        if (opts.loops == "state" or opts.landmarks) and "state" not in rec.columns:
            raise JlawError(f"{inp}: state loops and landmarks need a state column")
        if opts.coupling and model.decoder is None:
            raise JlawError(f"checkpoint {ckpt} has no decoder: --coupling needs one")
        model, convert, stats = prepare_actions(rec, model, action_stats, convert_actions, say, warn)
        say(f"encoding {len(eps)} episode(s) of {inp.name} with {ckpt.name}")
        data = load_episodes(rec, model, eps, convert=convert)
    k = model.frameskip
    plan, windows = [], []
    for e in eps:
        if len(data[e].action) < 2 * k:
            raise JlawError(
                f"{inp}: episode {e} has {len(data[e].action)} steps; smoothing at frameskip {k} needs "
                f"at least {2 * k} (two frames in every phase)"
            )
        for phi, s, L in covering_windows(len(data[e].action), opts.window, k):
            w = pusht_window(data[e], phi + k * s, L, k)
            if w is None:
                raise JlawError(f"{inp}: episode {e} has NaN or Inf actions inside a window at step {phi + k * s}")
            plan.append((e, phi, s, L))
            windows.append(w)
    if not windows:
        raise JlawError(f"{inp}: no episode has at least 2 frames at frameskip {k}")
    masks = [parse_mask(opts.mask, w.length, opts.mask_seed + i) for i, w in enumerate(windows)]
    pred_sigma = opts.pred_sigma or _residual_sigma(model, windows, masks)
    obs_sigma = opts.obs_sigma or 0.5 * pred_sigma
    wd = dict(
        obs_sigma=obs_sigma,
        pred_sigma=pred_sigma,
        loop_weight=opts.loop_weight,
        loop_cauchy=opts.loop_cauchy,
        lmk_sigma=obs_sigma,
        lmk_prior_sigma=obs_sigma,
        couple_weight=opts.couple_weight,
    )
    protos, pmap = None, None
    if opts.landmarks:
        pmap = build_place_map(windows)
        protos = {i: p for i, p in enumerate(pmap["prototypes"])}

    key = _options_key(
        opts,
        {
            "input": str(inp.resolve()),
            "checkpoint": str(ckpt.resolve()),
            "episodes": eps,
            "obs_sigma": obs_sigma,
            "pred_sigma": pred_sigma,
            "action_stats": None if stats is None else np.r_[stats].tolist(),
            "convert_actions": None if convert is None else convert.name,
            "size": os.path.getsize(inp),
            "mtime": os.path.getmtime(inp),
        },
    )
    if sidecar.exists():
        manifest = sidecar / "options.json"
        old = json.loads(manifest.read_text()).get("key") if manifest.is_file() else None
        if not resume:
            raise JlawError(f"{sidecar} holds an unfinished run; pass --resume to continue it or remove it")
        if old != key:
            raise JlawError(f"{sidecar} was made with other options, input or checkpoint; remove it to restart")
    else:
        sidecar.mkdir()
        (sidecar / "options.json").write_text(json.dumps({"key": key, "options": opts.__dict__}, default=str))
    done = {int(p.stem[1:]) for p in sidecar.glob("w*.npz") if not p.name.endswith(".tmp.npz")}
    todo = [i for i in range(len(windows)) if i not in done]
    if done:
        say(f"resuming: {len(done)} of {len(windows)} windows already finished")
    items = []
    for i in todo:
        w, m = windows[i], masks[i]
        loops = w.revisits if opts.loops == "state" else []
        if opts.landmarks:
            lmks = state_places(pmap, w.state)
        else:
            lmks = []
        items.append(
            {
                "checkpoint": str(ckpt),
                "action_stats": stats,
                "window": w,
                "observed": m,
                "weights": wd,
                "loops": loops,
                "landmarks": lmks,
                "prototypes": protos if lmks else None,
                "coupling": opts.coupling,
                "max_iterations": opts.max_iterations,
                "sidecar": str(sidecar),
                "index": i,
            }
        )
    say(f"smoothing {len(items)} window(s) of {opts.window} frames (frameskip {k})")
    map_windows(smooth_job, items, workers=workers, progress=progress)

    # assemble
    D = model.latent_dim
    ep_len = np.array([len(data[e].action) for e in eps], np.int64)
    ep_off = np.r_[0, np.cumsum(ep_len)[:-1]].astype(np.int64)
    N = int(ep_len.sum())
    latent = np.full((N, D), np.nan, np.float32)
    observed = np.zeros(N, bool)
    covered = np.zeros(N, bool)
    metrics = {n: np.zeros(len(windows)) for n in ("rmse_all", "rmse_hidden", "iterations", "error", "seconds")}
    pos = {e: i for i, e in enumerate(eps)}
    for i, ((e, phi, s, L), w) in enumerate(zip(plan, windows)):
        r = np.load(sidecar / f"w{i:06d}.npz")
        rows = ep_off[pos[e]] + w.rows
        new = ~covered[rows]
        latent[rows[new]] = r["latent"][new]
        observed[rows[new]] = masks[i][new]
        covered[rows] = True
        for n in metrics:
            metrics[n][i] = float(r[n])
    if not covered.all():  # pragma: no cover - covering_windows covers every step
        raise JlawError(f"internal error: {int((~covered).sum())} steps were not smoothed")
    target = np.concatenate([data[e].targets for e in eps]).astype(np.float32)
    P = np.array(plan, np.int64)

    with atomic_path(out) as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("latent", data=latent, compression="gzip")
            f.create_dataset("target", data=target, compression="gzip")
            f.create_dataset("observed", data=observed)
            f.create_dataset("episode_idx", data=np.repeat(np.asarray(eps, np.int64), ep_len))
            f.create_dataset("step_idx", data=np.concatenate([np.arange(n) for n in ep_len]).astype(np.int64))
            f.create_dataset("ep_len", data=ep_len)
            f.create_dataset("ep_offset", data=ep_off)
            g = f.create_group("windows")
            for n, col in (("episode", 0), ("phase", 1), ("start_frame", 2), ("length", 3)):
                g.create_dataset(n, data=P[:, col])
            for n, v in metrics.items():
                g.create_dataset(n, data=v)
            f.attrs["source"] = str(inp.name)
            f.attrs["checkpoint"] = str(ckpt)
            f.attrs["frameskip"] = k
            f.attrs["options"] = json.dumps(
                {**opts.__dict__, "obs_sigma": obs_sigma, "pred_sigma": pred_sigma}, default=str
            )
    shutil.rmtree(sidecar, ignore_errors=True)
    hid = ~observed
    summary = {
        "output": str(out),
        "episodes": len(eps),
        "steps": N,
        "windows": len(windows),
        "resumed_windows": len(done),
        "seconds": time.perf_counter() - t0,
        "latent_rmse_all": float(np.sqrt(np.mean((latent - target) ** 2))),
        "latent_rmse_hidden": float(np.sqrt(np.mean((latent[hid] - target[hid]) ** 2))) if hid.any() else float("nan"),
        "obs_sigma": obs_sigma,
        "pred_sigma": pred_sigma,
        "action_stats": None if stats is None else [v.tolist() for v in stats],
    }
    return summary


def _residual_sigma(model, windows, masks) -> float:
    res = []
    for w, m in zip(windows, masks):
        ok = m[:-1] & m[1:]
        if ok.any():
            res.append((one_step(model, w.targets, w.actions)[1:] - w.targets[1:])[ok])
    if not res:
        raise JlawError("no two consecutive observed steps to estimate the transition sigma; give --pred-sigma")
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2)))
