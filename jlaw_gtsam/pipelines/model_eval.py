"""`jlaw eval-model`: a checkpoint's world model scored on PushT recordings (`jlaw_gtsam.eval.world_model`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.eval.world_model import MOVED_THRESHOLD, evaluate_world_model
from jlaw_gtsam.models.checkpoint import load_checkpoint
from jlaw_gtsam.pipelines.pusht import DEFAULT_CHECKPOINT


def evaluate_checkpoint(
    recordings: Sequence[str | Path],
    checkpoint: str | Path | None = None,
    *,
    moved_threshold: float = MOVED_THRESHOLD,
    steps: Sequence[int] = (1, 4, 16),
    threads: int = 1,
    say: Callable[[str], None] | None = None,
) -> list[dict]:
    """One result dict (`evaluate_world_model`, with ``checkpoint`` added) per recording.

    Every recording must hold pixels, actions and the PushT state (probes and block rows), and at least 2
    episodes with a model step in them; the checkpoint's decoder h(s), when it has one, is scored too.
    """
    say = say or (lambda m: None)
    path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    for rec in recordings:
        if not Path(rec).is_file():
            raise JlawError(f"no recording {rec}")
    old = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        ck = load_checkpoint(path)
        model = ck.world_model()
        decoder = ck.components.get("decoder")
        out = []
        for rec in recordings:
            with Recording.open(rec, require=("pixels", "action", "state")) as r:
                res = evaluate_world_model(
                    model, r, decoder=decoder, moved_threshold=moved_threshold, steps=steps, require_state=True
                )
            res["checkpoint"] = str(path)
            say(f"{Path(rec).name}: {res['episodes']} episodes, {res['frames']} frames")
            out.append(res)
    finally:
        torch.set_num_threads(old)
    return out


__all__ = ["evaluate_checkpoint"]
