"""Which term of the MAP objective a factor belongs to, for per-term reports.

Learned factors name their term in their record; native GTSAM factors are
classified here by type and by the symbols of their keys.
"""

from __future__ import annotations

import gtsam
from gtsam import Symbol

from jlaw_gtsam.core.keys import LANDMARK_CHAR, LATENT_CHAR, POSE_CHAR, key_char

#: Term names in the order of the paper's objective (eq. 2), plus priors and anything else.
TERMS = ("obs", "pred", "mot", "couple", "loop", "loop_x", "lmk", "prior", "other")


def term_of(factor, record=None) -> str:
    """The term of a factor: its record's, or from its GTSAM type and key symbols."""
    if record is not None:
        return record.term
    keys = list(factor.keys())
    chars = [key_char(k) for k in keys]
    if isinstance(factor, gtsam.PriorFactorVector):
        return "obs" if chars[0] == LATENT_CHAR else "prior"
    if isinstance(factor, gtsam.BetweenFactorVector):
        if set(chars) == {LATENT_CHAR}:
            return "loop"
        if set(chars) == {LATENT_CHAR, LANDMARK_CHAR}:
            return "lmk"
        return "other"
    if isinstance(factor, gtsam.BetweenFactorPose3):
        i, j = (Symbol(k).index() for k in keys)
        return "mot" if chars == [POSE_CHAR, POSE_CHAR] and abs(j - i) == 1 else "loop_x"
    if isinstance(factor, gtsam.PriorFactorPose3):
        return "prior"
    return "other"
