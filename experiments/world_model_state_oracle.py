"""The state oracle of docs/world_model.md ("How far the predictor can go"): the recipe's predictor on the TRUE state.

    python experiments/world_model_state_oracle.py --train train_a.h5 train_b.h5 train_s0.h5 train_s1.h5 \
        --test test_goal.h5 test_jab.h5 --minutes 3 6 12 -o docs/results/world-model/state-oracle.json

The latent is replaced by the recorded state (agent x, y, block x, y, cos and sin of the block angle, each
z-scored on the training frames), and the predictor of the recipe (`ResMLPPredictor`, 3 x 512) is trained on it
by phase 1b of the recipe (`jlaw_gtsam.training.recipe.fit_predictor`: the 1..4-step rollout loss on segments
of 5 frames, frameskip 5) for each CPU budget in ``--minutes``. On each test recording it reports the one-step
error against the identity and the block position after a 16-step open-loop rollout against holding it still
(where it moved more than 10 units), as `jlaw eval-model` defines them. An encoder cannot give the predictor
more than the state, so these figures bound what a history-1 predictor of this size and budget can reach.

``--memory`` adds what a history-1 predictor cannot see to the oracle's latent, to ask whether contact needs it:
"velocity" the agent's recorded velocity (proprio vx, vy), "prev1" / "prev5" the state features of the frame 1 /
5 raw steps earlier (a two-frame latent; an episode's first frames repeat its first state). The predictor then
predicts those dims too, and every figure is still scored on the six state dims only. ``--hidden`` / ``--depth``
change the predictor's size (capacity at the same CPU budget). ``--rollout R`` trains on 1..R-step rollouts
(segments of R + 1 frames; phase 1b's ``predictor_rollout``), ``--push-weight W`` draws segments where the block
moves W times as often (the recipe's ``push_weight``). The budget is CPU time, so a run on a loaded
machine makes fewer steps in it: compare runs made side by side (the JSON records the steps).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import torch

from jlaw_gtsam.models.predictor import build_predictor
from jlaw_gtsam.pipelines.pusht_train import RESMLP_PREDICTOR
from jlaw_gtsam.training.recipe import RecipeConfig, Segments, action_stats, fit_predictor

FRAMESKIP, HORIZON, MOVED = 5, 16, 10.0
MEMORY = ("none", "velocity", "prev1", "prev5")
STATE_DIMS = 6
BLOCK_FRAME_SCALE = 50.0  # world units (the arena is 512 wide): block-frame inputs and outputs of order one


def block_frame(points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """(..., K, 2) points in the frame of the block whose (x, y, cos, sin) are ``state[..., 2:6]``."""
    c, s = state[..., 4:5], state[..., 5:6]
    norm = torch.sqrt(c * c + s * s).clamp_min(1e-6)
    c, s = (c / norm).unsqueeze(-1), (s / norm).unsqueeze(-1)
    d = points - state[..., None, 2:4]
    return torch.cat([c * d[..., :1] + s * d[..., 1:], -s * d[..., :1] + c * d[..., 1:]], -1)


class ContactPredictor(torch.nn.Module):
    """The recipe's predictor given, beside the state, where the agent and the action's targets lie in the block's
    frame (``--contact``): the geometry contact depends on, which an MLP on absolute coordinates must otherwise
    learn to compute (a rotation is a product of its inputs). Only the first ``STATE_DIMS`` dims are state."""

    def __init__(self, inner, mean: np.ndarray, std: np.ndarray, extra_mean: np.ndarray, extra_std: np.ndarray):
        super().__init__()
        self.inner = inner
        for name, v in (("mean", mean), ("std", std), ("extra_mean", extra_mean), ("extra_std", extra_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(v, np.float32)))

    def extra(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        s = z[..., :STATE_DIMS] * self.std[:STATE_DIMS] + self.mean[:STATE_DIMS]
        pts = torch.cat([s[..., None, 0:2], a.reshape(*a.shape[:-1], -1, 2)], -2)
        return block_frame(pts, s).flatten(-2)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        a = a.to(z.dtype)
        e = (self.extra(z, a) - self.extra_mean) / self.extra_std
        return self.inner(z, torch.cat([a, e], -1))


class BlockFramePredictor(torch.nn.Module):
    """A predictor equivariant in the block's frame (``--equivariant``): an MLP sees only where the agent and the
    five action targets lie in the block's frame (scaled by ``BLOCK_FRAME_SCALE``) and predicts the agent's and the
    block's displacement and the block's turn in that frame; they are rotated back into the world. Contact is then
    one function for every pose of the block instead of one to learn at each pose (walls, which break the
    symmetry, are not seen unless ``absolute``: then the MLP also sees the z-scored state itself, which breaks the
    symmetry where the data need it). The last layer starts at zero, so the predictor starts as the identity."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, n_raw: int, hidden: int, depth: int, absolute: bool = False):
        super().__init__()
        self.absolute = bool(absolute)
        for name, v in (("mean", mean), ("std", std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(v[:STATE_DIMS], np.float32)))
        layers, width = [], 2 * (1 + n_raw // 2) + (STATE_DIMS if absolute else 0)
        for _ in range(depth):
            layers += [torch.nn.Linear(width, hidden), torch.nn.GELU()]
            width = hidden
        self.mlp = torch.nn.Sequential(*layers, torch.nn.Linear(width, 5))
        torch.nn.init.zeros_(self.mlp[-1].weight)
        torch.nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        s = z[..., :STATE_DIMS] * self.std + self.mean
        pts = torch.cat([s[..., None, 0:2], a.to(z.dtype).reshape(*a.shape[:-1], -1, 2)], -2)
        x = block_frame(pts, s).flatten(-2) / BLOCK_FRAME_SCALE
        if self.absolute:
            x = torch.cat([x, z[..., :STATE_DIMS]], -1)
        out = self.mlp(x) * BLOCK_FRAME_SCALE
        norm = torch.sqrt(s[..., 4:5] ** 2 + s[..., 5:6] ** 2).clamp_min(1e-6)
        c, si = s[..., 4:5] / norm, s[..., 5:6] / norm

        def to_world(d):
            return torch.cat([c * d[..., :1] - si * d[..., 1:], si * d[..., :1] + c * d[..., 1:]], -1)

        turn = out[..., 4:5] / BLOCK_FRAME_SCALE
        c2, s2 = c * torch.cos(turn) - si * torch.sin(turn), si * torch.cos(turn) + c * torch.sin(turn)
        new = torch.cat([s[..., 0:2] + to_world(out[..., 0:2]), s[..., 2:4] + to_world(out[..., 2:4]), c2, s2], -1)
        return torch.cat([(new - self.mean) / self.std, z[..., STATE_DIMS:]], -1)


def load(path):
    with h5py.File(path, "r") as f:
        state, proprio = f["state"][:].astype(np.float64), f["proprio"][:].astype(np.float64)
        return state, f["action"][:].astype(np.float32), f["ep_len"][:].astype(np.int64), proprio


def lagged(x: np.ndarray, ep_len: np.ndarray, lag: int) -> np.ndarray:
    """Row t of x moved ``lag`` rows later inside each episode; an episode's first rows repeat its first."""
    local = np.concatenate([np.arange(n) for n in ep_len])
    rows = np.arange(len(x)) - np.minimum(local, lag)
    return x[rows]


def state_features(state: np.ndarray, ep_len=None, proprio=None, memory: str = "none") -> np.ndarray:
    f = np.c_[state[:, :4], np.cos(state[:, 4]), np.sin(state[:, 4])]
    if memory == "velocity":
        return np.c_[f, proprio[:, 2:4]]
    if memory in ("prev1", "prev5"):
        return np.c_[f, lagged(f, ep_len, int(memory[4:]))]
    return f


def starts_within(ep_len: np.ndarray, span: int) -> np.ndarray:
    offs = np.r_[0, np.cumsum(ep_len)[:-1]]
    return np.concatenate([o + np.arange(n - span) for o, n in zip(offs, ep_len) if n > span])


def step_actions(actions: np.ndarray, idx: np.ndarray, h: int) -> np.ndarray:
    return np.concatenate([actions[idx + h * FRAMESKIP + j] for j in range(FRAMESKIP)], 1)


def score(pred, z: np.ndarray, state: np.ndarray, actions: np.ndarray, ep_len: np.ndarray, mean, std) -> dict:
    P = lambda x, a: pred(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(a)).numpy()  # noqa: E731
    with torch.no_grad():
        i1 = starts_within(ep_len, FRAMESKIP)
        one = P(z[i1], step_actions(actions, i1, 0))
        d = STATE_DIMS
        ratio = float(
            ((one[:, :d] - z[i1 + FRAMESKIP, :d]) ** 2).sum() / ((z[i1, :d] - z[i1 + FRAMESKIP, :d]) ** 2).sum()
        )
        span = FRAMESKIP * HORIZON
        idx = starts_within(ep_len, span)
        cur = z[idx]
        for h in range(HORIZON):
            cur = P(cur, step_actions(actions, idx, h))
    end = z[idx + span]
    block_hat = cur[:, 2:4] * std[2:4] + mean[2:4]
    b0, b1 = state[idx, 2:4], state[idx + span, 2:4]
    moved = np.linalg.norm(b1 - b0, axis=1) > MOVED
    return {
        "one_step_ratio": ratio,
        "rollout_ratio_16": float(((cur[:, :d] - end[:, :d]) ** 2).sum() / ((z[idx, :d] - end[:, :d]) ** 2).sum()),
        "block_after_16": float(
            np.linalg.norm(block_hat[moved] - b1[moved], axis=1).mean()
            / np.linalg.norm(b0[moved] - b1[moved], axis=1).mean()
        ),
        "moved_windows_16": int(moved.sum()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", nargs="+", required=True, metavar="REC.h5")
    ap.add_argument("--test", nargs="+", required=True, metavar="REC.h5")
    ap.add_argument("--minutes", nargs="+", type=float, default=[3.0, 6.0, 12.0], help="CPU budgets (a run each)")
    ap.add_argument(
        "--batch", type=int, default=64, help="segments per step (default 64; jlaw train pusht's phase 1b uses 256)"
    )
    ap.add_argument(
        "--lr", type=float, default=1e-3, help="peak lr (default 1e-3; jlaw train pusht's phase 1b uses 3e-4)"
    )
    ap.add_argument(
        "--memory", choices=MEMORY, default="none", help="what the latent adds to the state (default none; see above)"
    )
    ap.add_argument(
        "--rollout", type=int, default=4, help="open-loop steps of the loss (phase 1b's predictor_rollout; default 4)"
    )
    ap.add_argument(
        "--push-weight", type=float, default=1.0, help="draw segments where the block moves this many times as often"
    )
    ap.add_argument(
        "--contact", action="store_true", help="give the predictor the agent and the targets in the block's frame"
    )
    ap.add_argument(
        "--equivariant", action="store_true", help="a predictor in the block's frame (BlockFramePredictor; no memory)"
    )
    ap.add_argument("--absolute", action="store_true", help="with --equivariant: the MLP also sees the state (walls)")
    ap.add_argument("--hidden", type=int, default=RESMLP_PREDICTOR["hidden"], help="predictor width (default 512)")
    ap.add_argument("--depth", type=int, default=RESMLP_PREDICTOR["depth"], help="residual blocks (default 3)")
    ap.add_argument("-o", "--output", required=True, metavar="OUT.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    train = [load(p) for p in args.train]
    state = np.concatenate([t[0] for t in train])
    actions = np.concatenate([t[1] for t in train])
    ep_len = np.concatenate([t[2] for t in train])
    proprio = np.concatenate([t[3] for t in train])
    feats = state_features(state, ep_len, proprio, args.memory)
    mean, std = feats.mean(0), feats.std(0)
    z = ((feats - mean) / std).astype(np.float32)
    if args.rollout < 1 or not args.push_weight > 0:
        raise SystemExit(f"--rollout must be >= 1 and --push-weight > 0, got {args.rollout} and {args.push_weight}")
    seg = Segments(np.zeros((len(z), 1, 1, 3), np.uint8), actions, ep_len, 5, FRAMESKIP, state, args.push_weight)
    tests = {p: load(p) for p in args.test}
    out = {
        "train": [Path(p).name for p in args.train],
        "latent": "z-scored agent x, y, block x, y, cos, sin (recorded state)",
        "memory": args.memory,
        "predictor": {
            "hidden": args.hidden,
            "depth": args.depth,
            "contact": args.contact,
            "equivariant": args.equivariant,
        },
        "runs": [],
    }
    for minutes in args.minutes:
        torch.manual_seed(0)
        cfg = {
            **RESMLP_PREDICTOR,
            "hidden": args.hidden,
            "depth": args.depth,
            "latent_dim": z.shape[1],
            "action_dim": actions.shape[1] * FRAMESKIP,
        }
        a_mean, a_std = action_stats(actions, FRAMESKIP)
        if args.equivariant:
            if args.memory != "none" or args.contact:
                raise SystemExit("--equivariant takes neither --memory nor --contact")
            pred = BlockFramePredictor(mean, std, actions.shape[1] * FRAMESKIP, args.hidden, args.depth, args.absolute)
        elif args.contact:
            n_raw = actions.shape[1] * FRAMESKIP
            cfg["action_dim"] = n_raw + 2 * (1 + n_raw // 2)
            probe = ContactPredictor(torch.nn.Identity(), mean, std, np.zeros(1), np.ones(1))
            rows = starts_within(ep_len, FRAMESKIP)
            with torch.no_grad():
                e = probe.extra(torch.as_tensor(z[rows]), torch.as_tensor(step_actions(actions, rows, 0))).numpy()
            inner = build_predictor(cfg)
            inner.set_action_stats(np.r_[a_mean, np.zeros(e.shape[1])], np.r_[a_std, np.ones(e.shape[1])])
            pred = ContactPredictor(inner, mean, std, e.mean(0), e.std(0) + 1e-6)
        else:
            pred = build_predictor(cfg)
            pred.set_action_stats(a_mean, a_std)
        t0 = time.process_time()
        info = fit_predictor(
            SimpleNamespace(predictor=pred),
            seg,
            z,
            RecipeConfig(
                predictor_minutes=minutes,
                predictor_segments=args.batch,
                predictor_lr=args.lr,
                predictor_rollout=args.rollout,
                push_weight=args.push_weight,
                predictor_starts="all",  # this study's runs: rollouts from every frame, no raw-step predictor
                predictor_substeps=False,
            ),
            progress=False,
        )
        pred.eval()
        run = {
            "minutes": minutes,
            "batch": args.batch,
            "lr": args.lr,
            "rollout": args.rollout,
            "push_weight": args.push_weight,
            "steps": info["steps"],
            "cpu_seconds": time.process_time() - t0,
            "test": {},
        }
        for p, (s, a, n, pr) in tests.items():
            zt = ((state_features(s, n, pr, args.memory) - mean) / std).astype(np.float32)
            run["test"][Path(p).name] = score(pred, zt, s, a, n, mean, std)
        out["runs"].append(run)
        print(json.dumps(run), flush=True)
    with open(args.output, "w") as f:
        json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
