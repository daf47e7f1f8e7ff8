"""Latent-space terms built from native GTSAM factors: observation, loop closure, landmark."""

from __future__ import annotations

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_key, check_vector
from jlaw_gtsam.factors.noise import check_noise_model, maybe_robust

DEFAULT_CAUCHY = 1.0


def _model(dim, sigma, cauchy_scale, noise_model, what):
    if noise_model is not None:
        return check_noise_model(noise_model, dim, what)
    return maybe_robust(dim, sigma, cauchy_scale)


def observation_factor(
    key_z, target, sigma=1.0, cauchy_scale=DEFAULT_CAUCHY, noise_model=None
) -> gtsam.PriorFactorVector:
    """Phi_obs: z_t against the frozen encoder target E(o_t), Cauchy-robust by default."""
    t = check_vector(target, "observation target")
    return gtsam.PriorFactorVector(
        check_key(key_z, "key_z"), t, _model(t.shape[0], sigma, cauchy_scale, noise_model, "observation")
    )


def latent_loop_factor(
    key_i, key_j, dim, sigma=1.0, cauchy_scale=DEFAULT_CAUCHY, noise_model=None
) -> gtsam.BetweenFactorVector:
    """Phi_loop: z_i - z_j for a proposed revisit, Cauchy-robust by default against false loops."""
    ki, kj = check_key(key_i, "key_i"), check_key(key_j, "key_j")
    if ki == kj:
        raise JlawError("a latent loop needs two different variables")
    return gtsam.BetweenFactorVector(
        ki, kj, np.zeros(int(dim)), _model(int(dim), sigma, cauchy_scale, noise_model, "latent loop")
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
