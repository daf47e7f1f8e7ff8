"""The six J-LAW terms as GTSAM factors: learned (torch) factors, builders over native factors, noise models.

One module per learned factor (``transition``, ``coupling``, ``proprio``) on
the base in ``base``; ``latent`` and ``pose`` build the native terms;
``noise`` maps the paper's weights to sigmas; ``graph`` holds `Graph`, the
factor graph that owns its learned records; ``build`` turns arrays into a
whole J-LAW graph.
"""

from jlaw_gtsam.factors.base import LearnedFactor, LearnedRecord, evaluate_records, record_of
from jlaw_gtsam.factors.coupling import CouplingFactor, CouplingRecord
from jlaw_gtsam.factors.graph import Graph
from jlaw_gtsam.factors.proprio import (
    LatentTargetRecord,
    ProprioCouplingFactor,
    latent_target_factor,
    proprio_coupling_factors,
)
from jlaw_gtsam.factors.transition import TransitionFactor, TransitionRecord

__all__ = [
    "LearnedFactor",
    "LearnedRecord",
    "evaluate_records",
    "record_of",
    "CouplingFactor",
    "CouplingRecord",
    "Graph",
    "LatentTargetRecord",
    "ProprioCouplingFactor",
    "latent_target_factor",
    "proprio_coupling_factors",
    "TransitionFactor",
    "TransitionRecord",
]
