"""Phase 1b again on a checkpoint's frozen encoder: the predictor-side levers of docs/world_model.md, isolated.

    python experiments/world_model_refit_predictor.py --checkpoint jlaw_gtsam/assets/pusht_ckpt \
        --train train_a.h5 train_b.h5 train_s0.h5 train_s1.h5 --latents Z_train.npy \
        --minutes 15 --rollout 16 --long-weight 0.25 --fresh -o refit_ckpt
    jlaw eval-model test_goal.h5 test_jab.h5 val_spline.h5 val_train.h5 --checkpoint refit_ckpt --json out.json

A recipe run changes phase 1 and phase 1b together, so a phase-1b lever is confounded with the encoder it ran
on (and with phase 1's step count on a loaded machine). Here the encoder, the mass maps and h(proprio) are the
checkpoint's, byte for byte; only the predictor is trained again, by the recipe's own phase 1b
(`jlaw_gtsam.training.recipe.fit_predictor`) on the encoder's latents of every training frame, either from the
checkpoint's predictor (a fine-tune, the default) or from a fresh one of the same architecture (``--fresh``,
seeded by ``--seed``). ``--latents`` caches the latents (N, D) as .npy: the first run writes it, later runs on the
same checkpoint and recordings (the row count and the checkpoint's encoder digest are checked) read it, which
saves the ~2 CPU minutes of encoding. The output is a checkpoint directory that `jlaw eval-model` scores as it
scores the shipped one; its meta keeps the source's and adds ``refit`` (the flags, steps and CPU seconds).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
from jlaw_gtsam.models.encoder import encode
from jlaw_gtsam.models.predictor import build_predictor
from jlaw_gtsam.training.recipe import RecipeConfig, Segments, action_stats, fit_predictor

STATE_DIMS = 6  # agent x, y, block x, y, cos, sin of the block angle


def state_features(state: np.ndarray) -> np.ndarray:
    return np.c_[state[:, :4], np.cos(state[:, 4]), np.sin(state[:, 4])]


def block_frame(points: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """(..., K, 2) points in the frame of the block whose (x, y, cos, sin) are ``s[..., 2:6]``."""
    c, sn = s[..., 4:5], s[..., 5:6]
    norm = torch.sqrt(c * c + sn * sn).clamp_min(1e-6)
    c, sn = (c / norm).unsqueeze(-1), (sn / norm).unsqueeze(-1)
    d = points - s[..., None, 2:4]
    return torch.cat([c * d[..., :1] + sn * d[..., 1:], -sn * d[..., :1] + c * d[..., 1:]], -1)


class LatentContactPredictor(torch.nn.Module):
    """``--contact``: the predictor given, beside (z, a), the agent and the action's targets in the block's frame,
    read from z by a fixed linear probe of the state (fitted on the training frames' recorded state): the
    geometry contact depends on, which an MLP on the latent must otherwise learn to compute. Started from the
    checkpoint's predictor with zero weights on the new inputs, it is that predictor at step 0."""

    history = 1

    def __init__(self, inner, W: np.ndarray, b: np.ndarray, n_raw: int):
        super().__init__()
        self.inner, self.n_raw = inner, int(n_raw)
        self.latent_dim, self.action_dim = inner.latent_dim, self.n_raw
        self.register_buffer("W", torch.as_tensor(np.asarray(W, np.float32)))
        self.register_buffer("b", torch.as_tensor(np.asarray(b, np.float32)))
        self.register_buffer("e_mean", torch.zeros(2 + self.n_raw))
        self.register_buffer("e_std", torch.ones(2 + self.n_raw))

    def extra(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        s = z @ self.W.to(z.dtype) + self.b.to(z.dtype)
        pts = torch.cat([s[..., None, 0:2], a.reshape(*a.shape[:-1], -1, 2)], -2)
        return block_frame(pts, s).flatten(-2)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        a = a.to(z.dtype)
        e = (self.extra(z, a) - self.e_mean.to(z.dtype)) / self.e_std.to(z.dtype)
        return self.inner(z, torch.cat([a, e], -1))


def contact_predictor(base, z: np.ndarray, state: np.ndarray, actions: np.ndarray, ep_len, k: int, fresh: bool):
    """A `LatentContactPredictor` around a copy of ``base`` widened by the extra inputs (zero weights on them
    unless ``fresh``), its probe fitted by ridge on every training frame."""
    f = state_features(state)
    X = np.c_[z.astype(np.float64), np.ones(len(z))]
    beta = np.linalg.solve(X.T @ X + 1e-3 * np.eye(X.shape[1]), X.T @ f)
    W, b = beta[:-1], beta[-1]
    rms = np.sqrt(((X @ beta - f) ** 2).mean(0))
    print("contact probe RMS on training frames (agent x, y, block x, y, cos, sin):", np.round(rms, 3), flush=True)
    cfg = {k_: v for k_, v in base.config().items() if k_ not in ("action_mean", "action_std")}
    n_raw, n_extra = base.action_dim, 2 + base.action_dim
    inner = build_predictor({**cfg, "action_dim": n_raw + n_extra})
    if not fresh:
        sd = base.state_dict()
        w_in = torch.zeros(inner.inp.weight.shape)
        w_in[:, : sd["inp.weight"].shape[1]] = sd["inp.weight"]  # [z, a] first, then the extra inputs
        sd["inp.weight"] = w_in
        inner.load_state_dict(sd)
    mean, std = base.action_norm.mean.double().numpy(), base.action_norm.std.double().numpy()
    inner.set_action_stats(np.r_[mean, np.zeros(n_extra)], np.r_[std, np.ones(n_extra)])
    pred = LatentContactPredictor(inner, W, b, n_raw)
    offs = np.r_[0, np.cumsum(ep_len)[:-1]]
    rows = np.concatenate([o + np.arange(n - k) for o, n in zip(offs, ep_len) if n > k])
    acts = np.concatenate([actions[rows + j] for j in range(k)], 1)
    with torch.no_grad():
        e = pred.extra(torch.as_tensor(z[rows]), torch.as_tensor(acts)).numpy()
    pred.e_mean.copy_(torch.as_tensor(e.mean(0)))
    pred.e_std.copy_(torch.as_tensor(e.std(0) + 1e-6))
    return pred


def load(paths):
    pixels, actions, ep_len, state = [], [], [], []
    for p in paths:
        with Recording.open(p, require=("pixels", "action", "state")) as rec:
            pixels.append(rec.column("pixels"))
            actions.append(np.nan_to_num(rec.column("action").astype(np.float32)))
            state.append(rec.column("state").astype(np.float64))
            ep_len.append(np.asarray(rec.ep_len, dtype=np.int64))
    return np.concatenate(pixels), np.concatenate(actions), np.concatenate(ep_len), np.concatenate(state)


def encoder_digest(encoder: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, t in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def latents_for(encoder, pixels: np.ndarray, cache: Path | None, digest: str) -> tuple[np.ndarray, float]:
    if cache is not None and cache.exists():
        z = np.load(cache)
        tag = json.loads(cache.with_suffix(".json").read_text())
        if z.shape[0] == len(pixels) and tag.get("encoder") == digest:
            return z, 0.0
        raise SystemExit(f"{cache}: cached for another encoder or recording set ({tag}, {z.shape[0]} rows); remove it")
    c0 = time.process_time()
    z = encode(encoder, pixels).astype(np.float32)
    cpu = time.process_time() - c0
    if cache is not None:
        np.save(cache, z)
        cache.with_suffix(".json").write_text(json.dumps({"encoder": digest, "rows": len(z)}))
    return z, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="source checkpoint directory (its encoder stays frozen)")
    ap.add_argument("--train", nargs="+", required=True, metavar="REC.h5")
    ap.add_argument("--latents", type=Path, help="cache of the training latents (.npy; written when missing)")
    ap.add_argument("--minutes", type=float, default=15.0, help="phase 1b CPU minutes (default 15)")
    ap.add_argument("--batch", type=int, default=256, help="segments per step (default 256)")
    ap.add_argument("--lr", type=float, default=3e-4, help="peak lr (default 3e-4)")
    ap.add_argument("--rollout", type=int, default=4, help="phase 1b's horizon (default 4)")
    ap.add_argument("--long-weight", type=float, default=1.0, help="weight of horizons beyond 4 (default 1)")
    ap.add_argument("--fresh", action="store_true", help="a fresh predictor instead of the checkpoint's")
    ap.add_argument("--seed", type=int, default=1, help="batches (and a fresh predictor's initialisation)")
    ap.add_argument("--contact", action="store_true", help="block-frame contact inputs (LatentContactPredictor)")
    ap.add_argument("--eval", nargs="*", default=[], metavar="REC.h5", help="score on these (evaluate_world_model)")
    ap.add_argument("--json", type=Path, help="write the refit's record and the scores here")
    ap.add_argument("-o", "--output", help="checkpoint directory to write (not with --contact)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the recipe does
    ck = load_checkpoint(args.checkpoint)
    k = ck.frameskip
    pixels, actions, ep_len, state = load(args.train)
    digest = encoder_digest(ck["encoder"])
    z, enc_cpu = latents_for(ck["encoder"], pixels, args.latents, digest)
    print(f"{len(z)} latents ({enc_cpu:.0f} CPU-s to encode)", flush=True)
    del pixels  # phase 1b reads the latents only; Segments needs a row count
    rows = np.zeros((len(z), 1, 1, 3), np.uint8)
    seg = Segments(rows, actions, ep_len, 5, k, state)
    if args.contact:
        torch.manual_seed(args.seed)
        pred = contact_predictor(ck["predictor"], z, state, actions, ep_len, k, args.fresh)
    elif args.fresh:
        torch.manual_seed(args.seed)
        cfg = {k_: v for k_, v in ck["predictor"].config().items() if k_ not in ("action_mean", "action_std")}
        pred = build_predictor(cfg)
        pred.set_action_stats(*action_stats(actions, k))
    else:
        pred = ck["predictor"]
    cfg = RecipeConfig(
        seed=args.seed,
        predictor_minutes=args.minutes,
        predictor_segments=args.batch,
        predictor_lr=args.lr,
        predictor_rollout=args.rollout,
        predictor_long_weight=args.long_weight,
    )
    info = fit_predictor(SimpleNamespace(predictor=pred), seg, z, cfg, progress=False, say=print)
    comps = {**ck.components, "predictor": pred.eval()}
    refit = {
        "source": str(args.checkpoint),
        "encoder_digest": digest,
        "fresh": args.fresh,
        "train_recordings": [Path(p).name for p in args.train],
        **{k_: v for k_, v in vars(args).items() if k_ in ("minutes", "batch", "lr", "rollout", "long_weight", "seed")},
        **{k_: v for k_, v in info.items() if k_ != "curve"},
        "encode_cpu_seconds": enc_cpu,
        "curve": info["curve"],
    }
    refit["contact"] = args.contact
    if args.output and not args.contact:  # the contact wrapper is research code: no checkpoint kind of its own
        save_checkpoint(args.output, comps, meta={**ck.meta, "refit": refit}, frameskip=k)
    print(json.dumps({k_: v for k_, v in refit.items() if k_ != "curve"}), flush=True)
    scores = {}
    if args.eval:
        from jlaw_gtsam.eval.world_model import evaluate_world_model
        from jlaw_gtsam.models.world_model import WorldModel

        model = WorldModel(ck["encoder"], pred, frameskip=k).eval()
        decoder = ck.components.get("decoder")
        for path in args.eval:
            with Recording.open(path, require=("pixels", "action", "state")) as r:
                res = evaluate_world_model(model, r, decoder=decoder, require_state=True)
            keys = ("one_step_ratio", "rollout_ratio_16", "probe_r2_block_xy", "block_after_16")
            scores[Path(path).name] = res
            print(Path(path).name, {k_: round(float(res[k_]), 4) for k_ in keys}, flush=True)
    if args.json:
        args.json.write_text(json.dumps({"refit": refit, "scores": scores}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
