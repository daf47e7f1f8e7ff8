"""The diagnostic table of docs/world_model.md ("What carries it"): which image features carry the block's angle.

    python experiments/world_model_angle.py REC.h5 [REC.h5 ...] -o docs/results/world-model/angle-diagnostic.json

For each recording (made by `jlaw record pusht`; the doc used test_goal.h5 and val_spline.h5, 3,000 frames each)
ridge probes are fitted on the first half of the episodes and scored (R²) on the second half, from
(1) the centroid and central moments up to order 1, 2 and 3 of the block's pixels (its two colours) and
(2) the third central moments of the shipped encoder's soft heatmaps. Takes about a minute.
"""

from __future__ import annotations

import argparse
import json

import h5py
import numpy as np
import torch

from jlaw_gtsam.eval.world_model import fit_probe, r2_score
from jlaw_gtsam.models import load_world_model
from jlaw_gtsam.models.encoder import mass_moments
from jlaw_gtsam.pipelines.pusht import DEFAULT_CHECKPOINT

BLOCK_COLOURS = ((143, 163, 184), (119, 136, 153))  # gym-pusht's block fill and outline (RGB)
ORDERS = {"order 1": slice(0, 2), "order <= 2": slice(0, 5), "order <= 3": slice(0, 9)}


def probes(X, state, ep) -> dict:
    half = ep < np.median(np.unique(ep))
    targets = {"origin": state[:, 2:4], "angle": np.c_[np.cos(state[:, 4]), np.sin(state[:, 4])]}
    out = {}
    for name, Y in targets.items():
        predict, _ = fit_probe(X[half], Y[half], ep[half])
        out[name] = r2_score(predict(X[~half]), Y[~half])
    return out


def block_moments(px: np.ndarray) -> np.ndarray:
    d = np.min([np.abs(px.astype(np.int32) - np.array(c)).sum(-1) for c in BLOCK_COLOURS], 0)
    mask = (d < 40).astype(np.float64)
    p = mask / np.maximum(mask.sum((1, 2), keepdims=True), 1.0)
    return mass_moments(torch.as_tensor(p)[:, None]).numpy()


def heatmap_third_moments(enc, px: np.ndarray) -> np.ndarray:
    feats = []
    with torch.no_grad():
        for i in range(0, len(px), 256):
            logits = enc.heat(enc.convs(enc.preprocess(px[i : i + 256])))
            B, K, H, W = logits.shape
            soft = logits[:, enc.n_sharp :].reshape(B, K - enc.n_sharp, -1)
            p = torch.softmax(soft * enc.softargmax.log_temp.exp(), -1).reshape(B, K - enc.n_sharp, H, W)
            feats.append(mass_moments(p.double()).reshape(B, K - enc.n_sharp, 9)[:, :, 5:].flatten(1).numpy())
    return np.concatenate(feats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--frames", type=int, default=3000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    enc = load_world_model(DEFAULT_CHECKPOINT).encoder
    res = []
    for path in args.recordings:
        with h5py.File(path) as f:
            px, st, ep = f["pixels"][: args.frames], f["state"][: args.frames], f["episode_idx"][: args.frames]
        M = block_moments(px)
        row = {"recording": str(path), "frames": int(len(px))}
        row |= {name: probes(M[:, sl], st, ep) for name, sl in ORDERS.items()}
        row["shipped encoder soft heatmaps, third moments"] = probes(heatmap_third_moments(enc, px), st, ep)
        res.append(row)
        print(json.dumps(row))
    with open(args.output, "w") as f:
        json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
