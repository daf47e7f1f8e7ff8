"""jlaw_gtsam: J-LAW (joint localization and action-conditioned world modelling) on GTSAM.

Poses are gtsam.Pose3, latents and landmarks are vectors, all in one
gtsam.Values; learned networks enter the graph as gtsam.CustomFactors whose
Jacobians torch computes, and the solvers here linearize them in batches.
"""

from jlaw_gtsam.errors import JlawError
from jlaw_gtsam.factors.latent import landmark_factor, latent_loop_factor, latent_prior, observation_factor
from jlaw_gtsam.factors.learned import (CouplingFactor, ProprioCouplingFactor, TransitionFactor,
                                        proprio_coupling_factors)
from jlaw_gtsam.factors.noise import cauchy, gaussian, sigma_to_weight, weight_to_sigma
from jlaw_gtsam.factors.pose import motion_factor, odometry_motion, pose_loop_factor, pose_prior
from jlaw_gtsam.keys import M, X, Z
from jlaw_gtsam.solvers.alternating import alternating
from jlaw_gtsam.solvers.baselines import joint, lbfgs, open_loop, pose_only
from jlaw_gtsam.solvers.incremental import IncrementalSmoother
from jlaw_gtsam.solvers.lm import LMParams, optimize
from jlaw_gtsam.solvers.report import SolveReport

__all__ = [
    "JlawError", "X", "Z", "M",
    "TransitionFactor", "CouplingFactor", "ProprioCouplingFactor", "proprio_coupling_factors",
    "observation_factor", "latent_loop_factor", "landmark_factor", "latent_prior",
    "motion_factor", "pose_loop_factor", "pose_prior", "odometry_motion",
    "gaussian", "cauchy", "weight_to_sigma", "sigma_to_weight",
    "optimize", "LMParams", "SolveReport", "alternating", "IncrementalSmoother",
    "joint", "open_loop", "pose_only", "lbfgs",
]
