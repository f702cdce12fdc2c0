"""Reconstructing a law on [0, H] from N moments, and the exact W1 used to score it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.integrate import quad, simpson
from scipy.special import beta as beta_fn

from distalign.errors import UserError
from distalign.sketches.density import (
    gauss_quadrature_law,
    maxent_density,
    w1_discrete,
    w1_to_discrete,
)

H = 10.0


def beta_psi(a: float, b: float, N: int) -> np.ndarray:
    """Normalized moments psi_n = E[Z^n]/H^(n-1) of Z = H * Beta(a, b)."""
    n = np.arange(1, N + 1)
    return H * beta_fn(a + n, b) / beta_fn(a, b)


def discrete_psi(atoms: np.ndarray, probs: np.ndarray, N: int) -> np.ndarray:
    n = np.arange(1, N + 1)
    return (atoms[None, :] ** n[:, None]) @ probs / H ** (n - 1)


def unit_moments_of(x: np.ndarray, density: np.ndarray, N: int) -> np.ndarray:
    return np.array([simpson(density * (x / H) ** n, x=x) for n in range(1, N + 1)])


# ---------------------------------------------------------------- maximum entropy


@pytest.mark.parametrize("N", range(1, 9))
def test_maxent_of_uniform_moments_is_uniform(N: int) -> None:
    psi = H / np.arange(2, N + 2)  # E[Z^n]/H^(n-1) = H/(n+1) for Z ~ U[0, H]
    result = maxent_density(psi, H)
    assert result.converged
    assert result.x[0] == 0.0 and result.x[-1] == H
    np.testing.assert_allclose(result.density, 1.0 / H, rtol=1e-6)


@pytest.mark.parametrize("N", range(1, 9))
@pytest.mark.parametrize("shape", [(2.0, 5.0), (0.7, 0.9), (5.0, 1.5)])
def test_maxent_matches_the_given_moments(N: int, shape: tuple[float, float]) -> None:
    psi = beta_psi(*shape, N)
    result = maxent_density(psi, H)
    assert result.converged and result.moment_error <= 1e-9
    assert np.all(result.density >= 0)
    assert abs(simpson(result.density, x=result.x) - 1.0) < 1e-12
    target = psi / H
    np.testing.assert_allclose(unit_moments_of(result.x, result.density, N), target, atol=1e-9)
    # Independently of the solver's Simpson rule: the continuous density its coefficients
    # define, p(u) ∝ exp(sum lambda_n u^n), integrated adaptively.
    expo = np.r_[result.coefficients[::-1], 0.0]
    unnorm = lambda u: np.exp(np.polyval(expo, u))  # noqa: E731
    Z = quad(unnorm, 0, 1, epsabs=0, epsrel=1e-13, limit=200)[0]
    continuous = [
        quad(lambda u, n=n: u**n * unnorm(u), 0, 1, epsabs=0, epsrel=1e-13, limit=200)[0] / Z
        for n in range(1, N + 1)
    ]
    np.testing.assert_allclose(continuous, target, atol=1e-6)


@pytest.mark.parametrize("coef", [(3.0,), (-4.0,), (2.0, -5.0), (1.0, 2.0, -4.0)])
def test_maxent_recovers_an_exponential_family_density(coef: tuple[float, ...]) -> None:
    """p(u) ∝ exp(sum lambda_n u^n) *is* the max-entropy law of its own moments."""
    lam = np.array(coef)
    unnorm = lambda u: np.exp(np.polyval(np.r_[lam[::-1], 0.0], u))  # noqa: E731
    Z = quad(unnorm, 0, 1, epsabs=0, epsrel=1e-13)[0]
    mu = np.array(
        [quad(lambda u, n=n: u**n * unnorm(u), 0, 1, epsabs=0, epsrel=1e-13)[0] / Z
         for n in range(1, len(lam) + 1)]
    )
    result = maxent_density(mu * H, H)
    assert result.converged
    np.testing.assert_allclose(result.coefficients, lam, atol=1e-5)
    np.testing.assert_allclose(result.density, unnorm(result.x / H) / Z / H, rtol=1e-5)


def test_maxent_rejects_infeasible_and_boundary_moments() -> None:
    with pytest.raises(UserError, match="not those of any law"):
        maxent_density([0.5 * H, 0.1 * H], H)  # negative variance
    two_atoms = discrete_psi(np.array([2.0, 7.0]), np.array([0.4, 0.6]), 4)
    with pytest.raises(UserError, match="boundary"):
        maxent_density(two_atoms, H)  # only that 2-atom law has these 4 moments
    with pytest.raises(UserError, match="boundary"):
        maxent_density([0.0], H)  # delta_0


@pytest.mark.parametrize(
    "call",
    [
        lambda: maxent_density([[5.0, 30.0]], H),  # one vector only
        lambda: maxent_density([5.0], H, n_grid=1000),  # Simpson needs an odd grid
        lambda: maxent_density([5.0], 0.0),
        lambda: maxent_density([], H),
        lambda: maxent_density([np.nan], H),
        lambda: gauss_quadrature_law([5.0, 30.0], H, radau="middle"),
        lambda: gauss_quadrature_law([5.0, 60.0], H),  # E[Z^2] > H E[Z]
        lambda: gauss_quadrature_law([[5.0, 30.0]], H),
        lambda: w1_discrete([0.0, 1.0], [0.5, 0.6], [0.0], [1.0]),
        lambda: w1_discrete([0.0, 1.0], [1.5, -0.5], [0.0], [1.0]),
        lambda: w1_discrete([], [], [0.0], [1.0]),
        lambda: w1_to_discrete([0.0, 1.0], [1.0, -1.0], [0.5], [1.0]),
        lambda: w1_to_discrete([1.0, 0.0], [1.0, 1.0], [0.5], [1.0]),
        lambda: w1_to_discrete([0.0, 1.0], [0.0, 0.0], [0.5], [1.0]),
    ],
)
def test_bad_input_raises_user_error(call) -> None:
    with pytest.raises(UserError):
        call()


# ---------------------------------------------------------------- Gauss quadrature


@pytest.mark.parametrize("N", range(1, 9))
def test_gauss_rule_reproduces_moments_up_to_2k_minus_1(N: int) -> None:
    rng = np.random.default_rng(N)
    atoms, probs = rng.uniform(0, H, 25), rng.dirichlet(np.ones(25))
    k = (N + 1) // 2
    psi = discrete_psi(atoms, probs, N)
    nodes, weights = gauss_quadrature_law(psi, H)
    assert nodes.size == k
    assert np.all(np.diff(nodes) > 0) and nodes[0] >= 0 and nodes[-1] <= H
    assert np.all(weights > 0) and abs(weights.sum() - 1) < 1e-14
    matched = discrete_psi(nodes, weights, 2 * k - 1)
    np.testing.assert_allclose(matched / H, discrete_psi(atoms, probs, 2 * k - 1) / H, atol=1e-10)
    if N % 2 == 0:  # the plain rule does not see m_N, and does not match it
        assert abs(discrete_psi(nodes, weights, N)[-1] - psi[-1]) > 1e-6


@pytest.mark.parametrize("N", [2, 4, 6, 8])
@pytest.mark.parametrize("radau", ["lower", "upper"])
def test_gauss_radau_rule_uses_every_moment(N: int, radau: str) -> None:
    rng = np.random.default_rng(20 + N)
    atoms, probs = rng.uniform(0, H, 25), rng.dirichlet(np.ones(25))
    psi = discrete_psi(atoms, probs, N)
    nodes, weights = gauss_quadrature_law(psi, H, radau=radau)
    assert nodes.size == N // 2 + 1
    assert nodes[0] == 0.0 if radau == "lower" else nodes[-1] == H
    assert np.all(weights > 0) and abs(weights.sum() - 1) < 1e-14
    np.testing.assert_allclose(discrete_psi(nodes, weights, N) / H, psi / H, atol=1e-10)


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_gauss_rule_recovers_a_k_atom_law(k: int) -> None:
    rng = np.random.default_rng(30 + k)
    atoms = np.sort(rng.uniform(0.05 * H, 0.95 * H, k))
    probs = rng.dirichlet(2 * np.ones(k))
    for N in (2 * k, 2 * k + 1, 2 * k + 3):  # exactly enough, and more (boundary) moments
        nodes, weights = gauss_quadrature_law(discrete_psi(atoms, probs, N), H)
        assert nodes.size == k
        np.testing.assert_allclose(nodes / H, atoms / H, atol=1e-8)
        np.testing.assert_allclose(weights, probs, atol=1e-8)


# ---------------------------------------------------------------- W1


def test_w1_discrete_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.uniform(-3, 5, 7), rng.uniform(0, 4, 4)
        p, q = rng.dirichlet(np.ones(7)), rng.dirichlet(np.ones(4))
        expected = stats.wasserstein_distance(a, b, p, q)
        assert w1_discrete(a, p, b, q) == pytest.approx(expected, rel=1e-12, abs=1e-14)
    assert w1_discrete([1.0], [1.0], [1.0], [1.0]) == 0.0


def test_w1_to_discrete_closed_form_and_brute_force() -> None:
    x = np.linspace(0, H, 11)  # coarse: the CDF is linear on each cell
    uniform = np.full(x.shape, 1 / H)
    for c in (0.0, 2.5, 5.0, 7.3, H):  # W1(U[0, H], delta_c) = (c^2 + (H - c)^2) / (2H)
        expected = (c**2 + (H - c) ** 2) / (2 * H)
        assert w1_to_discrete(x, uniform, [c], [1.0]) == pytest.approx(expected, rel=1e-12)
    assert w1_to_discrete(x, uniform, [-2.0], [1.0]) == pytest.approx(5.0 + 2.0, rel=1e-12)
    # F - G changes sign inside a single cell: U[0, H] vs (delta_0 + delta_H) / 2 is H / 4.
    two_point = w1_to_discrete([0.0, H], [1 / H, 1 / H], [0.0, H], [0.5, 0.5])
    assert two_point == pytest.approx(H / 4, rel=1e-12)

    rng = np.random.default_rng(1)
    x = np.sort(np.r_[0.0, rng.uniform(0, H, 30), H])
    density = rng.uniform(0.0, 1.0, x.size)
    atoms = np.r_[rng.uniform(-1, H + 1, 6), x[5]]
    probs = rng.dirichlet(np.ones(atoms.size))
    cdf = np.r_[0.0, np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(x))]
    cdf /= cdf[-1]
    fine = np.linspace(-1.5, H + 1.5, 400_001)
    F = np.interp(fine, x, cdf, left=0.0, right=1.0)
    order = np.argsort(atoms)
    G = np.r_[0.0, np.cumsum(probs[order])][np.searchsorted(atoms[order], fine, side="right")]
    brute = np.trapezoid(np.abs(F - G), fine)
    assert w1_to_discrete(x, density, atoms, probs) == pytest.approx(brute, rel=1e-4)


# ---------------------------------------------------------------- reconstruction quality


@pytest.fixture(scope="module")
def beta25_truth() -> tuple[np.ndarray, np.ndarray]:
    """Z = H Beta(2, 5) as 20000 equal-mass quantile-midpoint atoms (W1 error ~1e-5)."""
    M = 20_000
    return stats.beta(2, 5, scale=H).ppf((np.arange(M) + 0.5) / M), np.full(M, 1.0 / M)


def test_reconstruction_w1_decreases_with_more_moments(beta25_truth) -> None:
    atoms, probs = beta25_truth
    Ns = range(2, 9)
    maxent, radau, gauss = [], [], []
    for N in Ns:
        psi = beta_psi(2.0, 5.0, N)
        result = maxent_density(psi, H)
        assert result.converged
        maxent.append(w1_to_discrete(result.x, result.density, atoms, probs))
        radau.append(w1_discrete(*gauss_quadrature_law(psi, H, radau="lower"), atoms, probs))
        gauss.append(w1_discrete(*gauss_quadrature_law(psi, H), atoms, probs))
    maxent, radau, gauss = map(np.array, (maxent, radau, gauss))
    # Every added moment helps, by a visible margin (not rounding).
    assert np.all(maxent[1:] < 0.9 * maxent[:-1]), maxent
    assert np.all(radau[1:] < 0.99 * radau[:-1]), radau
    assert maxent[-1] < 0.01 * H and maxent[-1] < 0.1 * maxent[0]
    # The plain Gauss rule gains only at odd N: N = 2k and 2k - 1 give the same k nodes.
    assert np.all(gauss[1::2] < 0.9 * gauss[0::2][: len(gauss[1::2])]), gauss
    np.testing.assert_allclose(gauss[2::2], gauss[1::2][: len(gauss[2::2])], rtol=1e-6)
