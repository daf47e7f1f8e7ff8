"""One recording -> graphs -> solvers -> metrics, shared by the CLI, experiments and tests.

`run_synthetic_demo` is what ``jlaw demo`` runs: the synthetic coupled world
of `jlaw_gtsam.data.synthetic`, a predictor and a pose decoder fitted in a
few seconds on random walks of that world (not on the test trajectory), and
the paper's four methods on a held-out circuit with revisits.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from jlaw_gtsam.core.lie import relative, se3_exp
from jlaw_gtsam.core.values import stack_poses, stack_vectors
from jlaw_gtsam.data.synthetic import WorldLatentMap, circuit, decode_world, random_walk, record, transitions
from jlaw_gtsam.eval.metrics import endpoint_error, latent_rmse, translation_rmse
from jlaw_gtsam.factors.build import TermWeights, build_graph
from jlaw_gtsam.models.networks import PoseDecoder, ResidualMLPPredictor
from jlaw_gtsam.solvers.alternating import alternating
from jlaw_gtsam.solvers.baselines import open_loop, pose_only
from jlaw_gtsam.solvers.lm import optimize
from jlaw_gtsam.training.fit import fit

Say = Callable[[str], None]


@dataclass
class MethodResult:
    method: str
    latents: np.ndarray
    poses: np.ndarray | None
    seconds: float
    latent_rmse: float = float("nan")
    endpoint_error: float = float("nan")
    pose_rmse: float = float("nan")


@dataclass
class DemoResult:
    rows: list[MethodResult]
    recording: object
    config: dict = field(default_factory=dict)

    def table(self) -> str:
        head = f"{'method':<22} {'latent RMSE':>12} {'endpoint err':>13} {'pose RMSE [m]':>14} {'time [s]':>9}"
        lines = [head, "-" * len(head)]
        for r in self.rows:
            pose = "-" if np.isnan(r.pose_rmse) else f"{r.pose_rmse:.4f}"
            lines.append(
                f"{r.method:<22} {r.latent_rmse:>12.4f} {r.endpoint_error:>13.4f} {pose:>14} {r.seconds:>9.2f}"
            )
        return "\n".join(lines)


def fit_world_models(
    world: WorldLatentMap,
    seed: int = 100,
    walks: int = 24,
    walk_steps: int = 120,
    steps: int = 600,
    say: Say | None = None,
) -> tuple[torch.nn.Module, torch.nn.Module, float, float]:
    """Fit P(z, a) and h(x) on random walks of the world (Phase 1 and 2 in miniature)."""
    torch.manual_seed(seed)
    trajectories = [random_walk(walk_steps, seed + i) for i in range(walks)]
    z, a, zn = transitions(world, trajectories)
    D = z.shape[1]
    predictor = ResidualMLPPredictor(D, 6, hidden=64).double()
    t0 = time.perf_counter()
    loss_p = fit(predictor, (torch.as_tensor(z), torch.as_tensor(a)), torch.as_tensor(zn), steps=steps, lr=1e-2)
    poses = np.concatenate(trajectories)
    decoder = PoseDecoder(D, hidden=64).double()
    loss_h = fit(decoder, (torch.as_tensor(poses),), torch.as_tensor(decode_world(world, poses)), steps=steps, lr=1e-2)
    if say:
        say(
            f"fitted predictor (MSE {loss_p:.2e}) and pose decoder (MSE {loss_h:.2e}) on {len(z)} transitions "
            f"in {time.perf_counter() - t0:.1f} s"
        )
    return predictor, decoder, float(np.sqrt(loss_p)), float(np.sqrt(loss_h))


def run_synthetic_demo(
    seed: int = 0, steps: int = 160, latent_dim: int = 8, rounds: int = 6, say: Say | None = None
) -> DemoResult:
    world = WorldLatentMap(latent_dim, seed=0)
    predictor, decoder, pred_rms, dec_rms = fit_world_models(world, say=say)
    rec = record(world, circuit(steps, laps=2.0, seed=seed), seed=seed)
    rng = np.random.default_rng(seed + 1)
    pose_loops = [
        (i, j, relative(rec.poses[i], rec.poses[j]) @ se3_exp(rng.normal(0, [0.005] * 3 + [0.02] * 3)))
        for i, j in rec.revisits
    ]
    if say:
        say(
            f"test circuit: {rec.length} steps, {len(rec.revisits)} revisits, "
            f"{int((~rec.observed).sum())} steps without a visual observation"
        )
    # sigmas from what is known before seeing the test circuit: the networks' training residuals and the
    # sensor noise levels of the recording
    w = TermWeights(
        obs_sigma=0.05, pred_sigma=pred_rms, couple_sigma=dec_rms, mot_sigmas=(0.006, 0.006, 0.006, 0.01, 0.01, 0.01)
    )
    common = dict(steps=rec.length, targets=rec.targets, observed=rec.observed, weights=w)
    rows = []

    t0 = time.perf_counter()
    ol = open_loop(predictor, rec.targets[0], rec.actions)
    rows.append(MethodResult("open-loop rollout", ol, None, time.perf_counter() - t0))

    latent_only = build_graph(predictor=predictor, actions=rec.actions, latent_loops=rec.revisits, **common)
    est, rep = optimize(latent_only.graph, latent_only.initial, terms=latent_only.terms)
    rows.append(MethodResult("latent-only FG", stack_vectors(est, latent_only.latent_keys()), None, rep.seconds))

    coupled = build_graph(
        predictor=predictor,
        decoder=decoder,
        actions=rec.actions,
        latent_loops=rec.revisits,
        odometry=rec.odometry,
        prior_pose=rec.poses[0],
        pose_loops=pose_loops,
        **common,
    )
    est, rep = pose_only(coupled.graph, coupled.initial)
    rows.append(
        MethodResult(
            "pose-only (z = h(x))",
            stack_vectors(est, coupled.latent_keys()),
            stack_poses(est, coupled.pose_keys()),
            rep.seconds,
        )
    )

    est, rep = alternating(coupled.graph, coupled.initial, rounds=rounds)
    rows.append(
        MethodResult(
            "J-LAW alternating",
            stack_vectors(est, coupled.latent_keys()),
            stack_poses(est, coupled.pose_keys()),
            rep.seconds,
        )
    )
    est, rep = alternating(coupled.graph, coupled.initial, rounds=rounds, irls=True)
    rows.append(
        MethodResult(
            "J-LAW alternating+IRLS",
            stack_vectors(est, coupled.latent_keys()),
            stack_poses(est, coupled.pose_keys()),
            rep.seconds,
        )
    )

    odo_poses = np.stack([coupled.initial.atPose3(k).matrix() for k in coupled.pose_keys()])
    for r in rows:
        r.latent_rmse = latent_rmse(r.latents, rec.latents)
        r.endpoint_error = endpoint_error(r.latents, rec.latents)
        if r.poses is not None:
            r.pose_rmse = translation_rmse(r.poses, rec.poses)
    config = dict(
        seed=seed,
        steps=steps,
        latent_dim=latent_dim,
        rounds=rounds,
        odometry_pose_rmse=translation_rmse(odo_poses, rec.poses),
        weights=w.__dict__,
    )
    return DemoResult(rows, rec, config)
