"""How well h(x) of a `jlaw train tum` checkpoint transfers to sequences of the room it never saw.

    python benchmarks/h_transfer.py --checkpoint CKPT --fit SEQ_DIR... --test SEQ_DIR... [--json OUT.json]

Encodes every sequence with the checkpoint's frozen encoder, fits h (the same MLP and settings as `jlaw train
tum`, 12 pose features) on the ``--fit`` sequences' ground-truth poses and embeddings, and prints, on the
``--test`` sequences: h's RMS over all dimensions, the RMS of predicting the fit embeddings' mean, and both
against the fit embeddings' std (the ratio issue 42 asks to be <= 0.5). docs/sequences.md, "h(x) transfer",
was measured with it (fit = the sequences Phase 1 trained on).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--fit", nargs="+", required=True, metavar="SEQ_DIR")
    p.add_argument("--test", nargs="+", required=True, metavar="SEQ_DIR")
    p.add_argument("--decoder-steps", type=int, default=3000)
    p.add_argument("--json", metavar="OUT.json")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    from jlaw_gtsam.data.sequence import load_sequence
    from jlaw_gtsam.models.encoder import encode
    from jlaw_gtsam.models.networks import PoseFeatureDecoder, pose_features
    from jlaw_gtsam.pipelines.sequence import load_sequence_model
    from jlaw_gtsam.training.decoder import train_decoder

    model = load_sequence_model(a.checkpoint)

    def embed(dirs):
        out = []
        for d in dirs:
            s = load_sequence(d, require_odometry=False, require_groundtruth=True)
            out.append((s.name, s.groundtruth, encode(model.encoder, s.frames(model.image_size)).astype(float)))
        return out

    fit, test = embed(a.fit), embed(a.test)
    P = np.concatenate([g for _, g, _ in fit])
    Zf = np.concatenate([z for _, _, z in fit])
    std = float(Zf.std(axis=0).mean())
    hidden = int(model.meta.get("config", {}).get("decoder_hidden", 128))
    h = (
        train_decoder(
            None,
            pose_features(torch.as_tensor(P)).numpy(),
            targets=Zf,
            steps=a.decoder_steps,
            hidden=hidden,
            progress=False,
            val_fraction=0.0,
            device="cpu",
        )
        .model.double()
        .eval()
    )
    rows = []
    for name, g, z in test:
        with torch.no_grad():
            pred = PoseFeatureDecoder(h)(torch.as_tensor(g)).numpy()
        rows.append(
            {
                "sequence": name,
                "h_rms": float(np.sqrt(np.mean((pred - z) ** 2))),
                "mean_rms": float(np.sqrt(np.mean((Zf.mean(axis=0) - z) ** 2))),
                "own_std": float(z.std(axis=0).mean()),
            }
        )
    allr = np.sqrt(np.mean([r["h_rms"] ** 2 for r in rows]))
    allm = np.sqrt(np.mean([r["mean_rms"] ** 2 for r in rows]))
    print(f"fit embeddings' std {std:.3f} ({len(fit)} sequences, {len(P)} frames)")
    print(f"{'sequence':<20} {'h RMS':>8} {'mean RMS':>9} {'own std':>8}")
    for r in rows:
        print(f"{r['sequence']:<20} {r['h_rms']:8.3f} {r['mean_rms']:9.3f} {r['own_std']:8.3f}")
    print(f"all test: h RMS {allr:.3f} = {allr / std:.2f} x std; ", end="")
    print(f"predicting the mean {allm:.3f} = {allm / std:.2f} x std")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"fit_std": std, "rows": rows, "h_rms": float(allr), "mean_rms": float(allm)}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
