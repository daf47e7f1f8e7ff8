"""A two-frame latent for the frozen shipped encoder (docs/world_model.md, "Memory"): [z_t, z_t-lag] against z_t.

    python experiments/world_model_two_frame.py encode jlaw_gtsam/assets/pusht_ckpt Z/ train_a.h5 ... test_jab.h5
    python experiments/world_model_two_frame.py train Z/ --lag 5 --minutes 15 \
        --train train_a.h5 train_b.h5 train_s0.h5 train_s1.h5 --test test_goal.h5 test_jab.h5 -o lag5.json
    python experiments/world_model_two_frame.py shipped jlaw_gtsam/assets/pusht_ckpt Z/ --test test_jab.h5

A history-1 predictor P(z_t, a_t) sees positions only; the cheapest way to show it a velocity without a ternary
transition factor is a latent that carries an earlier frame, [z_t, z_t-lag] (an episode's first frames repeat
its first latent). ``encode`` stores the checkpoint's latents of every frame (OUT/<name>.npy); ``train`` fits a
fresh predictor of the recipe (ResMLP 3 x 512) on them by phase 1b (`fit_predictor`, batch 256, lr 3e-4, a CPU
budget), with ``--lag 0`` the baseline on z_t alone; ``shipped`` scores the checkpoint's own predictor, which
checks this scoring against `jlaw eval-model`. ``--rollout R`` trains on R-step open-loop rollouts (segments of
R + 1 frames; the recipe's 4), ``--init CKPT`` starts from a checkpoint's predictor instead of a fresh one.
Figures are those of `jlaw eval-model` on the z_t part only: the one-step and k-step ratios (k = 1, 4, 16) and
the block decoded from the k-step rollout against holding it (a ridge probe on z_t fitted on the first half of
the episodes, scored on the second, where the block moved > 10 units).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.eval.world_model import MOVED_THRESHOLD, fit_probe
from jlaw_gtsam.models.checkpoint import load_world_model
from jlaw_gtsam.models.predictor import build_predictor
from jlaw_gtsam.pipelines.pusht_train import RESMLP_PREDICTOR
from jlaw_gtsam.training.recipe import RecipeConfig, Segments, action_stats, fit_predictor

FRAMESKIP = 5


def load(path):
    with Recording.open(path, require=("action", "state")) as rec:
        state, action = rec.column("state").astype(np.float64), rec.column("action").astype(np.float32)
        return state, action, np.asarray(rec.ep_len, dtype=np.int64)


def lagged(x: np.ndarray, ep_len: np.ndarray, lag: int) -> np.ndarray:
    """Row t of x moved ``lag`` rows later inside each episode; an episode's first rows repeat its first."""
    local = np.concatenate([np.arange(n) for n in ep_len])
    return x[np.arange(len(x)) - np.minimum(local, lag)]


def two_frame(Z: np.ndarray, ep_len: np.ndarray, lag: int) -> np.ndarray:
    return Z if lag == 0 else np.c_[Z, lagged(Z, ep_len, lag)]


def score(pred, Z2: np.ndarray, D: int, state: np.ndarray, actions: np.ndarray, ep_len: np.ndarray) -> dict:
    """`jlaw eval-model`'s ratios and block-after-k on the first ``D`` latent dims of the rollout of ``pred``."""
    k = FRAMESKIP
    offs = np.r_[0, np.cumsum(ep_len)[:-1]]
    ep_of = np.repeat(np.arange(len(ep_len)), ep_len)
    half = len(ep_len) // 2
    zt = Z2[:, :D]
    probe, _ = fit_probe(zt[ep_of < half], state[ep_of < half, 2:4], ep_of[ep_of < half])
    out = {}
    for n in (1, 4, 16):
        span = k * n
        idx = np.concatenate([o + np.arange(m - span) for o, m in zip(offs, ep_len) if m > span])
        cur = torch.as_tensor(Z2[idx], dtype=torch.float32)
        with torch.no_grad():
            for h in range(n):
                a = np.concatenate([actions[idx + h * k + j] for j in range(k)], 1)
                cur = pred(cur, torch.as_tensor(a))
        cur = cur.numpy()
        end = zt[idx + span]
        out[f"rollout_ratio_{n}"] = float(((cur[:, :D] - end) ** 2).sum() / ((zt[idx] - end) ** 2).sum())
        sc = ep_of[idx] >= half
        b0, b1 = state[idx[sc], 2:4], state[idx[sc] + span, 2:4]
        moved = np.linalg.norm(b1 - b0, axis=1) > MOVED_THRESHOLD
        dec = probe(cur[sc][moved][:, :D].astype(np.float64))
        out[f"block_after_{n}"] = float(
            np.linalg.norm(dec - b1[moved], axis=1).mean() / np.linalg.norm(b0[moved] - b1[moved], axis=1).mean()
        )
    out["one_step_ratio"] = out["rollout_ratio_1"]
    return out


def latents_of(zdir: Path, rec: str) -> np.ndarray:
    path = zdir / (Path(rec).stem + ".npy")
    if not path.exists():
        raise SystemExit(f"{path} is missing: run `encode` for {rec} first")
    return np.load(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    enc = sub.add_parser("encode", help="store a checkpoint's latents of every frame")
    enc.add_argument("checkpoint")
    enc.add_argument("zdir")
    enc.add_argument("recordings", nargs="+", metavar="REC.h5")
    shp = sub.add_parser("shipped", help="score the checkpoint's own predictor (checks the scoring)")
    shp.add_argument("checkpoint")
    shp.add_argument("zdir")
    shp.add_argument("--test", nargs="+", required=True, metavar="REC.h5")
    trn = sub.add_parser("train", help="a fresh predictor on [z_t, z_t-lag]")
    trn.add_argument("zdir")
    trn.add_argument("--lag", type=int, default=5, help="raw steps back (0: z_t alone, the baseline)")
    trn.add_argument("--minutes", type=float, default=15.0, help="CPU minutes of phase 1b (default 15)")
    trn.add_argument("--batch", type=int, default=256)
    trn.add_argument("--lr", type=float, default=3e-4)
    trn.add_argument("--rollout", type=int, default=4, help="open-loop steps of the loss (default 4, the recipe's)")
    trn.add_argument("--init", metavar="CKPT", help="start from this checkpoint's predictor (needs --lag 0)")
    trn.add_argument("--train", nargs="+", required=True, metavar="REC.h5")
    trn.add_argument("--test", nargs="+", required=True, metavar="REC.h5")
    trn.add_argument("-o", "--output", required=True, metavar="OUT.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.mode == "encode":
        wm = load_world_model(args.checkpoint)
        zdir = Path(args.zdir)
        zdir.mkdir(parents=True, exist_ok=True)
        for rec in args.recordings:
            t0 = time.time()
            with Recording.open(rec, require=("pixels",)) as r:
                pixels = r.column("pixels")
            Z = wm.encode(pixels, batch_size=512).astype(np.float32)
            np.save(zdir / (Path(rec).stem + ".npy"), Z)
            print(f"{rec}: {Z.shape} in {time.time() - t0:.0f} s", flush=True)
        return 0
    zdir = Path(args.zdir)
    if args.mode == "shipped":
        pred = load_world_model(args.checkpoint).predictor.float().eval()
        res = {}
        for rec in args.test:
            s, a, n = load(rec)
            Z = latents_of(zdir, rec)
            res[Path(rec).stem] = score(pred, Z, Z.shape[1], s, a, n)
        print(json.dumps(res))
        return 0
    if args.lag < 0 or args.rollout < 1:
        raise SystemExit(f"--lag must be >= 0 and --rollout >= 1, got {args.lag} and {args.rollout}")
    if args.init and args.lag:
        raise SystemExit("--init takes a checkpoint's predictor, which reads z_t alone: use --lag 0")
    train = [load(p) for p in args.train]
    state = np.concatenate([t[0] for t in train])
    actions = np.concatenate([t[1] for t in train])
    ep_len = np.concatenate([t[2] for t in train])
    Z = np.concatenate([latents_of(zdir, p) for p in args.train])
    D = Z.shape[1]
    Z2 = two_frame(Z, ep_len, args.lag).astype(np.float32)
    L = args.rollout + 1
    seg = Segments(np.zeros((len(Z2), 1, 1, 3), np.uint8), actions, ep_len, L, FRAMESKIP, state)
    torch.manual_seed(0)
    if args.init:
        pred = load_world_model(args.init).predictor.float()
    else:
        cfg = {**RESMLP_PREDICTOR, "latent_dim": Z2.shape[1], "action_dim": actions.shape[1] * FRAMESKIP}
        pred = build_predictor(cfg)
        pred.set_action_stats(*action_stats(actions, FRAMESKIP))
    t0 = time.process_time()
    recipe = RecipeConfig(
        predictor_minutes=args.minutes,
        predictor_segments=args.batch,
        predictor_lr=args.lr,
        seg_len=L,
        rollout=args.rollout,
        predictor_starts="all",  # this study's runs: rollouts from every frame, the predictor itself refined
        predictor_substeps=False,
    )
    info = fit_predictor(SimpleNamespace(predictor=pred), seg, Z2, recipe, progress=False)
    pred.eval()
    run = {
        "lag": args.lag,
        "minutes": args.minutes,
        "batch": args.batch,
        "lr": args.lr,
        "rollout": args.rollout,
        "init": args.init,
        "steps": info["steps"],
        "cpu_seconds": time.process_time() - t0,
        "test": {},
    }
    for rec in args.test:
        s, a, n = load(rec)
        run["test"][Path(rec).stem] = score(pred, two_frame(latents_of(zdir, rec), n, args.lag), D, s, a, n)
    print(json.dumps(run), flush=True)
    with open(args.output, "w") as f:
        json.dump(run, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
