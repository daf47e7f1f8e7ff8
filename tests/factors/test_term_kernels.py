"""Checks found missing by planting bugs (issue 13): each fails when its bug is planted, against an independent
reference (the closed-form Cauchy loss, the paper's weighting), through the public ``jlaw_gtsam`` names.

- loops made Gaussian inside ``build_graph``    -> test_build_graph_terms_carry_their_cauchy_kernel
- ``weight_to_sigma`` returning base * sqrt(w)  -> test_weight_to_sigma_gives_the_papers_weighting
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import jlaw_gtsam as jl
from jlaw_gtsam import Z


def cauchy_loss(e, c):
    """GTSAM's Cauchy loss of a whitened residual norm e: c^2/2 log(1 + e^2/c^2)."""
    return 0.5 * c * c * np.log1p((e / c) ** 2)


# ============================================================== 1. the robust kernels of build_graph's terms


def paper_loss(r_norm, sigma, c):
    """The paper's robust term in GTSAM's scale: (1/sigma^2) c^2/2 log(1 + |r|^2/c^2), c on the raw residual."""
    return cauchy_loss(r_norm, c) / sigma**2


@pytest.mark.parametrize("kernel", ["paper", "inside"])
def test_build_graph_terms_carry_their_cauchy_kernel(kernel):
    rng = np.random.default_rng(0)
    T, D = 6, 3
    targets = rng.normal(size=(T, D))
    Z0 = targets + rng.normal(0, 2.0, size=(T, D))  # far from the targets: large residuals, where kernels matter
    loops = [(0, 5), (1, 4)]
    w = jl.TermWeights(obs_sigma=0.3, obs_cauchy=0.7, loop_sigma=0.2, loop_cauchy=0.5, kernel=kernel)
    built = jl.build_graph(steps=T, targets=targets, latent_loops=loops, weights=w, initial_latents=Z0)
    v = built.initial
    seen = {"obs": 0, "loop": 0}

    def want_of(r, sigma, c):
        if kernel == "paper":
            return paper_loss(np.linalg.norm(r), sigma, c)
        return cauchy_loss(np.linalg.norm(r / sigma), c)  # GTSAM's own: c on the whitened norm

    for i, term in enumerate(built.terms):
        f = built.graph.at(i)
        keys = [int(k) for k in f.keys()]
        if term == "obs":
            t = [s for s in range(T) if Z(s) == keys[0]][0]
            r, sigma, c = Z0[t] - targets[t], w.obs_sigma, w.obs_cauchy
        elif term == "loop":
            a, b = (next(s for s in range(T) if Z(s) == k) for k in keys)
            r, sigma, c = Z0[a] - Z0[b], w.loop_sigma, w.loop_cauchy
        else:
            continue
        e = np.linalg.norm(r / sigma)
        want = want_of(r, sigma, c)
        seen[term] += 1
        assert f.error(v) == pytest.approx(want, rel=1e-9), (
            f"{term} factor {i}: error {f.error(v):.6g}, {kernel} Cauchy closed form {want:.6g} "
            f"(Gaussian: {0.5 * e * e:.6g})"
        )
    assert seen == {"obs": T, "loop": len(loops)}
    # and a Gaussian term (cauchy None) is plain 0.5 e^2
    g = jl.build_graph(
        steps=T,
        targets=targets,
        latent_loops=loops,
        initial_latents=Z0,
        weights=jl.TermWeights(obs_sigma=0.3, obs_cauchy=None, loop_sigma=0.2, loop_cauchy=None),
    )
    i = g.terms.index("loop")
    e = np.linalg.norm((Z0[0] - Z0[5]) / 0.2)
    assert g.graph.at(i).error(g.initial) == pytest.approx(0.5 * e * e, rel=1e-9)


# ============================================================== 2. weight_to_sigma


@pytest.mark.parametrize("weight", [0.25, 3.0, 20.0])
@pytest.mark.parametrize("base", [0.5, 2.0])
def test_weight_to_sigma_gives_the_papers_weighting(weight, base):
    """GTSAM's 0.5 ||r / sigma||^2 with sigma = weight_to_sigma(w, s) must equal 0.5 * w * ||r / s||^2."""
    rng = np.random.default_rng(1)
    D = 4
    r = rng.normal(size=D)
    f = gtsam.PriorFactorVector(0, np.zeros(D), jl.gaussian(D, jl.weight_to_sigma(weight, base)))
    v = gtsam.Values()
    v.insert(0, r)
    assert f.error(v) == pytest.approx(0.5 * weight * np.dot(r, r) / base**2, rel=1e-12)
    assert jl.sigma_to_weight(jl.weight_to_sigma(weight, base), base) == pytest.approx(weight, rel=1e-12)
