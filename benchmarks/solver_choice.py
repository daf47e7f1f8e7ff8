"""``linear_solver="auto"`` on the graphs the pipelines build: each solver's LM iteration and auto's pick.

    python benchmarks/solver_choice.py [--scene SEQ_DIR --checkpoint SE3_CKPT] [--recording REC.h5]
                                       [--json OUT.json]

SE(3) (`jlaw smooth SEQ`): the whole trajectory graph at its initial values
(the batch solve, and the graph of the online finish), and the pose and latent
blocks of alternating's first round. PushT (`jlaw smooth REC.h5`, the tables):
a 16-frame window and a whole episode (``--window all``) of the recording
with the shipped checkpoint (observations, transitions, state revisit loops).
Prints one row per graph (`jlaw_gtsam.bench.choice`).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

import numpy as np
import torch

from jlaw_gtsam.bench.choice import format_cases, time_choice


def se3_cases(scene: str, checkpoint: str) -> list:
    from jlaw_gtsam.data.sequence import load_sequence
    from jlaw_gtsam.pipelines import sequence as S
    from jlaw_gtsam.solvers.alternating import BlockSplit
    from jlaw_gtsam.solvers.lm import LMParams, optimize

    model = S.load_sequence_model(checkpoint)
    opts = S.SequenceOptions().validate()
    seq = load_sequence(scene)
    fg = S.FrameGraph(S.prepare(seq, model, opts), model, opts)
    graph, init = fg.whole()
    n = fg.n
    out = [time_choice(f"SE(3) trajectory, {n} frames (batch / online finish)", graph, init)]
    split = BlockSplit(graph)
    w = np.ones(len(split.couplings))
    pose_g = split.pose_block(init, w)
    out.append(time_choice(f"SE(3) pose block, {n} frames", pose_g, init))
    after, _ = optimize(pose_g, init, LMParams(), allow_unused=True)
    out.append(time_choice(f"SE(3) latent block, {n} frames", split.latent_block(after, w), after))
    return out


def pusht_cases(recording: str) -> list:
    from jlaw_gtsam.factors.build import build_graph
    from jlaw_gtsam.pipelines.pusht import (
        load_episodes,
        load_model,
        pusht_weights,
        pusht_window,
        transition_residual_sigma,
    )

    model = load_model()
    eps = load_episodes(recording, model, episodes=[0])
    ep = eps[0]
    out = []
    frames = (len(ep.action) - 1) // model.frameskip + 1
    for label, length in (("PushT window, 16 frames", 16), (f"PushT whole episode, {frames} frames", frames)):
        w = pusht_window(ep, 0, length, model.frameskip)
        H = len(w.targets)
        sigma = transition_residual_sigma(model, [w])
        built = build_graph(
            steps=H,
            predictor=model.predictor,
            targets=w.targets,
            observed=np.ones(H, bool),
            actions=w.actions,
            latent_loops=list(w.revisits or []),
            weights=pusht_weights(0.5 * sigma, sigma),
        )
        out.append(time_choice(label, built.graph, built.initial))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene")
    ap.add_argument("--checkpoint")
    ap.add_argument("--recording")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cases = []
    if a.scene:
        cases += se3_cases(a.scene, a.checkpoint)
    if a.recording:
        cases += pusht_cases(a.recording)
    if not cases:
        ap.error("give --scene and --checkpoint, or --recording")
    print(format_cases(cases))
    for c in cases:
        print(f"- {c.kind}: {c.why or c.picked}; auto's first iteration {c.first_iteration_s:.3f} s {c.note}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump([asdict(c) | {"ratio": c.ratio} for c in cases], f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
