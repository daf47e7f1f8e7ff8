"""Noise models for the six J-LAW terms, with the paper's weights expressed as sigmas.

The paper writes the objective as a weighted sum ``lambda_k * Phi_k`` with
``Phi_k = sum ||r||^2``. GTSAM minimises ``0.5 * sum ||r / sigma||^2``, so a
term of weight ``lambda`` on a residual with base standard deviation ``s`` is
the noise model with ``sigma = s / sqrt(lambda)`` (a constant factor of 0.5 on
every term does not move the optimum). `weight_to_sigma` and
`sigma_to_weight` do that conversion and nothing else.

Robust terms (`robust_term`) come in three parameterisations of the Cauchy
kernel, derived in docs/equations.md ("Robust terms: where λ and c sit"):

- ``"paper"``: ``λ ρ_c(‖r‖²)``, the weight outside the kernel and the scale
  ``c`` on the *raw* residual (the paper's Φ_obs and Φ_loop);
- ``"outside"``: ``λ ρ_c(‖r / base‖²)``, the weight outside, ``c`` on the
  residual whitened by the base sigma (the observation sigma);
- ``"inside"``: ``ρ_c(λ ‖r / base‖²)``, GTSAM's own convention with the weight
  inside the kernel and ``c`` on the term-whitened norm (this package's
  parameterisation before issue 15).

All three are GTSAM's ``Robust(Cauchy(k), Isotropic(sigma))`` with the same
``sigma = base / sqrt(λ)``; only ``k`` differs (``c / sigma``, ``c sqrt(λ)``,
``c``), so the Gaussian limit (c -> inf) is the same term.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_positive

#: the one default Cauchy scale of the package (observation and latent-loop terms)
DEFAULT_CAUCHY = 1.0
#: where the weight and the Cauchy scale of a robust term sit (see the module docstring)
KERNELS = ("paper", "outside", "inside")
DEFAULT_KERNEL = "paper"


def weight_to_sigma(weight: float, base_sigma: float = 1.0) -> float:
    """sigma such that GTSAM's 0.5*||r/sigma||^2 equals the paper's weight * ||r/base_sigma||^2 (up to 0.5)."""
    return check_positive(base_sigma, "base_sigma") / math.sqrt(check_positive(weight, "weight"))


def sigma_to_weight(sigma: float, base_sigma: float = 1.0) -> float:
    return (check_positive(base_sigma, "base_sigma") / check_positive(sigma, "sigma")) ** 2


def gaussian(dim: int, sigma) -> gtsam.noiseModel.Base:
    """Isotropic (scalar sigma) or diagonal (vector of sigmas) Gaussian noise."""
    if int(dim) <= 0:
        raise JlawError(f"noise dimension must be positive, got {dim}")
    s = np.asarray(sigma, dtype=float)
    if s.ndim == 0:
        return gtsam.noiseModel.Isotropic.Sigma(int(dim), check_positive(float(s), "sigma"))
    if s.shape != (int(dim),):
        raise JlawError(f"sigmas have shape {s.shape}, expected ({dim},)")
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise JlawError("every sigma must be positive and finite")
    return gtsam.noiseModel.Diagonal.Sigmas(s)


def cauchy(dim: int, sigma, scale: float) -> gtsam.noiseModel.Base:
    """Gaussian noise wrapped in GTSAM's Cauchy M-estimator of scale ``scale`` (on the whitened norm)."""
    return gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Cauchy.Create(check_positive(scale, "Cauchy scale")), gaussian(dim, sigma)
    )


def maybe_robust(dim: int, sigma, scale: float | None) -> gtsam.noiseModel.Base:
    """Cauchy-robust if ``scale`` is given, plain Gaussian if it is None."""
    return gaussian(dim, sigma) if scale is None else cauchy(dim, sigma, scale)


def kernel_scale(sigma, scale: float, kernel: str = DEFAULT_KERNEL, base_sigma: float | None = None) -> float:
    """The scale ``k`` of GTSAM's Cauchy (on the whitened norm ``‖r / sigma‖``) that gives ``kernel``'s term.

    ``sigma`` is the term's sigma (``base_sigma / sqrt(λ)``); ``base_sigma`` (default ``sigma``, i.e. λ = 1)
    the sigma a weight is relative to. ``"paper"`` needs an isotropic (scalar) sigma.
    """
    c = check_positive(scale, "Cauchy scale")
    if kernel not in KERNELS:
        raise JlawError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    if kernel == "inside":
        return c
    s = np.asarray(sigma, dtype=float)
    if s.ndim != 0:
        if kernel == "paper" or base_sigma is None:
            raise JlawError(f"the {kernel!r} Cauchy kernel needs a scalar sigma, got shape {s.shape}")
    if kernel == "paper":
        return c / check_positive(float(s), "sigma")
    base = float(s) if base_sigma is None else check_positive(base_sigma, "base_sigma")
    ratio = base / s  # sqrt(λ) per axis; the outside form needs one λ for the term
    if np.ndim(ratio) and not np.allclose(ratio, ratio.flat[0]):
        raise JlawError("the 'outside' Cauchy kernel needs sigmas proportional to the base sigma")
    return c * float(np.ravel(ratio)[0])


def robust_term(
    dim: int, sigma, scale: float | None, kernel: str = DEFAULT_KERNEL, base_sigma: float | None = None
) -> gtsam.noiseModel.Base:
    """The noise model of a term of sigma ``sigma`` with a Cauchy kernel of scale ``scale`` placed as ``kernel``
    says (plain Gaussian when ``scale`` is None). GTSAM error of a residual r (isotropic sigma)::

        paper:    λ/base² · c²/2 · log(1 + ‖r‖²/c²)
        outside:  λ       · c²/2 · log(1 + ‖r/base‖²/c²)
        inside:            c²/2 · log(1 + λ‖r/base‖²/c²)      with λ = (base/sigma)²
    """
    if scale is None:
        return gaussian(dim, sigma)
    return cauchy(dim, sigma, kernel_scale(sigma, scale, kernel, base_sigma))


def check_noise_model(model, dim: int | None, what: str) -> gtsam.noiseModel.Base:
    if not isinstance(model, gtsam.noiseModel.Base):
        raise JlawError(f"{what}: noise_model must be a gtsam.noiseModel, got {type(model).__name__}")
    if dim is not None and model.dim() != dim:
        raise JlawError(f"{what}: noise model has dimension {model.dim()}, expected {dim}")
    sig = np.asarray(base_gaussian(model).sigmas())
    if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
        raise JlawError(f"{what}: noise model has non-positive or non-finite sigmas {sig}")
    return model


def base_gaussian(model) -> gtsam.noiseModel.Base:
    """The Gaussian inside a robust model, or the model itself."""
    return model.noise() if isinstance(model, gtsam.noiseModel.Robust) else model


def clone_noise_model(model: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    """A new noise-model object equal to ``model`` (a robust model shares its m-estimator)."""
    if isinstance(model, gtsam.noiseModel.Robust):
        return gtsam.noiseModel.Robust.Create(model.robust(), clone_noise_model(model.noise()))
    if isinstance(model, gtsam.noiseModel.Unit):
        return gtsam.noiseModel.Unit.Create(int(model.dim()))
    if isinstance(model, gtsam.noiseModel.Isotropic):
        return gtsam.noiseModel.Isotropic.Sigma(int(model.dim()), float(model.sigma()))
    if isinstance(model, gtsam.noiseModel.Diagonal):
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(model.sigmas()), False)
    if isinstance(model, gtsam.noiseModel.Gaussian):
        return gtsam.noiseModel.Gaussian.SqrtInformation(np.asarray(model.R()), False)
    raise JlawError(f"unsupported noise model {type(model).__name__} for a learned factor")


def scaled(model, factor: float) -> gtsam.noiseModel.Base:
    """The same noise model with every sigma multiplied by ``factor`` (robust kernel kept).

    Used by IRLS: a weight ``c`` on a term is ``scaled(model, 1/sqrt(c))``.
    """
    f = check_positive(factor, "scale factor")
    base = base_gaussian(model)
    if isinstance(base, gtsam.noiseModel.Diagonal) or type(base) is gtsam.noiseModel.Isotropic:
        new = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(base.sigmas()) * f)
    else:
        new = gtsam.noiseModel.Gaussian.SqrtInformation(np.asarray(base.R()) / f)
    if isinstance(model, gtsam.noiseModel.Robust):
        return gtsam.noiseModel.Robust.Create(model.robust(), new)
    return new
