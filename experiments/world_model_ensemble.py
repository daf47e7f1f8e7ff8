"""Several checkpoints' predictors on one frozen encoder, averaged into one checkpoint (an EnsemblePredictor).

    python experiments/world_model_ensemble.py --checkpoint jlaw_gtsam/assets/pusht_ckpt \
        --members jlaw_gtsam/assets/pusht_ckpt refit_a refit_b -o ensemble_ckpt
    jlaw eval-model test_goal.h5 test_jab.h5 --checkpoint ensemble_ckpt --json out.json

The members are checkpoints whose encoders are ``--checkpoint``'s byte for byte (the refit script's outputs:
experiments/world_model_refit_predictor.py); a member on another encoder predicts in another latent space, so
it is refused. The output keeps ``--checkpoint``'s encoder, decoder and meta, adds ``ensemble`` (the members'
paths, weights and refit records) to the meta, and replaces the predictor by their weighted mean
(``--weights``, default equal), which `jlaw eval-model` and the factor graph use as any other predictor.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
from jlaw_gtsam.models.checkpoint import state_digest as encoder_digest
from jlaw_gtsam.models.predictor import EnsemblePredictor


def ensemble_checkpoint(base: str, members: list[str], weights: list[float] | None, output: str) -> Path:
    """Writes ``output``: ``base``'s components with the predictor replaced by the mean of ``members``'."""
    ck = load_checkpoint(base)
    want = encoder_digest(ck["encoder"])
    preds, records = [], []
    for path in members:
        m = ck if Path(path).resolve() == Path(base).resolve() else load_checkpoint(path)
        got = encoder_digest(m["encoder"])
        if got != want:
            raise JlawError(f"{path}: its encoder ({got}) is not {base}'s ({want}); members must share the encoder")
        if m.frameskip != ck.frameskip:
            raise JlawError(f"{path}: frameskip {m.frameskip}, {base} has {ck.frameskip}")
        preds.append(m["predictor"])
        records.append({"path": str(path), "refit": {k: v for k, v in m.meta.get("refit", {}).items() if k != "curve"}})
    pred = EnsemblePredictor(preds, weights)
    for rec, w in zip(records, pred.weights):
        rec["weight"] = w
    comps = {**ck.components, "predictor": pred}
    return save_checkpoint(output, comps, meta={**ck.meta, "ensemble": records}, frameskip=ck.frameskip)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="the checkpoint whose encoder, decoder and meta are kept")
    ap.add_argument("--members", nargs="+", required=True, metavar="CKPT", help="checkpoints on that same encoder")
    ap.add_argument("--weights", nargs="+", type=float, help="one positive weight per member (default equal)")
    ap.add_argument("-o", "--output", required=True, help="checkpoint directory to write")
    args = ap.parse_args(argv)
    try:
        out = ensemble_checkpoint(args.checkpoint, args.members, args.weights, args.output)
    except JlawError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({len(args.members)} members)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
