"""jlaw_gtsam: J-LAW (joint localization and action-conditioned world modelling) on GTSAM.

Poses are gtsam.Pose3, latents and landmarks are vectors, all in one
gtsam.Values; learned networks enter the graph as gtsam.CustomFactors whose
Jacobians torch computes, and the solvers here linearize them in batches.

The names below load on first use, so ``import jlaw_gtsam`` (and ``jlaw
--help``) pays for neither torch nor gtsam until something needs them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.2.0"

#: public name -> module that defines it
_PUBLIC = {
    "JlawError": "jlaw_gtsam.core.errors",
    "X": "jlaw_gtsam.core.keys",
    "Z": "jlaw_gtsam.core.keys",
    "M": "jlaw_gtsam.core.keys",
    "Graph": "jlaw_gtsam.factors.graph",
    "TransitionFactor": "jlaw_gtsam.factors.transition",
    "CouplingFactor": "jlaw_gtsam.factors.coupling",
    "ProprioCouplingFactor": "jlaw_gtsam.factors.proprio",
    "proprio_coupling_factors": "jlaw_gtsam.factors.proprio",
    "record_of": "jlaw_gtsam.factors.base",
    "observation_factor": "jlaw_gtsam.factors.latent",
    "latent_loop_factor": "jlaw_gtsam.factors.latent",
    "landmark_factor": "jlaw_gtsam.factors.latent",
    "latent_prior": "jlaw_gtsam.factors.latent",
    "motion_factor": "jlaw_gtsam.factors.pose",
    "pose_loop_factor": "jlaw_gtsam.factors.pose",
    "pose_prior": "jlaw_gtsam.factors.pose",
    "odometry_motion": "jlaw_gtsam.factors.pose",
    "gaussian": "jlaw_gtsam.factors.noise",
    "cauchy": "jlaw_gtsam.factors.noise",
    "weight_to_sigma": "jlaw_gtsam.factors.noise",
    "sigma_to_weight": "jlaw_gtsam.factors.noise",
    "TermWeights": "jlaw_gtsam.factors.build",
    "build_graph": "jlaw_gtsam.factors.build",
    "BatchLinearizer": "jlaw_gtsam.linear.linearizer",
    "optimize": "jlaw_gtsam.solvers.lm",
    "LMParams": "jlaw_gtsam.solvers.lm",
    "SolveReport": "jlaw_gtsam.solvers.report",
    "alternating": "jlaw_gtsam.solvers.alternating",
    "IncrementalSmoother": "jlaw_gtsam.solvers.incremental",
    "joint": "jlaw_gtsam.solvers.baselines",
    "open_loop": "jlaw_gtsam.solvers.baselines",
    "pose_only": "jlaw_gtsam.solvers.baselines",
    "lbfgs": "jlaw_gtsam.solvers.baselines",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'jlaw_gtsam' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))


if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from jlaw_gtsam.core.errors import JlawError
    from jlaw_gtsam.core.keys import M, X, Z
    from jlaw_gtsam.factors.base import record_of
    from jlaw_gtsam.factors.build import TermWeights, build_graph
    from jlaw_gtsam.factors.coupling import CouplingFactor
    from jlaw_gtsam.factors.graph import Graph
    from jlaw_gtsam.factors.latent import landmark_factor, latent_loop_factor, latent_prior, observation_factor
    from jlaw_gtsam.factors.noise import cauchy, gaussian, sigma_to_weight, weight_to_sigma
    from jlaw_gtsam.factors.pose import motion_factor, odometry_motion, pose_loop_factor, pose_prior
    from jlaw_gtsam.factors.proprio import ProprioCouplingFactor, proprio_coupling_factors
    from jlaw_gtsam.factors.transition import TransitionFactor
    from jlaw_gtsam.linear.linearizer import BatchLinearizer
    from jlaw_gtsam.solvers.alternating import alternating
    from jlaw_gtsam.solvers.baselines import joint, lbfgs, open_loop, pose_only
    from jlaw_gtsam.solvers.incremental import IncrementalSmoother
    from jlaw_gtsam.solvers.lm import LMParams, optimize
    from jlaw_gtsam.solvers.report import SolveReport
