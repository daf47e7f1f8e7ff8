"""`jlaw train pusht`: Phase 1 (JEPA + SIGReg) and Phase 2 (proprio decoder) on a recording's train episodes."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.actions import contradiction, convention_meta, recording_convention
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.data.windows import Episode, split_episodes
from jlaw_gtsam.models.checkpoint import save_checkpoint
from jlaw_gtsam.models.encoder import encode, resize_frames
from jlaw_gtsam.models.loops import LoopModel, choose_threshold, fit_loop_model
from jlaw_gtsam.models.world_model import build_world_model
from jlaw_gtsam.pipelines.places import loop_pairs
from jlaw_gtsam.pipelines.pusht import WINDOW_LENGTH, make_windows
from jlaw_gtsam.training.decoder import train_decoder
from jlaw_gtsam.training.jepa import TrainConfig, evaluate_jepa, train_jepa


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
