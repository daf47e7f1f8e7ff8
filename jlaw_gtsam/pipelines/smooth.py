"""Batch smoothing of a PushT recording: every step's latent from windowed J-LAW latent graphs.

Each episode is cut into ``frameskip`` phase chains (raw steps phi, phi + k, phi + 2k, ...),
and each chain into windows of ``window`` frames (the last one moved back to end
with the chain; a step covered twice keeps the first window's estimate), so that
every raw step gets exactly one smoothed latent. Each window is solved by
Levenberg-Marquardt on observations (at the steps the mask keeps) + transitions
[+ state-derived revisit loops, landmarks of a place map built from the
recording's own states, proprio coupling at the hidden steps].

Output (HDF5, written to a temporary file and renamed), in the layout stable-worldmodel's
``load_dataset`` reads and its ``HDF5Writer(mode="append")`` appends to: per-row datasets
``latent`` (N, D) float32, ``target`` (N, D) (the encoder's E(o_t)), ``observed`` (N,) bool,
``episode_idx`` (the input's episode index), ``step_idx`` (the input's own values, so rows
join back to it; 0, 1, ... when it has none), ``window`` (N,) int32 (the window that
produced the row's latent), and ``ep_len`` / ``ep_offset`` over the smoothed episodes, all
chunked and resizable at the top level. The per-window table is a set of 1-D file
attributes ``window_episode``, ``window_phase``, ``window_start_frame``, ``window_length``,
``window_rmse_all``, ``window_rmse_hidden`` (latent RMSE over all and over hidden steps),
``window_iterations``, ``window_error`` (final error) and ``window_seconds``. The input is
opened read-only.

While running, finished windows are kept in ``OUT.h5.partial/`` (one ``.npz`` per window,
``options.json`` with the resume key, and ``lock``, which an exclusive ``fcntl`` lock
holds for the run and which names its pid). ``resume=True`` continues from them if the
key matches: the checkpoint's content, the input's identity (path, size, mtime and a hash
of its index columns), the package version and every option. The sidecar is checked
before any window is solved (a damaged window is solved again, a foreign file refused by
name), removed once the output is in place, and removed on a failure before the first
window is finished, so such a failure leaves nothing behind.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import Sidecar, package_version, write_hdf5_atomic
from jlaw_gtsam.core.io import check_outputs as guard_outputs
from jlaw_gtsam.core.parallel import map_windows
from jlaw_gtsam.data.recording import Recording, write_index
from jlaw_gtsam.data.windows import covering_windows, outage_mask, random_mask
from jlaw_gtsam.eval.metrics import latent_rmse
from jlaw_gtsam.models.checkpoint import load_checkpoint
from jlaw_gtsam.models.loops import LoopModel, propose_loops
from jlaw_gtsam.pipelines.places import LOOP_GAP, build_place_map, state_places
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
    window: int | str = 16  # frames per window, or "all": one window per episode (and phase)
    mask: str = "none"  # none | random:P | outage:N
    mask_seed: int = 0
    loops: str = "none"  # none | state | learned (the checkpoint's loop model, on observed latents)
    landmarks: bool = False
    coupling: bool = False
    couple_weight: float = 3.0
    obs_sigma: float | None = None  # None: 0.5 x pred sigma
    pred_sigma: float | None = None  # None: RMS one-step residual on the recording's observed steps
    loop_weight: float = 20.0
    loop_cauchy: float = 0.5
    max_iterations: int = 30

    def validate(self) -> SmoothOptions:
        """Every value checked before any work: positive and finite, and each sigma (given or derived from the
        given ones) usable, so that no option fails deep inside the first window."""
        if self.window != "all" and (isinstance(self.window, bool) or not isinstance(self.window, int)):
            raise JlawError(f"--window must be a number of frames or 'all', got {self.window!r}")
        if self.window != "all" and int(self.window) < 2:
            raise JlawError(f"--window must be at least 2 frames, got {self.window}")
        if isinstance(self.mask_seed, bool) or not isinstance(self.mask_seed, (int, np.integer)) or self.mask_seed < 0:
            raise JlawError(f"--mask-seed must be an integer >= 0, got {self.mask_seed}")
        parse_mask(self.mask, 2 if self.window == "all" else int(self.window), 0)
        if self.loops not in ("none", "state", "learned"):
            raise JlawError(f"--loops must be none, state or learned, got {self.loops!r}")
        for name in ("couple_weight", "loop_weight", "loop_cauchy"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise JlawError(f"--{name.replace('_', '-')} must be positive and finite, got {v}")
        for name in ("obs_sigma", "pred_sigma"):
            v = getattr(self, name)
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise JlawError(f"--{name.replace('_', '-')} must be positive and finite, got {v}")
        if self.max_iterations < 1:
            raise JlawError(f"--max-iterations must be at least 1, got {self.max_iterations}")
        if self.pred_sigma is not None:
            self.sigmas(self.pred_sigma)
        elif self.obs_sigma is not None:
            self.sigmas(1.0, check_pred=False)
        return self

    @property
    def frames(self) -> int:
        """Frames per window (``window='all'``: longer than any episode, so each phase chain is one window)."""
        return WHOLE_EPISODE if self.window == "all" else int(self.window)

    def sigmas(self, pred_sigma: float, check_pred: bool = True) -> dict[str, float]:
        """The term sigmas for a transition sigma (given, or estimated from the recording), each checked usable:
        finite and positive with a finite 1/sigma^2, named by the options that set it."""
        if self.pred_sigma is not None:
            source = f"--pred-sigma {self.pred_sigma:g}"
        else:
            source = f"the estimated transition sigma {pred_sigma:.3g} (give --pred-sigma)"
        if self.obs_sigma is not None:
            obs, obs_source = self.obs_sigma, f"--obs-sigma {self.obs_sigma:g}"
        else:
            obs, obs_source = 0.5 * pred_sigma, source
        out = {
            "pred_sigma": (pred_sigma, source),
            "obs_sigma": (obs, obs_source),
            "loop_sigma": (obs / math.sqrt(self.loop_weight), f"{obs_source} with --loop-weight {self.loop_weight:g}"),
            "couple_sigma": (
                obs / math.sqrt(self.couple_weight),
                f"{obs_source} with --couple-weight {self.couple_weight:g}",
            ),
        }
        for name, (v, why) in out.items():
            if name == "pred_sigma" and not check_pred:
                continue
            if not (v > 0 and math.isfinite(v) and math.isfinite(SIGMA_HEADROOM / v / v)):
                what = "too small (1/sigma^2 overflows)" if v >= 0 and math.isfinite(v) else "not usable"
                raise JlawError(f"{why} gives {name} {v:.3g}: {what}")
        return {k: v for k, (v, _) in out.items()}


WHOLE_EPISODE = 10**9
#: a sigma is usable when SIGMA_HEADROOM / sigma^2 is finite (residuals up to 1e6 still whiten finitely)
SIGMA_HEADROOM = 1e12


def parse_mask(spec: str, length: int, seed: int) -> np.ndarray:
    """Observed mask (length,) for a mask spec: ``none``, ``random:P`` (hide prob), ``outage:N`` (last N)."""
    spec = str(spec)
    if spec == "none":
        return np.ones(length, bool)
    kind, _, arg = spec.partition(":")
    p = n = None
    try:
        if kind == "random":
            p = float(arg)
        elif kind == "outage":
            n = int(arg)
    except (ValueError, TypeError):
        pass
    if p is not None and 0 <= p <= 1:
        return random_mask(length, p, seed=seed)
    if n is not None and n >= 0:
        return outage_mask(length, min(n, length - 1))
    raise JlawError(f"--mask must be none, random:P with P in [0, 1], or outage:N with N >= 0; got {spec!r}")


def checkpoint_digest(path: Path) -> str:
    """sha256 of a checkpoint's content: every regular file of its directory (name and bytes), or the file and
    the ``config.json`` beside it (a LeWM ``weights.pt`` reads it)."""
    h = hashlib.sha256()
    if path.is_file():
        files = [path] + ([path.with_name("config.json")] if path.with_name("config.json").is_file() else [])
    else:
        files = sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


def input_identity(path: Path, rec: Recording) -> dict:
    """The input file's identity: where it is, its size and mtime, and a hash of its index columns."""
    st = os.stat(path)
    h = hashlib.sha256(np.ascontiguousarray(rec.ep_len, np.int64).tobytes())
    h.update(np.ascontiguousarray(rec.ep_offset, np.int64).tobytes())
    for c in ("episode_idx", "step_idx"):
        if c in rec.columns:
            h.update(c.encode() + np.ascontiguousarray(rec.column(c), np.int64).tobytes())
    return {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns, "index": h.hexdigest()[:16]}


def resume_key(opts: SmoothOptions, episodes, checkpoint: Path, source: dict, actions: dict | None = None) -> dict:
    """What a sidecar's windows depend on: the checkpoint's content, the input, the package version and every
    option; a sidecar made with any other value is refused on --resume."""
    version = package_version()
    key = {
        "checkpoint": {"path": str(checkpoint.resolve()), "sha256": checkpoint_digest(checkpoint)},
        "input": source,
        "options": {**opts.__dict__, "episodes": list(episodes), **(actions or {})},
        "version": version,
    }
    return json.loads(json.dumps(key, default=str))  # as it reads back from the manifest (tuples as lists)


def smooth_job(item) -> dict:
    """Solve one window (in a worker) and store its result in the sidecar; returns its metrics."""
    t0 = time.perf_counter()
    model = load_model(item["checkpoint"], item.get("action_stats"))
    w, obs = item["window"], item["observed"]
    if item.get("loop_model") is not None:  # learned proposals among the observed frames' latents
        item["loops"] = propose_loops(LoopModel.from_dict(item["loop_model"]), w.targets, obs, min_gap=LOOP_GAP)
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
    try:
        np.savez(tmp, **res)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise JlawError(f"cannot write {path}: {os.strerror(exc.errno or 0)}") from None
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
    ray_address: str | None = None,
) -> dict:
    """Smooth ``input_path`` into ``output_path``; returns a summary dict.

    Every option and the output path are checked before any work; the sidecar ``OUT.h5.partial/`` is locked
    for this run (a second run on the same output is refused naming this one's pid), and removed again if the
    run fails before its first window is finished.
    ``checkpoint``: a jlaw checkpoint directory (default the shipped one) or a LeWM / stable-worldmodel one.
    ``action_stats``, ``convert_actions``, ``warn``: see `jlaw_gtsam.pipelines.pusht.prepare_actions`.
    ``ray_address``: solve the windows on Ray (see `jlaw_gtsam.core.parallel.map_windows`) instead of
    ``workers`` processes.
    """
    say = say or (lambda m: None)
    opts = (options or SmoothOptions()).validate()
    inp, out = Path(input_path), Path(output_path)
    if out.suffix not in (".h5", ".hdf5"):
        raise JlawError(f"-o {out}: the output must end in .h5 or .hdf5")
    if not out.resolve().parent.is_dir():
        raise JlawError(f"output directory {out.resolve().parent} does not exist")
    if inp.exists() and out.exists() and os.path.samefile(inp, out):
        raise JlawError(f"-o {out} is the input {inp} (the input is never modified)")
    if out.exists() and not out.is_file():
        raise JlawError(f"-o {out} exists and is not a file")
    if out.exists() and not force:
        raise JlawError(f"{out} exists; pass --force to replace it")
    ckpt = resolve_checkpoint(checkpoint)
    guard_outputs(  # never the input, nor any file of the checkpoint; a writable directory
        {"-o": out},
        input_files=[inp, *([ckpt, ckpt.with_name("config.json")] if ckpt.is_file() else [])],
        input_dirs=[ckpt] if ckpt.is_dir() else [],
        force=None,
        need_bytes=2**20,
    )
    sidecar = Sidecar(out, "jlaw smooth").acquire()
    try:
        return _smooth_locked(
            inp,
            out,
            sidecar,
            ckpt,
            episodes,
            opts,
            workers,
            resume,
            progress,
            say,
            action_stats,
            convert_actions,
            warn,
            ray_address,
        )
    finally:
        sidecar.release(remove_if_empty=WINDOW_GLOB)


WINDOW_GLOB = "w[0-9][0-9][0-9][0-9][0-9][0-9].npz"
_WINDOW_NAME = re.compile(r"w(\d{6})\.npz")


def _check_sidecar(sidecar: Sidecar, key: dict, plan: list, latent_dim: int, resume: bool, say) -> set[int]:
    """The finished windows of a sidecar made with ``key``; an unknown or foreign file is refused by name,
    a damaged window is deleted (and solved again)."""
    old = sidecar.manifest()
    if old is None:  # a new sidecar (or one whose run died before writing anything)
        sidecar.write_manifest({"key": key})
        return set()
    if not resume:
        raise JlawError(f"{sidecar.path} holds an unfinished run; pass --resume to continue it or remove it")
    old_key = old.get("key")
    if old_key != key:
        parts = [
            p
            for p in ("options", "input", "checkpoint", "version")
            if not isinstance(old_key, dict) or old_key.get(p) != key[p]
        ]
        what = {
            "options": "other options",
            "input": "another input (or the input changed)",
            "checkpoint": "another checkpoint (or its weights changed)",
            "version": "another jlaw_gtsam version",
        }
        raise JlawError(
            f"{sidecar.path} was made with {', '.join(what[p] for p in parts) or 'other options'}; remove it to restart"
        )
    found = {}
    for p in sorted(sidecar.path.iterdir()):  # first every name, so that a refusal changes nothing
        if p.name in (Sidecar.LOCK, Sidecar.MANIFEST) or p.name.endswith(".tmp.npz"):
            continue
        m = _WINDOW_NAME.fullmatch(p.name)
        if m is None or int(m.group(1)) >= len(plan):
            raise JlawError(f"{p} is not a window of this run ({len(plan)} windows); remove {sidecar.path} to restart")
        found[int(m.group(1))] = p
    done = set()
    for i, p in found.items():
        try:
            with np.load(p) as r:
                lat = r["latent"]
                ok = lat.shape == (plan[i][3], latent_dim) and np.isfinite(lat).all()
                ok = ok and all(np.shape(r[n]) == () for n in METRICS)
        except Exception:  # noqa: BLE001 - any damage (truncated zip, missing key, wrong type) means: solve again
            ok = False
        if not ok:
            say(f"{p.name} is damaged: solving that window again")
            p.unlink()
            continue
        done.add(i)
    for p in sidecar.path.glob("*.tmp.npz"):  # half-written by a killed worker
        p.unlink()
    return done


METRICS = ("rmse_all", "rmse_hidden", "iterations", "error", "seconds")


def _loop_model(ckpt: Path) -> dict:
    """The loop-proposal model in a jlaw checkpoint's meta (written by ``jlaw train pusht``)."""
    try:
        meta = load_checkpoint(ckpt).meta
    except JlawError:
        meta = {}
    lm = meta.get("loop_model")
    if not isinstance(lm, dict):
        raise JlawError(f"checkpoint {ckpt} has no loop model (meta 'loop_model'); train one with 'jlaw train pusht'")
    return lm


def _smooth_locked(
    inp, out, sidecar, ckpt, episodes, opts, workers, resume, progress, say, action_stats, convert_actions, warn, ray
) -> dict:
    model = load_model(ckpt)
    loop_model = _loop_model(ckpt) if opts.loops == "learned" else None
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
        k = model.frameskip
        plan = []
        for e in eps:
            T = int(rec.ep_len[e])
            if T < 2 * k:
                raise JlawError(
                    f"{inp}: episode {e} has {T} steps; smoothing at frameskip {k} needs "
                    f"at least {2 * k} (two frames in every phase)"
                )
            plan.extend((e, phi, s, L) for phi, s, L in covering_windows(T, opts.frames, k))
        if not plan:  # pragma: no cover - every episode has two frames in every phase
            raise JlawError(f"{inp}: no episode has at least 2 frames at frameskip {k}")
        actions = {
            "action_stats": None if stats is None else np.r_[stats].tolist(),
            "convert_actions": None if convert is None else convert.name,
        }
        key = resume_key(opts, eps, ckpt, input_identity(inp, rec), actions)
        done = _check_sidecar(sidecar, key, plan, model.latent_dim, resume, say)
        steps = {e: rec.episode(e, ["step_idx"])["step_idx"] if "step_idx" in rec.columns else None for e in eps}
        say(f"encoding {len(eps)} episode(s) of {inp.name} with {ckpt.name}")
        data = load_episodes(rec, model, eps, convert=convert)
    windows = []
    for e, phi, s, L in plan:
        w = pusht_window(data[e], phi + k * s, L, k)
        if w is None:
            raise JlawError(f"{inp}: episode {e} has NaN or Inf actions inside a window at step {phi + k * s}")
        windows.append(w)
    masks = [parse_mask(opts.mask, w.length, opts.mask_seed + i) for i, w in enumerate(windows)]
    pred_sigma = opts.pred_sigma or _residual_sigma(model, windows, masks)
    sig = opts.sigmas(pred_sigma)  # an estimated sigma is checked too, before any window is solved
    obs_sigma = sig["obs_sigma"]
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
                "loop_model": loop_model,
                "sidecar": str(sidecar.path),
                "index": i,
            }
        )
    say(f"smoothing {len(items)} window(s) of {opts.window} frames (frameskip {k})")
    map_windows(smooth_job, items, workers=workers, ray_address=ray, progress=progress)

    # assemble
    D = model.latent_dim
    ep_len = np.array([len(data[e].action) for e in eps], np.int64)
    ep_off = np.r_[0, np.cumsum(ep_len)[:-1]].astype(np.int64)
    N = int(ep_len.sum())
    latent = np.full((N, D), np.nan, np.float32)
    observed = np.zeros(N, bool)
    covered = np.zeros(N, bool)
    window_of_row = np.full(N, -1, np.int32)
    metrics = {n: np.zeros(len(windows)) for n in METRICS}
    pos = {e: i for i, e in enumerate(eps)}
    for i, ((e, phi, s, L), w) in enumerate(zip(plan, windows)):
        path = sidecar.path / f"w{i:06d}.npz"
        try:
            with np.load(path) as r:
                lat_i, met_i = r["latent"], {n: float(r[n]) for n in metrics}
        except Exception as exc:  # noqa: BLE001 - damaged after the check at the start (another process?)
            raise JlawError(f"{path} cannot be read ({type(exc).__name__}); run again with --resume") from None
        rows = ep_off[pos[e]] + w.rows
        new = ~covered[rows]
        latent[rows[new]] = lat_i[new]
        observed[rows[new]] = masks[i][new]
        window_of_row[rows[new]] = i
        covered[rows] = True
        for n in metrics:
            metrics[n][i] = met_i[n]
    if not covered.all():  # pragma: no cover - covering_windows covers every step
        raise JlawError(f"internal error: {int((~covered).sum())} steps were not smoothed")
    target = np.concatenate([data[e].targets for e in eps]).astype(np.float32)
    step_idx = np.concatenate(
        [
            np.arange(n, dtype=np.int64) if steps[e] is None else np.asarray(steps[e], np.int64)
            for e, n in zip(eps, ep_len)
        ]
    )
    P = np.array(plan, np.int64)
    write_smoothed(
        out,
        {
            "latent": latent,
            "target": target,
            "observed": observed,
            "episode_idx": np.repeat(np.asarray(eps, np.int64), ep_len),
            "step_idx": step_idx,
            "window": window_of_row,
        },
        ep_len,
        {
            "episode": P[:, 0],
            "phase": P[:, 1],
            "start_frame": P[:, 2],
            "length": P[:, 3],
            **metrics,
        },
        {
            "source": str(inp.name),
            "checkpoint": str(ckpt),
            "frameskip": k,
            "options": json.dumps({**opts.__dict__, "obs_sigma": obs_sigma, "pred_sigma": pred_sigma}, default=str),
        },
    )
    sidecar.remove()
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


def write_smoothed(out: Path, columns: dict, ep_len, windows: dict, attrs: dict) -> None:
    """The smoothed output, atomically, in the layout stable-worldmodel reads and appends to: per-row datasets
    and ``ep_len`` / ``ep_offset`` at the top level, every one chunked and resizable; the per-window table as
    1-D file attributes ``window_<name>`` (a group there would trip swm's reader)."""

    def fill(f):
        for name, values in columns.items():
            values = np.asarray(values)
            row_bytes = max(1, values[:1].nbytes)
            chunk = (int(np.clip(2**20 // row_bytes, 1, max(1, len(values)))), *values.shape[1:])
            gz = {"compression": "gzip"} if values.ndim == 2 and values.dtype.kind == "f" else {}
            f.create_dataset(name, data=values, maxshape=(None, *values.shape[1:]), chunks=chunk, **gz)
        write_index(f, ep_len)
        for name, values in windows.items():
            f.attrs[f"window_{name}"] = np.asarray(values)
        for name, value in attrs.items():
            f.attrs[name] = value

    # built in memory, then written as plain bytes: a full disk is one error, not a failure inside HDF5
    write_hdf5_atomic(out, fill, libver="latest")  # latest: dense attribute storage for large tables


def _residual_sigma(model, windows, masks) -> float:
    res = []
    for w, m in zip(windows, masks):
        ok = m[:-1] & m[1:]
        if ok.any():
            res.append((one_step(model, w.targets, w.actions)[1:] - w.targets[1:])[ok])
    if not res:
        raise JlawError("no two consecutive observed steps to estimate the transition sigma; give --pred-sigma")
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2)))
