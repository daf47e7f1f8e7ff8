"""Latent-space terms built from native GTSAM factors: observation, loop closure, landmark.

``cauchy_scale`` here is GTSAM's: the Cauchy acts on the whitened norm ``‖r / sigma‖`` (``kernel="inside"``).
Give ``kernel="paper"`` for the paper's ``λ ρ_c(‖r‖²)`` with c on the raw residual (``base_sigma`` then sets
λ = (base_sigma / sigma)²); `jlaw_gtsam.factors.build.TermWeights` uses the paper's form by default. At the
default ``sigma=1`` every form is the same term.
"""

from __future__ import annotations

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_key, check_vector
from jlaw_gtsam.factors.noise import DEFAULT_CAUCHY, check_noise_model, maybe_robust, robust_term


def _model(dim, sigma, cauchy_scale, noise_model, what, kernel="inside", base_sigma=None):
    if noise_model is not None:
        return check_noise_model(noise_model, dim, what)
    return robust_term(dim, sigma, cauchy_scale, kernel, base_sigma)


def observation_factor(
    key_z, target, sigma=1.0, cauchy_scale=DEFAULT_CAUCHY, noise_model=None, kernel="inside", base_sigma=None
) -> gtsam.PriorFactorVector:
    """Phi_obs: z_t against the frozen encoder target E(o_t), Cauchy-robust by default."""
    t = check_vector(target, "observation target")
    return gtsam.PriorFactorVector(
        check_key(key_z, "key_z"),
        t,
        _model(t.shape[0], sigma, cauchy_scale, noise_model, "observation", kernel, base_sigma),
    )


def latent_loop_factor(
    key_i, key_j, dim, sigma=1.0, cauchy_scale=DEFAULT_CAUCHY, noise_model=None, kernel="inside", base_sigma=None
) -> gtsam.BetweenFactorVector:
    """Phi_loop: z_i - z_j for a proposed revisit, Cauchy-robust by default against false loops."""
    ki, kj = check_key(key_i, "key_i"), check_key(key_j, "key_j")
    if ki == kj:
        raise JlawError("a latent loop needs two different variables")
    return gtsam.BetweenFactorVector(
        ki,
        kj,
        np.zeros(int(dim)),
        _model(int(dim), sigma, cauchy_scale, noise_model, "latent loop", kernel, base_sigma),
    )


def landmark_factor(key_z, key_m, dim, sigma=1.0, cauchy_scale=None, noise_model=None) -> gtsam.BetweenFactorVector:
    """Phi_lmk: z_t - m_k, tying a latent to a persistent latent landmark."""
    return gtsam.BetweenFactorVector(
        check_key(key_z, "key_z"),
        check_key(key_m, "key_m"),
        np.zeros(int(dim)),
        _model(int(dim), sigma, cauchy_scale, noise_model, "landmark"),
    )


def latent_prior(key, mean, sigma=1.0) -> gtsam.PriorFactorVector:
    """A weak Gaussian prior on a latent or landmark (e.g. to anchor a variable with no other term)."""
    m = check_vector(mean, "prior mean")
    return gtsam.PriorFactorVector(check_key(key, "key"), m, maybe_robust(m.shape[0], sigma, None))
