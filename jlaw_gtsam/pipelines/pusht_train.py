"""`jlaw train pusht`: Phase 1 (JEPA + SIGReg) and Phase 2 (proprio decoder) on PushT recordings.

Two recipes. ``train_pusht_world_model`` (the default of `jlaw train pusht`, ``--encoder keypoint``): the
keypoint encoder at 96 px and the residual MLP predictor, trained with `jlaw_gtsam.training.recipe` (segments,
4-step rollout loss, SIGReg per latent part, a CPU-minute budget) on every episode of the training recordings,
validated every few CPU minutes with `jlaw_gtsam.eval.world_model` on held-out recordings (docs/pusht.md "World
model"; the shipped checkpoint). ``train_pusht`` (``--encoder cnn``): the earlier CNN recipe on one
recording's train split.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.actions import common_convention, contradiction, convention_meta, recording_convention
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.data.windows import Episode, split_episodes
from jlaw_gtsam.models.checkpoint import save_checkpoint
from jlaw_gtsam.models.encoder import constant_features, encode, resize_frames
from jlaw_gtsam.models.loops import LoopModel, choose_threshold, fit_loop_model
from jlaw_gtsam.models.world_model import build_world_model
from jlaw_gtsam.pipelines.places import loop_pairs
from jlaw_gtsam.pipelines.pusht import WINDOW_LENGTH, make_windows
from jlaw_gtsam.training.decoder import train_decoder
from jlaw_gtsam.training.jepa import TrainConfig, evaluate_jepa, resolve_device, torch_threads, train_jepa
from jlaw_gtsam.training.recipe import (
    RecipeConfig,
    Segments,
    action_stats,
    fit_predictor,
    phase_1b_segments,
    train_world_model,
)

#: the keypoint encoder of the recipe (96 px; 16 sharp + 16 soft heatmaps, moments, split heads; 16 colour mass
#: maps whose 2 largest moving objects, each with every colour class that moves with it, enter the latent as
#: their standardised moments, which carry the block's angle)
KEYPOINT_ENCODER = dict(
    kind="keypoint",
    image_size=96,
    latent_dim=64,
    num_keypoints=32,
    init_temperature=2.0,
    normalize_heatmaps=True,
    sharp_keypoints=16,
    moments=True,
    split_heads=True,
    mass_maps=16,
    mass_keep=2,
    mass_head="fixed",
    mass_clip=3.0,
    mass_merge=True,
)
#: the recipe's predictor: 3 residual LayerNorm-MLP blocks of width 512, ordinary initialisation
RESMLP_PREDICTOR = dict(kind="resmlp", hidden=512, depth=3, zero_init=False)
#: the validation metrics kept in the curves and the checkpoint's meta
VAL_KEYS = (
    "one_step_ratio",
    "rollout_ratio_4",
    "rollout_ratio_16",
    "probe_r2_agent_xy",
    "probe_r2_block_xy",
    "probe_r2_block_angle_cos_sin",
    "block_after_16",
    "block_after_4",
    "block_probe_floor_16",
    "block_dir_cos_16",
    "block_gain_16",
    "one_step_ratio_push",
)
DECODER_FRAMES = 20_000  # Phase 2 fits h(s) on at most this many training frames


def _warn(msg: str) -> None:
    import warnings

    warnings.warn(msg, UserWarning, stacklevel=3)


def train_pusht(
    recording,
    out,
    *,
    steps: int = 1500,
    decoder_steps: int = 1500,
    batch_size: int = 64,
    frameskip: int = 5,
    image_size: int = 64,
    latent_dim: int = 64,
    seed: int = 0,
    split_seed: int = 0,
    threads: int = 1,
    device: str = "auto",
    progress: bool = True,
    say: Callable[[str], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> dict:
    """Phase 1 (JEPA + SIGReg) and Phase 2 (proprio decoder) on the train episodes; writes a checkpoint dir.

    The recording's action convention (its ``action_convention`` attribute, else inferred from the values) is
    stored in the checkpoint's meta, so that `jlaw smooth` can tell a recording of the other convention;
    ``warn`` (default ``warnings.warn``) is told when the attribute contradicts the values.
    """
    say = say or (lambda m: None)
    torch.set_num_threads(int(threads))
    with Recording.open(recording, require=("pixels", "action", "proprio")) as rec:
        has_state = "state" in rec.columns
        convention = recording_convention(rec)
        odd = contradiction(rec, convention)
        if odd:
            (warn or _warn)(odd)
        say(f"actions: {convention.describe()}")
        if rec.num_episodes < 3:
            raise JlawError(
                f"{recording}: need at least 3 episodes for the train/val/test split, got {rec.num_episodes}"
            )
        split = split_episodes(rec, seed=split_seed)
        eps = np.concatenate([split.train, split.val])
        cols = ["pixels", "action", "proprio"] + (["state"] if has_state else [])
        parts = [rec.episode(int(e), cols) for e in eps]
        n_train = len(split.train)
    ep_len = np.array([len(p["action"]) for p in parts])
    pixels = np.concatenate([p["pixels"] for p in parts])
    actions = np.concatenate([p["action"] for p in parts]).astype(np.float32)
    proprio = np.concatenate([p["proprio"] for p in parts]).astype(np.float32)
    actions = np.where(np.isfinite(actions), actions, 0.0)  # a NaN final action is never used as an input
    pixels = resize_frames(pixels, image_size)
    tr_rows = int(ep_len[:n_train].sum())
    say(f"phase 1: {n_train} train episodes ({tr_rows} steps), frameskip {frameskip}, {steps} steps")
    model = build_world_model(
        action_dim=actions.shape[1],
        encoder={"image_size": image_size, "latent_dim": latent_dim},
        frameskip=frameskip,
        seed=seed,
    )
    cfg = TrainConfig(
        steps=steps,
        batch_size=batch_size,
        device=device,
        num_threads=threads,
        seed=seed,
        progress=progress,
        val_fraction=0.0,
        eval_every=10**9,
    )
    t0 = time.perf_counter()
    res = train_jepa(model, pixels[:tr_rows], actions[:tr_rows], ep_len[:n_train], config=cfg)
    t1 = time.perf_counter()
    model = res.model.to("cpu").eval()
    val = evaluate_jepa(model, pixels[tr_rows:], actions[tr_rows:], ep_len[n_train:])
    say(f"phase 1 done in {t1 - t0:.0f} s: val pred MSE {val['pred_mse']:.4f}, identity {val['identity_mse']:.4f}")
    z = encode(model.encoder, pixels)
    dec = (
        train_decoder(
            None,
            proprio[:tr_rows],
            targets=z[:tr_rows],
            steps=decoder_steps,
            device=device,
            seed=seed,
            progress=progress,
        )
        .model.to("cpu")
        .eval()
    )
    with torch.no_grad():
        dval = float(((dec(torch.from_numpy(proprio[tr_rows:])).double().numpy() - z[tr_rows:]) ** 2).mean())
    t2 = time.perf_counter()
    say(f"phase 2 done in {t2 - t1:.0f} s: val MSE {dval:.4f} (latent variance {z.var(axis=0).mean():.4f})")
    info = {
        "recording": Path(recording).name,
        "train_episodes": split.train.tolist(),
        "val_episodes": split.val.tolist(),
        "test_episodes": split.test.tolist(),
        "split_seed": split_seed,
        "seed": seed,
        "steps": steps,
        "decoder_steps": decoder_steps,
        "batch_size": batch_size,
        "image_size": image_size,
        "latent_dim": latent_dim,
        "frameskip": frameskip,
        "phase1_seconds": t1 - t0,
        "phase2_seconds": t2 - t1,
        "val_pred_mse": val["pred_mse"],
        "val_identity_mse": val["identity_mse"],
        "val_transition_mse": val["transition_mse"],
        "decoder_val_mse": dval,
        "decoder_input": "proprio (agent xy, agent velocity)",
        "action_convention": convention.describe(),
    }
    meta = {"frameskip": frameskip, "train": info, **convention_meta(convention)}
    if has_state:  # the loop-proposal model `jlaw smooth --loops learned` uses (labels from the train states)
        try:
            lm, lm_eval = train_loop_model(parts, z, ep_len, eps, n_train, frameskip, seed)
        except JlawError as exc:  # too short or no revisits: a checkpoint without one (--loops learned says so)
            say(f"no loop model: {exc}")
        else:
            meta["loop_model"], info["loop_model"] = lm.to_dict(), lm_eval
            say(f"loop model: threshold {lm.threshold:.2f}, val precision {lm_eval['val_precision']:.2f}")
    save_checkpoint(
        out,
        {"encoder": model.encoder, "predictor": model.predictor, "decoder": dec},
        meta=meta,
    )
    return info


def _load_columns(path, require=("pixels", "action", "proprio"), pixels: bool = True) -> tuple[dict, object]:
    """Every episode of a recording as flat arrays (pixels, action, proprio, state or None, ep_len); the
    recording's action convention. ``pixels=False`` (a phase-1b-only recording, encoded later one at a time by
    `_encode_recording`): neither pixels nor proprio are read."""
    with Recording.open(path, require=require) as rec:
        convention = recording_convention(rec)
        odd = contradiction(rec, convention)
        cols = {
            **({"pixels": rec.column("pixels"), "proprio": rec.column("proprio").astype(np.float32)} if pixels else {}),
            "action": np.nan_to_num(rec.column("action").astype(np.float32)),
            "state": rec.column("state").astype(np.float64) if "state" in rec.columns else None,
            "ep_len": np.asarray(rec.ep_len, dtype=np.int64),
            "name": Path(path).stem,
            "path": str(path),
        }
    return cols, (convention, odd)


def _encode_recording(encoder, path) -> tuple[np.ndarray, float]:
    """(N, D) float32 latents of every frame of one recording by ``encoder``, and the CPU seconds of its
    weight-free features (computed first, as for the training frames, and like theirs not counted as training)."""
    with Recording.open(path, require=("pixels",)) as rec:
        pixels = rec.column("pixels")
    c0 = time.process_time()
    feats = constant_features(encoder, pixels) if getattr(encoder, "mass", None) is not None else None
    feature_cpu = time.process_time() - c0
    return encode(encoder, pixels, features=feats).astype(np.float32), feature_cpu


def _episodes(cols: dict, episodes) -> dict:
    """The rows of ``episodes`` (indices) of flat columns, as flat columns."""
    ep_len = cols["ep_len"]
    off = np.r_[0, np.cumsum(ep_len)[:-1]]
    rows = np.concatenate([np.arange(off[e], off[e] + ep_len[e]) for e in episodes]) if len(episodes) else []
    rows = np.asarray(rows, dtype=np.int64)
    out = {k: (v[rows] if isinstance(v, np.ndarray) and k != "ep_len" else v) for k, v in cols.items()}
    out["ep_len"] = ep_len[np.asarray(episodes, dtype=np.int64)]
    return out


def _concat(parts: list[dict]) -> dict:
    out = {k: np.concatenate([p[k] for p in parts]) for k in ("pixels", "action", "proprio", "ep_len")}
    states = [p["state"] for p in parts]
    out["state"] = np.concatenate(states) if all(s is not None for s in states) else None
    return out


def train_pusht_world_model(
    recordings,
    out,
    *,
    val=(),
    predictor_data=(),
    config: RecipeConfig | None = None,
    encoder: dict | None = None,
    predictor: dict | None = None,
    decoder_steps: int = 1500,
    split_seed: int = 0,
    threads: int = 1,
    encode_threads: int | None = None,
    plot: str | None = None,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> dict:
    """The world-model recipe (module docstring) on ``recordings``; writes a checkpoint dir, returns its meta.

    ``val``: held-out recordings, scored every ``config.eval_every`` CPU seconds (the first one) and at the end
    (all); without them the split's val episodes (`split_episodes(rec, seed=split_seed)`) of each training
    recording are held out and scored instead, and its test episodes are not used. ``encoder`` / ``predictor``
    override `KEYPOINT_ENCODER` / `RESMLP_PREDICTOR` fields. ``plot``: a PNG of the training and validation
    curves. ``warn`` (default ``warnings.warn``) is told when the predictor does not beat the identity on
    validation, and when a recording's action convention contradicts its values. ``predictor_data``: more
    recordings whose every episode trains phase 1b only, beside the training recordings' frames: after phase 1
    each is encoded by the frozen encoder on its own and its pixels dropped, so phase 1b can see several times
    the frames phase 1 holds in memory (docs/world_model.md, "The data curve"). ``encode_threads`` (default
    ``threads``): torch threads of the passes that train nothing (the mass-map features, phase 1b's encoding of
    every frame, phase 2's targets): on this 2-core machine 2 threads encode at 2.4 wall-ms a frame against
    3.7-4.8 on one, with the same latents, while training stays on ``threads`` (its budgets count CPU time,
    summed over the threads).
    """
    from jlaw_gtsam.eval.world_model import evaluate_world_model

    say = say or (lambda m: None)
    warn = warn or _warn
    cfg = (config or RecipeConfig()).validate()
    if not recordings:
        raise JlawError("no training recording")
    old_threads = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    inference = int(threads if encode_threads is None else encode_threads)  # the passes that train nothing
    torch.set_flush_denormal(True)  # as the research runs did; process-wide, so switched off again below
    try:
        t_load = time.perf_counter()
        parts, conventions, val_sets = [], [], []
        for path in recordings:
            cols, (convention, odd) = _load_columns(path)
            if odd:
                warn(odd)
            conventions.append(convention)
            if not val:  # hold out the split's val (and test) episodes of each recording
                if len(cols["ep_len"]) < 3:
                    raise JlawError(
                        f"{path}: need at least 3 episodes for the train/val/test split (or give --val recordings), "
                        f"got {len(cols['ep_len'])}"
                    )
                split = split_episodes(len(cols["ep_len"]), seed=split_seed)
                held = _episodes(cols, split.val)
                held["name"] = f"{cols['name']}[val]"
                val_sets.append(held)
                cols = _episodes(cols, np.sort(split.train))
            parts.append(cols)
        for path in val:
            held, (_, odd) = _load_columns(path, require=("pixels", "action"))
            if odd:
                warn(odd)
            val_sets.append(held)
        extra = [_load_columns(p, require=("pixels", "action"), pixels=False) for p in predictor_data]  # after phase 1
        for cols_x, (convention_x, odd) in extra:
            if odd:
                warn(odd)
            conventions.append(convention_x)
        convention = common_convention(conventions)
        data = _concat(parts)
        del parts, cols  # keep the concatenated copy only (127,848 frames of 96 px are 3.5 GB)
        say(f"actions: {convention.describe()}")
        k = cfg.frameskip
        mean, std = action_stats(data["action"], k)
        enc_cfg = {**KEYPOINT_ENCODER, **(encoder or {})}
        pred_cfg = {**RESMLP_PREDICTOR, **(predictor or {})}
        model = build_world_model(
            action_dim=data["action"].shape[1], encoder=enc_cfg, predictor=pred_cfg, frameskip=k, seed=cfg.seed
        )
        model.predictor.set_action_stats(mean, std)
        if getattr(model.encoder, "mass", None) is not None:  # colour centres and feature scales, from the data
            n_rows = len(data["pixels"])
            rows = np.sort(np.random.default_rng(cfg.seed).choice(n_rows, min(400, n_rows), replace=False))
            model.encoder.fit_mass_maps(data["pixels"][rows], seed=cfg.seed)
            mm = model.encoder.mass
            kept = mm.slot_classes()
            say(f"mass maps: {mm.centres.shape[0]} colour centres fitted on {len(rows)} frames; kept {kept}")
        for held in val_sets:
            if held["action"].shape[1] != data["action"].shape[1]:
                raise JlawError(
                    f"validation recording {held['name']} has {held['action'].shape[1]}-d actions, the training "
                    f"recordings {data['action'].shape[1]}-d"
                )
        for cols_x, _ in extra:
            if cols_x["action"].shape[1] != data["action"].shape[1]:
                raise JlawError(
                    f"--predictor-data {cols_x['name']} has {cols_x['action'].shape[1]}-d actions, the training "
                    f"recordings {data['action'].shape[1]}-d"
                )
        if extra and not cfg.runs_phase_1b:
            raise JlawError("predictor_data trains phase 1b, which this config does not run (give it a budget)")
        feats, cache_s = None, 0.0
        if getattr(model.encoder, "mass", None) is not None:  # weight-free: once per frame, not every step
            t_cache = time.perf_counter()
            with torch_threads(inference):
                feats = constant_features(model.encoder, data["pixels"])
            cache_s = time.perf_counter() - t_cache
            say(f"mass-map features of {len(feats)} frames computed once in {cache_s:.0f} s")
        seg = Segments(
            data["pixels"], data["action"], data["ep_len"], cfg.seg_len, k, data["state"], cfg.push_weight, feats
        )
        # phase 1b's segments now, so that a horizon longer than the episodes fails before phase 1, not after
        seg_1b = None
        if cfg.runs_phase_1b:
            source = seg
            if extra:  # the training frames, then every predictor-only recording, in that order (their latents')
                cx = [c for c, _ in extra]
                states = [data["state"], *(c["state"] for c in cx)]
                n_all = len(data["action"]) + sum(len(c["action"]) for c in cx)
                source = Segments(
                    np.broadcast_to(np.zeros((1, 1, 1, 3), np.uint8), (n_all, 1, 1, 3)),  # phase 1b reads latents
                    np.concatenate([data["action"], *(c["action"] for c in cx)]),
                    np.concatenate([data["ep_len"], *(c["ep_len"] for c in cx)]),
                    cfg.seg_len,
                    k,
                    np.concatenate(states) if all(x is not None for x in states) else None,
                    cfg.push_weight,
                )
                say(f"phase 1b also on {len(cx)} predictor-only recordings: {n_all} frames in all")
            seg_1b = phase_1b_segments(source, cfg)
        n_eps, n_frames = len(data["ep_len"]), int(data["ep_len"].sum())
        budget = f"{cfg.minutes:g} CPU minutes" if cfg.minutes is not None else f"{cfg.steps} steps"
        budget += "" if cfg.device == "cpu" else f" on {resolve_device(cfg.device)}"
        say(
            f"phase 1: {n_eps} episodes ({n_frames} frames, {len(seg)} segments of {cfg.seg_len} frames, pushed "
            f"share {seg.pushed.mean():.2f}), frameskip {k}, {budget}; loaded in {time.perf_counter() - t_load:.0f} s"
        )

        def validate(m, final: bool) -> dict:
            sets = val_sets if final else val_sets[:1]
            return {h["name"]: _summary(evaluate_world_model(m, h)) for h in sets}

        res = train_world_model(model, seg, cfg, validate=validate if val_sets else None, progress=progress, say=say)
        say(f"phase 1 done: {res.steps} steps, {res.cpu_seconds:.0f} CPU-s ({res.wall_seconds:.0f} s wall)")
        phase1b: dict = {}
        if cfg.runs_phase_1b:  # the predictor alone on the frozen encoder's latents of every frame
            t_1b, c_1b = time.perf_counter(), time.process_time()
            say(f"phase 1b: encoding {n_frames} training frames")
            try:
                model.encoder.to(resolve_device(cfg.device))
                with torch_threads(inference):
                    latents, extra_feature_cpu = [encode(model.encoder, data["pixels"], features=feats)], 0.0
                    for cols_x, _ in extra:  # one recording's pixels at a time, dropped once encoded
                        say(f"phase 1b: encoding {len(cols_x['action'])} frames of {cols_x['name']}")
                        z_x, f_cpu = _encode_recording(model.encoder, cols_x["path"])
                        latents.append(z_x)
                        extra_feature_cpu += f_cpu
            finally:
                model.encoder.to("cpu")
            latents = np.concatenate(latents).astype(np.float32)
            enc_cpu = time.process_time() - c_1b - extra_feature_cpu
            phase1b = fit_predictor(model, seg_1b, latents, cfg, progress=progress, say=say)
            phase1b.update(encode_cpu_seconds=enc_cpu, wall_seconds=time.perf_counter() - t_1b)
            phase1b.update(train_frames=len(latents), predictor_recordings=[c["name"] for c, _ in extra])
            if extra:  # the mass maps of the predictor-only frames: weight-free, like the feature pass not counted
                phase1b["extra_feature_cpu_seconds"] = extra_feature_cpu
            del latents
        # Phase 2: the proprio decoder h(s) on training frames, the encoder frozen
        t2 = time.perf_counter()
        dec, dec_info = None, {}
        if decoder_steps > 0:
            rows = np.random.default_rng(1).choice(n_frames, size=min(n_frames, DECODER_FRAMES), replace=False)
            rows.sort()
            with torch_threads(inference):
                z = encode(model.encoder, data["pixels"][rows], features=None if feats is None else feats[rows])
            r = train_decoder(None, data["proprio"][rows], targets=z, steps=decoder_steps, progress=False, seed=0)
            dec = r.model.eval()
            dec_info = {"decoder_val_mse": r.final.get("val_mse"), "decoder_target_var": r.final.get("target_var")}
        phase2 = time.perf_counter() - t2
        if dec_info:
            say(
                f"phase 2 done in {phase2:.0f} s: val MSE {dec_info['decoder_val_mse']:.4f} (latent variance "
                f"{dec_info['decoder_target_var']:.4f})"
            )
        t3 = time.perf_counter()
        final = validate(model, True) if val_sets else {}
        res.eval_seconds += time.perf_counter() - t3
        if final:
            res.val_curve.append(
                {"step": res.steps, "cpu_s": res.cpu_seconds, "wall_s": res.wall_seconds, "val": final, "final": True}
            )
            first_name, first = next(iter(final.items()))
            ratio = first.get("one_step_ratio", float("nan"))
            say(
                "validation: "
                + "; ".join(f"{n} one-step / identity {v['one_step_ratio']:.4f}" for n, v in final.items())
            )
            if not ratio < 1.0:
                warn(
                    f"the predictor does not beat the identity on validation ({first_name}: one-step / identity "
                    f"{ratio:.4f}); train longer or on more data"
                )
        else:
            warn("no validation recording: nothing checks that the predictor beats the identity (give --val)")
        meta = {
            "frameskip": k,
            "recipe": "jlaw train pusht --encoder keypoint (jlaw_gtsam.training.recipe)",
            "args": {**res.config, "encoder": enc_cfg, "predictor": pred_cfg, "decoder_steps": decoder_steps},
            "steps": res.steps,
            "train_cpu_seconds": res.cpu_seconds,
            "train_wall_seconds": res.wall_seconds,
            "phase2_seconds": phase2,
            "feature_cache_seconds": cache_s,
            **({"phase1b": phase1b} if phase1b else {}),
            "eval_seconds": res.eval_seconds,
            "stopped_early": res.stopped_early,
            "train_frames": n_frames,
            "train_episodes": n_eps,
            "train_recordings": [Path(p).name for p in recordings],
            **({"predictor_recordings": [Path(p).name for p in predictor_data]} if extra else {}),
            "val_recordings": [h["name"] for h in val_sets],
            "val": final,
            "curves": {"train": res.train_curve, "val": res.val_curve},
            **dec_info,
            **convention_meta(convention),
        }
        comps = {"encoder": model.encoder, "predictor": model.predictor}
        if dec is not None:
            comps["decoder"] = dec
        save_checkpoint(out, comps, meta=_finite(meta), frameskip=k)
        if plot:
            from jlaw_gtsam.pipelines.plots import plot_training_curves

            plot_training_curves(res.train_curve, res.val_curve, plot, title=f"jlaw train pusht -> {Path(out).name}")
            say(f"wrote {plot}")
    finally:
        torch.set_num_threads(old_threads)
        torch.set_flush_denormal(False)  # torch's default (it has no getter to restore a caller's own)
    return meta


def _summary(metrics: dict) -> dict:
    return {k: metrics.get(k) for k in VAL_KEYS if k in metrics}


def _finite(obj):
    """NaN / inf -> None, recursively (checkpoint meta is strict JSON)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


def train_loop_model(parts, z, ep_len, eps, n_train: int, frameskip: int, seed: int) -> tuple[LoopModel, dict]:
    """A loop-proposal model on 16-frame windows of the train episodes (state revisits as labels); its threshold
    by F1 on the val episodes' windows."""
    off = np.r_[0, np.cumsum(ep_len)[:-1]]
    episodes = {
        int(e): Episode(
            int(e),
            z[off[k] : off[k] + ep_len[k]],
            np.asarray(parts[k]["action"], float),
            None,
            np.asarray(parts[k]["state"], float),
        )
        for k, e in enumerate(eps)
    }
    train_w = make_windows(episodes, WINDOW_LENGTH, frameskip, 4 * frameskip, [int(e) for e in eps[:n_train]])
    val_w = make_windows(episodes, WINDOW_LENGTH, frameskip, 4 * frameskip, [int(e) for e in eps[n_train:]])
    if not train_w:
        raise JlawError(f"episodes too short for {WINDOW_LENGTH}-frame windows at frameskip {frameskip}")
    lm = fit_loop_model(*loop_pairs(train_w, seed=seed))
    vzi, vzj, vy = loop_pairs(val_w or train_w, seed=seed + 1)
    lm.threshold = choose_threshold(lm, vzi, vzj, vy)
    pred = lm.prob(vzi, vzj) >= lm.threshold
    tp = int(np.sum(pred & (vy > 0)))
    return lm, {
        "threshold": lm.threshold,
        "val_pairs": int(len(vy)),
        "val_precision": tp / max(1, int(pred.sum())),
        "val_recall": tp / max(1, int((vy > 0).sum())),
    }
