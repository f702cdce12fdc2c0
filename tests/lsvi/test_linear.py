"""The closed-form width of the confidence ellipsoid, Sherman-Morrison and tie-breaking."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from distalign.lsvi.linear import ellipsoid_width, greedy_random_ties, sherman_morrison


def test_width_matches_brute_force_maximisation():
    """max_{f,g in C} f^(1)(x) - g^(1)(x) over C = {sum_n ||W_n - W~_n||_Lambda^2 <= beta}."""
    rng = np.random.default_rng(0)
    d, N, beta = 4, 3, 2.5
    X = rng.normal(size=(30, d))
    Lam = X.T @ X + 0.5 * np.eye(d)
    Linv = np.linalg.inv(Lam)
    phi = rng.normal(size=d)
    closed = ellipsoid_width(phi[None], Linv, beta)[0]
    # numerical maximisation of f^(1) - g^(1) over the joint (f, g) parameters
    def neg(z):
        U, V = z[: N * d].reshape(N, d), z[N * d:].reshape(N, d)
        return -(U[0] - V[0]) @ phi

    cons = [{"type": "ineq", "fun": lambda z, k=k: beta - sum(
        w @ Lam @ w for w in z[k * N * d:(k + 1) * N * d].reshape(N, d))} for k in (0, 1)]
    best = -min(minimize(neg, rng.normal(size=2 * N * d) * 0.1, constraints=cons,
                         method="SLSQP").fun for _ in range(3))
    assert best == pytest.approx(closed, rel=1e-5)
    # and no point of C does better (random directions on the boundary)
    L = np.linalg.cholesky(Linv)
    u = L @ rng.normal(size=(d, 20_000))
    u *= np.sqrt(beta) / np.sqrt(np.einsum("dn,de,en->n", u, Lam, u))
    assert 2 * np.max(phi @ u) <= closed + 1e-9


def test_sherman_morrison_tracks_the_inverse():
    rng = np.random.default_rng(1)
    d = 6
    Lam = 0.3 * np.eye(d)
    Linv = np.linalg.inv(Lam)
    for _ in range(2000):
        x = rng.normal(size=d)
        Lam += np.outer(x, x)
        sherman_morrison(Linv, x)
    assert np.allclose(Linv, np.linalg.inv(Lam), rtol=1e-8, atol=1e-12)


def test_ties_are_broken_uniformly_and_only_among_maximisers():
    Q = np.array([[1.0, 3.0, 3.0, 0.0, 3.0]])
    rng = np.random.default_rng(2)
    picks = np.array([greedy_random_ties(Q, rng.random(1))[0] for _ in range(3000)])
    assert set(picks) == {1, 2, 4}
    assert np.allclose(np.bincount(picks, minlength=5)[[1, 2, 4]] / 3000, 1 / 3, atol=0.04)
    assert greedy_random_ties(np.array([[0.0, 2.0, 1.0]]), np.array([0.99]))[0] == 1
