"""What a perfect physics model would score on `jlaw eval-model`'s rollout cells, given imperfect perception.

    python experiments/world_model_physics_floor.py test_jab.h5 test_goal.h5 \
        --checkpoint jlaw_gtsam/assets/pusht_ckpt --sigma 0 1 2 4 8 --stride 20 -o physics-floor.json  [--still]

A predictor P(z_t, a_t) sees one frame. Even if it knew PushT's physics exactly, it would start its rollout from
the state as the frame shows it: positions to within about a pixel (96 px for 512 units, 5.3 units a pixel) and
no velocity at all. This script replays each recorded episode in the real gym-pusht environment from its stored
reset seed with its recorded actions (and checks that the replay reproduces the recorded states exactly). From
every ``--stride``-th window start it re-simulates the next ``--horizon`` x 5 recorded raw actions (default 16; 1
for the one-step cell) from the true simulator state, replayed from the episode's start (restoring saved bodies
is not exact: pymunk keeps contact state of its own), perturbed by Gaussian noise: ``sigma`` units on the
agent's and the block's position and ``sigma`` x ``--angle-per-unit`` radians on the block's angle; ``--still``
also sets the agent's and the block's velocities to zero (what one frame shows). The end frames are rendered by
the environment, encoded by the checkpoint's encoder and scored as `jlaw eval-model` scores a rollout:

- ``ratio_sample``: sum ||z_sim - z_end||^2 / sum ||z_start - z_end||^2, one perturbed simulation per draw, averaged
  over ``--samples`` draws (a sharp predictor that simulates from its noisy reading);
- ``ratio_mean``: the same for the mean latent of the draws (close to the best a predictor can do under that
  noise, in mean square: the conditional mean);
- ``block_after``: the draws' mean block xy against holding it still, where it moved more than 10 units, in
  state units (eval-model decodes it from the latent by a probe; here the simulator gives it directly).

``sigma`` = 0 without ``--still`` is the replay itself: its ratios are 0 (the check that the re-simulation is
exact).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from jlaw_gtsam.data.pusht import make_env
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.eval.world_model import MOVED_THRESHOLD
from jlaw_gtsam.models.checkpoint import load_world_model

FRAMESKIP = 5


def physics_step(u, action) -> None:
    """One environment step without rendering (the unwrapped env with the state observation)."""
    u.obs_type = "state"
    u.step(np.asarray(action, dtype=np.float64))


def frame(u) -> np.ndarray:
    u.obs_type = "pixels_agent_pos"
    return u.get_obs()["pixels"]


def state_of(u) -> np.ndarray:
    return np.array([*u.agent.position, *u.block.position, float(u.block.angle) % (2 * np.pi)])


def replay_floor(
    path: str, wm, sigmas, samples: int, stride: int, angle_per_unit: float, still: bool, seed: int, horizon: int
):
    with Recording.open(path, require=("pixels", "action", "state")) as rec:
        pixels, actions = rec.column("pixels"), rec.column("action").astype(np.float64)
        state, ep_len = rec.column("state").astype(np.float64), np.asarray(rec.ep_len, dtype=np.int64)
        seeds = np.asarray(rec.attrs["episode_seeds"], dtype=np.int64)
        if rec.attrs.get("action_convention", "absolute") != "absolute":
            raise SystemExit(f"{path}: replay needs absolute target actions")
    span = FRAMESKIP * horizon
    env = make_env("pixels_agent_pos", pixels.shape[1], max_episode_steps=int(ep_len.max()) + 1)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    offs = np.r_[0, np.cumsum(ep_len)[:-1]]
    ep_of = np.repeat(np.arange(len(ep_len)), ep_len)
    starts, replay_err = [], 0.0
    for e, (o, n) in enumerate(zip(offs, ep_len)):  # the replay must reproduce the recorded states exactly
        _, info = env.reset(seed=int(seeds[e]))
        for t in range(n):
            replay_err = max(replay_err, float(np.abs(state_of(u)[:4] - state[o + t, :4]).max()))
            if t + span < n and t % stride == 0:
                starts.append(o + t)
            if t + 1 < n:
                physics_step(u, actions[o + t])
    starts = np.asarray(starts)

    def at(r: int) -> None:
        """The simulator at row r, replayed from its episode's reset."""
        e = ep_of[r]
        env.reset(seed=int(seeds[e]))
        for j in range(offs[e], r):
            physics_step(u, actions[j])

    z0, z1 = wm.encode(pixels[starts], 512), wm.encode(pixels[starts + span], 512)
    base = ((z0 - z1) ** 2).sum()
    b0, b1 = state[starts, 2:4], state[starts + span, 2:4]
    moved = np.linalg.norm(b1 - b0, axis=1) > MOVED_THRESHOLD
    out = {"windows": len(starts), "moved_windows": int(moved.sum()), "replay_max_state_error": replay_err, "runs": []}
    for sigma in sigmas:
        draws = 1 if sigma == 0 else samples
        t0 = time.perf_counter()
        ends, blocks = [], []
        for i, r in enumerate(starts):
            for _ in range(draws):
                at(r)
                if sigma > 0:
                    u.agent.position = tuple(np.asarray(u.agent.position) + rng.normal(0, sigma, 2))
                    u.block.position = tuple(np.asarray(u.block.position) + rng.normal(0, sigma, 2))
                    u.block.angle = float(u.block.angle) + rng.normal(0, sigma * angle_per_unit)
                if still:
                    u.agent.velocity, u.block.velocity, u.block.angular_velocity = (0.0, 0.0), (0.0, 0.0), 0.0
                for j in range(span):
                    physics_step(u, actions[r + j])
                ends.append(frame(u))
                blocks.append(state_of(u)[2:4])
        zs = wm.encode(np.stack(ends), 512).reshape(len(starts), draws, -1)
        bs = np.asarray(blocks).reshape(len(starts), draws, 2)
        err_b = np.linalg.norm(bs.mean(1)[moved] - b1[moved], axis=1).mean()
        run = {
            "sigma": sigma,
            "still": still,
            "draws": draws,
            "ratio_sample": float(((zs - z1[:, None]) ** 2).sum() / (draws * base)),
            "ratio_mean": float(((zs.mean(1) - z1) ** 2).sum() / base),
            "horizon": horizon,
            "block_after": float(err_b / np.linalg.norm(b0[moved] - b1[moved], axis=1).mean()),
            "seconds": time.perf_counter() - t0,
        }
        print(json.dumps({"recording": Path(path).stem, **run}), flush=True)
        out["runs"].append(run)
    env.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="+", metavar="REC.h5")
    ap.add_argument("--checkpoint", default="jlaw_gtsam/assets/pusht_ckpt")
    ap.add_argument("--sigma", nargs="+", type=float, default=[0.0, 0.5, 1.0, 2.0, 4.0], help="position noise, units")
    ap.add_argument("--angle-per-unit", type=float, default=0.01, help="angle noise per unit of sigma (radians)")
    ap.add_argument("--samples", type=int, default=4, help="perturbed simulations per window (sigma > 0)")
    ap.add_argument("--stride", type=int, default=10, help="raw steps between window starts")
    ap.add_argument("--horizon", type=int, default=16, help="steps of 5 raw actions (default 16)")
    ap.add_argument("--still", action="store_true", help="also zero every velocity (what one frame shows)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-o", "--output", required=True, metavar="OUT.json")
    args = ap.parse_args(argv)
    if min(args.sigma) < 0 or args.samples < 1 or args.stride < 1 or args.horizon < 1:
        raise SystemExit("--sigma must be >= 0, --samples, --stride and --horizon >= 1")
    torch.set_num_threads(1)
    wm = load_world_model(args.checkpoint)
    res = {"checkpoint": args.checkpoint, "args": vars(args), "recordings": {}}
    for path in args.recordings:
        res["recordings"][Path(path).stem] = replay_floor(
            path, wm, args.sigma, args.samples, args.stride, args.angle_per_unit, args.still, args.seed, args.horizon
        )
    with open(args.output, "w") as f:
        json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
