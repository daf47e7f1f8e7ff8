"""From arrays to a J-LAW factor graph and its initial values.

Every input is optional: give latent targets and a predictor for the latent
chain, odometry and a prior pose for the pose chain, a decoder to couple
them, and loop / landmark lists for revisits. The weight of each term is a
sigma (see `jlaw_gtsam.factors.noise` for the lambda <-> sigma mapping).

Robust observation and latent-loop terms follow ``TermWeights.kernel``
(`jlaw_gtsam.factors.noise.robust_term`): by default the paper's
``λ ρ_c(‖r‖²)``, the weight λ = (obs_sigma / sigma)² outside the Cauchy kernel
and its scale c on the raw latent residual; ``"inside"`` is the earlier
parameterisation (c on the whitened norm, λ inside the kernel).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import M, X, Z
from jlaw_gtsam.core.lie import dead_reckon
from jlaw_gtsam.core.validation import check_array
from jlaw_gtsam.factors.coupling import CouplingFactor
from jlaw_gtsam.factors.evaluation import predict_latents
from jlaw_gtsam.factors.graph import Graph
from jlaw_gtsam.factors.latent import landmark_factor, latent_loop_factor, latent_prior, observation_factor
from jlaw_gtsam.factors.noise import (
    DEFAULT_CAUCHY,
    DEFAULT_KERNEL,
    KERNELS,
    gaussian,
    maybe_robust,
    robust_term,
    weight_to_sigma,
)
from jlaw_gtsam.factors.pose import motion_factor, pose_loop_factor, pose_prior
from jlaw_gtsam.factors.transition import TransitionFactor


@dataclass
class TermWeights:
    """Sigmas of every term; a Cauchy scale of None means a plain Gaussian term.

    ``kernel`` says where the weight and the Cauchy scale of the robust latent terms (observations, latent
    loops) sit: ``"paper"`` (λ outside the kernel, c on the raw residual), ``"outside"`` (λ outside, c on the
    residual whitened by ``obs_sigma``) or ``"inside"`` (GTSAM's: c on the term-whitened norm). A term's λ is
    ``(obs_sigma / sigma)²``. Pose loops keep GTSAM's convention (their sigmas mix radians and metres).
    """

    obs_sigma: float = 0.1
    obs_cauchy: float | None = DEFAULT_CAUCHY
    pred_sigma: float = 0.05
    mot_sigmas: tuple = (0.005, 0.005, 0.005, 0.01, 0.01, 0.01)
    couple_sigma: float = 0.1
    loop_sigma: float = 0.1
    loop_cauchy: float | None = DEFAULT_CAUCHY
    loop_x_sigmas: tuple = (0.02, 0.02, 0.02, 0.05, 0.05, 0.05)
    loop_x_cauchy: float | None = None
    lmk_sigma: float = 0.1
    #: prior of a landmark at a map prototype (when the caller gives one)
    lmk_prior_sigma: float = 0.3
    prior_x_sigma: float = 1e-3
    #: a weak prior (at the initial guess) on latents that have no observation; None = no prior, and a latent
    #: left without any factor is reported by the solver instead of silently keeping its initial value
    weak_prior_sigma: float | None = None
    kernel: str = DEFAULT_KERNEL
    #: the latent loops' kernel when it differs from the observations' (ablations); None = ``kernel``
    loop_kernel: str | None = None

    def __post_init__(self):
        for k in (self.kernel, self.loop_kernel):
            if k is not None and k not in KERNELS:
                raise JlawError(f"kernel must be one of {KERNELS}, got {k!r}")

    def robust_latent(self, dim: int, sigma, scale, kernel: str | None = None) -> gtsam.noiseModel.Base:
        """The noise model of a robust latent term of sigma ``sigma`` under ``kernel`` (default ``self.kernel``)."""
        return robust_term(dim, sigma, scale, kernel or self.kernel, base_sigma=self.obs_sigma)

    @classmethod
    def from_weights(
        cls,
        obs_sigma: float,
        pred_sigma: float,
        *,
        loop_weight: float = 20.0,
        loop_cauchy: float | None = 0.5,
        lmk_sigma: float = 0.3,
        lmk_prior_sigma: float = 0.3,
        couple_weight: float = 1.0,
        obs_cauchy: float | None = None,
        **others,
    ) -> TermWeights:
        """Sigmas from the paper's weights: a term of weight w is as strong as w observations
        (``sigma = weight_to_sigma(w, obs_sigma)``). Observations are Gaussian unless ``obs_cauchy`` is given."""
        return cls(
            obs_sigma=obs_sigma,
            obs_cauchy=obs_cauchy,
            pred_sigma=pred_sigma,
            loop_sigma=weight_to_sigma(loop_weight, obs_sigma),
            loop_cauchy=loop_cauchy,
            lmk_sigma=lmk_sigma,
            lmk_prior_sigma=lmk_prior_sigma,
            couple_sigma=weight_to_sigma(couple_weight, obs_sigma),
            **others,
        )

    def replace(self, **changes) -> TermWeights:
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class BuiltGraph:
    """A J-LAW problem: the graph (a `Graph` with term labels), its initial values and what it holds."""

    graph: Graph
    initial: gtsam.Values
    steps: int
    has_poses: bool
    has_latents: bool

    @property
    def terms(self) -> list[str]:
        return self.graph.terms

    def latent_keys(self) -> list[int]:
        return [Z(t) for t in range(self.steps)]

    def pose_keys(self) -> list[int]:
        return [X(t) for t in range(self.steps)]


def build_graph(
    *,
    steps: int,
    predictor=None,
    decoder=None,
    targets=None,
    observed=None,
    actions=None,
    odometry=None,
    prior_pose=None,
    latent_loops=(),
    pose_loops=(),
    landmarks=(),
    landmark_priors=None,
    weights: TermWeights | None = None,
    initial_latents=None,
    initial_poses=None,
) -> BuiltGraph:
    """Assemble the graph. ``landmarks`` is a list of (t, k): latent z_t sees landmark m_k;
    ``landmark_priors`` optionally {k: mean}, a prior (``lmk_prior_sigma``) tying m_k to a map prototype,
    which is also its initial value (else the mean of its members' initial latents)."""
    w = weights or TermWeights()
    T = int(steps)
    if T < 2:
        raise JlawError(f"a window needs at least 2 steps, got {steps}")
    g = Graph()
    v = gtsam.Values()
    add = g.add

    has_latents = targets is not None or initial_latents is not None
    has_poses = odometry is not None or prior_pose is not None or initial_poses is not None

    if not has_latents and (len(latent_loops) or len(landmarks) or predictor is not None):
        raise JlawError("latent loops, landmarks and a predictor need latents: give targets or initial_latents")
    if not has_poses and len(pose_loops):
        raise JlawError("pose loops need poses: give odometry and a prior pose, or initial_poses")
    if has_latents:
        if targets is not None:
            obs = np.ones(T, bool) if observed is None else np.asarray(observed, bool)
            if obs.shape != (T,):
                raise JlawError(f"observed mask has shape {obs.shape}, expected ({T},)")
            raw = np.asarray(targets, dtype=np.float64)
            if raw.ndim != 2 or raw.shape[0] != T:
                raise JlawError(f"targets must have shape ({T}, D), got {raw.shape}")
            tg = check_array(np.where(obs[:, None], raw, 0.0), "targets", 2, T)  # unobserved rows may hold NaN
        D = (tg if targets is not None else np.asarray(initial_latents)).shape[1]
        if targets is not None:
            obs_model = w.robust_latent(D, w.obs_sigma, w.obs_cauchy)
            for t in np.nonzero(obs)[0]:
                add(observation_factor(Z(int(t)), tg[t], noise_model=obs_model), "obs")
        if predictor is not None:
            A = check_array(actions, "actions", 2, T - 1)
            pred_model = gaussian(D, w.pred_sigma)
            for t in range(T - 1):
                add(TransitionFactor(predictor, Z(t), Z(t + 1), A[t], pred_model), "pred")
        loop_model = w.robust_latent(D, w.loop_sigma, w.loop_cauchy, w.loop_kernel)
        for i, j in latent_loops:
            _check_step(i, T, "latent loop"), _check_step(j, T, "latent loop")
            add(latent_loop_factor(Z(int(i)), Z(int(j)), D, noise_model=loop_model), "loop")
        lmk_model = gaussian(D, w.lmk_sigma)
        for t, k in landmarks:
            _check_step(t, T, "landmark association")
            add(landmark_factor(Z(int(t)), M(int(k)), D, noise_model=lmk_model), "lmk")
        if initial_latents is not None:
            Z0 = check_array(initial_latents, "initial_latents", 2, T)
            if targets is None:
                obs = np.zeros(T, bool)
        else:
            if not obs[0]:
                raise JlawError("the first step must be observed when no initial latents are given")
            Z0 = _initial_latents(tg, obs, predictor, actions)
        for t in range(T):
            v.insert(Z(t), Z0[t])
        if w.weak_prior_sigma is not None:
            for t in np.nonzero(~obs)[0]:
                add(latent_prior(Z(int(t)), Z0[t], sigma=w.weak_prior_sigma), "prior")
        priors = landmark_priors or {}
        for k in sorted({int(k) for _, k in landmarks}):
            members = [int(t) for t, kk in landmarks if int(kk) == k]
            if k in priors:
                add(latent_prior(M(k), priors[k], sigma=w.lmk_prior_sigma), "prior")
                v.insert(M(k), np.asarray(priors[k], float))
            else:
                v.insert(M(k), Z0[members].mean(axis=0))

    if has_poses:
        if initial_poses is not None:
            P0 = check_array(initial_poses, "initial_poses", 3, T)
        else:
            if odometry is None or prior_pose is None:
                raise JlawError("poses need initial_poses, or odometry and a prior pose to dead-reckon from")
            P0 = dead_reckon(np.asarray(prior_pose, float), check_array(odometry, "odometry", 3, T - 1))
        if prior_pose is not None:
            add(pose_prior(X(0), np.asarray(prior_pose, float), sigmas=w.prior_x_sigma), "prior")
        if odometry is not None:
            O = check_array(odometry, "odometry", 3, T - 1)
            mot_model = gaussian(6, np.asarray(w.mot_sigmas, float))
            for t in range(T - 1):
                add(motion_factor(X(t), X(t + 1), O[t], noise_model=mot_model), "mot")
        lx_model = maybe_robust(6, np.asarray(w.loop_x_sigmas, float), w.loop_x_cauchy)
        for i, j, rel in pose_loops:
            _check_step(i, T, "pose loop"), _check_step(j, T, "pose loop")
            add(pose_loop_factor(X(int(i)), X(int(j)), rel, noise_model=lx_model), "loop_x")
        for t in range(T):
            v.insert(X(t), gtsam.Pose3(P0[t]))

    if decoder is not None:
        if not (has_latents and has_poses):
            raise JlawError("coupling needs both latents and poses")
        c_model = gaussian(D, w.couple_sigma)
        for t in range(T):
            add(CouplingFactor(decoder, X(t), Z(t), c_model), "couple")
    return BuiltGraph(g, v, T, has_poses, has_latents)


def _check_step(t, T, what):
    if not 0 <= int(t) < T:
        raise JlawError(f"{what} refers to step {t}, outside the window of {T} steps")


def _initial_latents(targets, observed, predictor, actions):
    """Observed targets where there are any, else roll the predictor from the last estimate."""
    Z0 = np.array(targets, dtype=float)
    for t in range(1, len(Z0)):
        if not observed[t]:
            if predictor is None:
                Z0[t] = Z0[t - 1]
            else:
                Z0[t] = predict_latents(predictor, Z0[t - 1][None], np.asarray(actions[t - 1], float)[None], False)[0][
                    0
                ]
    return Z0
