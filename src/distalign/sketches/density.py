"""Return laws on [0, H] rebuilt from N moments, and exact W1 distances to score them.

A moment sketch psi_{1:N} (SF-LSVI, dissertation Ch. 4) does not determine a law: every
interior point of the moment space is matched by infinitely many. Two canonical choices are
built here, both from a single moment vector (shape (N,), conventions as in
:mod:`distalign.sketches.moment_space`):

* :func:`maxent_density` -- the smoothest one, the maximum-entropy density;
* :func:`gauss_quadrature_law` -- the most concentrated one, the Gauss (or Gauss-Radau)
  rule, i.e. a canonical/principal representation of the truncated Hausdorff problem.

:func:`w1_to_discrete` and :func:`w1_discrete` compute W1 = int |F - G| exactly for the
piecewise-linear / step CDFs involved, so reconstructions can be compared with a true law.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
from numpy.polynomial import Legendre, Polynomial
from scipy.optimize import minimize

from distalign.errors import require
from distalign.sketches.moment_space import feasibility_margin, to_unit_moments

__all__ = [
    "MaxEntDensity",
    "gauss_quadrature_law",
    "maxent_density",
    "w1_discrete",
    "w1_to_discrete",
]


class MaxEntDensity(NamedTuple):
    """Result of :func:`maxent_density` (unpacks as a tuple in this order).

    x: uniform grid on [0, H]; density: p(x) on it (integrates to 1 by Simpson's rule);
    moment_error: max_n |E_p[(Z/H)^n] - mu_n| in unit moments (Simpson quadrature on x);
    converged: whether moment_error <= moment_tol;
    coefficients: lambda_1..lambda_N of p(x) ∝ exp(sum_n lambda_n (x/H)^n).
    """

    x: np.ndarray
    density: np.ndarray
    moment_error: float
    converged: bool
    coefficients: np.ndarray


def _single_vector(psi: np.ndarray | list | tuple, H: float, normalized: bool) -> np.ndarray:
    """Unit moments of one moment vector (shape (N,)), validated."""
    mu = to_unit_moments(psi, H, normalized)
    require(mu.ndim == 1, f"expected one moment vector of shape (N,), got shape {mu.shape}")
    return mu


def _shifted_legendre_coefficients(N: int) -> np.ndarray:
    """C[n, k]: monomial coefficients of the shifted Legendre polynomial P_n(2u - 1)."""
    C = np.zeros((N + 1, N + 1))
    for n in range(N + 1):
        poly = Legendre.basis(n, domain=[0.0, 1.0]).convert(
            kind=Polynomial, domain=[-1.0, 1.0], window=[-1.0, 1.0]
        )
        C[n, : len(poly.coef)] = poly.coef
    return C


def maxent_density(
    psi: np.ndarray | list | tuple,
    H: float,
    normalized: bool = True,
    n_grid: int = 1001,
    boundary_tol: float = 1e-10,
    gtol: float = 1e-12,
    maxiter: int = 500,
    moment_tol: float = 1e-9,
) -> MaxEntDensity:
    """Maximum-entropy density on [0, H] with the given first N moments.

    Why: among all laws matching a moment sketch, the max-entropy one adds the least
    information (Mead & Papanicolaou 1984, "Maximum entropy in the problem of moments",
    J. Math. Phys. 25). Its form is p(x) ∝ exp(sum_n lambda_n (x/H)^n); lambda minimises the
    convex dual log Z(lambda) - lambda . mu (gradient: E_lambda[u^n] - mu_n; Hessian: the
    covariance of the basis under p_lambda), solved with scipy's ``trust-exact`` Newton
    method on [0, 1]. The exponent is expanded in shifted Legendre polynomials instead of
    monomials -- the same family of densities, but the Hessian is then near-diagonal close
    to the uniform law instead of a Hilbert-like matrix with condition ~1e10 at N = 8.

    Integrals use composite Simpson quadrature on ``n_grid`` (odd) uniform points, accurate
    to O(n_grid^-4) for smooth densities, so e.g. uniform moments give the uniform density
    to ~1e-12 (the trapezoid rule's O(h^2) moment bias would tilt it by ~1e-4 at N = 8).
    trust-exact stops when its trust-region ratio can no longer be measured in double
    precision (f changes by < 1e-16 near the optimum); a few plain Newton steps, each kept
    only if it shrinks the gradient, then polish the dual to ``gtol``.

    A density exists only for interior points of the moment space: infeasible moments
    raise UserError, and so do boundary ones (feasibility margin <= ``boundary_tol``),
    whose only representing law is atomic -- use :func:`gauss_quadrature_law` for those.
    Close to the boundary lambda diverges and the grid cannot resolve p; the result then
    reports ``converged=False`` (moments not matched to ``moment_tol``) and the achieved
    ``moment_error``, which callers should check.
    """
    mu = _single_vector(psi, H, normalized)
    require(
        int(n_grid) == n_grid and n_grid >= 3 and n_grid % 2 == 1,
        f"n_grid must be an odd integer >= 3 (Simpson rule), got {n_grid}",
    )
    N = mu.shape[0]
    margin = float(feasibility_margin(mu, 1.0))
    require(margin >= -1e-9, f"moments are not those of any law on [0, H] (margin {margin:.3g})")
    require(
        margin > boundary_tol,
        f"moments lie on the boundary of the moment space (margin {margin:.3g}): the only "
        "law with them is atomic, so no maximum-entropy density exists; use "
        "gauss_quadrature_law",
    )
    u = np.linspace(0.0, 1.0, int(n_grid))
    qw = np.full(u.shape, 2.0)
    qw[1::2] = 4.0
    qw[[0, -1]] = 1.0
    qw *= (u[1] - u[0]) / 3.0
    log_qw = np.log(qw)
    C = _shifted_legendre_coefficients(N)[1:]  # (N, N+1), rows P_1..P_N
    powers = u[None, :] ** np.arange(N + 1)[:, None]  # (N+1, G)
    phi = C @ powers  # (N, G) Legendre basis on the grid
    target = C @ np.concatenate([[1.0], mu])  # Legendre moments E[P_n(2Z/H - 1)]

    def weights(lam: np.ndarray) -> tuple[float, np.ndarray]:
        s = lam @ phi + log_qw
        smax = float(np.max(s))
        e = np.exp(s - smax)
        total = float(e.sum())
        return smax + np.log(total), e / total

    def fun(lam: np.ndarray) -> tuple[float, np.ndarray]:
        log_z, w = weights(lam)
        return log_z - lam @ target, phi @ w - target

    def hess(lam: np.ndarray) -> np.ndarray:
        _, w = weights(lam)
        mean = phi @ w
        return (phi * w) @ phi.T - np.outer(mean, mean)

    lam = np.zeros(N)  # the uniform law
    grad = fun(lam)[1]
    # trust-exact breaks down (NaN from its initial-radius heuristic) when started at a
    # near-zero gradient; there, plain Newton below is already in its quadratic regime.
    if np.max(np.abs(grad)) > 1e-6:
        try:
            with np.errstate(all="ignore"):
                res = minimize(
                    fun,
                    lam,
                    jac=True,
                    hess=hess,
                    method="trust-exact",
                    options={"gtol": gtol, "maxiter": int(maxiter)},
                )
            if np.all(np.isfinite(res.x)):
                lam = res.x
                grad = fun(lam)[1]
        except (ValueError, np.linalg.LinAlgError):
            pass  # keep the uniform start; Newton below, then moment_error tells
    for _ in range(20):  # Newton polish, see docstring
        if np.max(np.abs(grad)) <= gtol:
            break
        try:
            step = np.linalg.solve(hess(lam), grad)
        except np.linalg.LinAlgError:
            break
        new_grad = fun(lam - step)[1]
        if not np.all(np.isfinite(new_grad)) or np.max(np.abs(new_grad)) >= np.max(np.abs(grad)):
            break
        lam, grad = lam - step, new_grad
    _, w = weights(lam)
    density_u = w / qw  # quadrature weights -> point values of the density on [0, 1]
    achieved = powers[1:] @ w
    moment_error = float(np.max(np.abs(achieved - mu)))
    coefficients = (lam @ C)[1:]  # monomial coefficients; the constant goes into log Z
    return MaxEntDensity(
        x=u * float(H),
        density=density_u / float(H),
        moment_error=moment_error,
        converged=moment_error <= moment_tol,
        coefficients=coefficients,
    )


def _gauss_rule(m: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Gauss rule of a positive measure on [0, 1] from its moments m_0..m_{2k-1}.

    Chebyshev algorithm (Gautschi 2004, *Orthogonal Polynomials: Computation and
    Approximation*, Alg. 2.1) for the three-term recurrence, then Golub & Welsch (1969,
    "Calculation of Gauss quadrature rules", Math. Comp. 23): nodes are the eigenvalues of
    the Jacobi matrix, weights m_0 times the squared first eigenvector components. If the
    measure has fewer than k atoms, sigma_{j,j} = ||pi_j||^2 vanishes (relative to its
    bound 4^-j on [0, 1]) and the rule stops at j nodes, which then reproduce *all* moments.
    """
    n = len(m) // 2
    if m[0] <= 0.0:
        return np.zeros(0), np.zeros(0)
    alpha = np.zeros(n)
    beta = np.zeros(n)
    sig_prev = np.zeros(2 * n)
    sig = m[: 2 * n].astype(float).copy()
    alpha[0] = m[1] / m[0]
    beta[0] = m[0]
    used = 1
    for j in range(1, n):
        new = np.zeros(2 * n)
        ls = np.arange(j, 2 * n - j)
        new[ls] = sig[ls + 1] - alpha[j - 1] * sig[ls] - beta[j - 1] * sig_prev[ls]
        if new[j] <= tol * m[0] * 4.0 ** (-j):
            break
        alpha[j] = new[j + 1] / new[j] - sig[j] / sig[j - 1]
        beta[j] = new[j] / sig[j - 1]
        sig_prev, sig = sig, new
        used = j + 1
    jac = np.diag(alpha[:used])
    if used > 1:
        off = np.sqrt(beta[1:used])
        jac += np.diag(off, 1) + np.diag(off, -1)
    nodes, vecs = np.linalg.eigh(jac)
    return nodes, m[0] * vecs[0] ** 2


def gauss_quadrature_law(
    psi: np.ndarray | list | tuple,
    H: float,
    normalized: bool = True,
    radau: Literal["lower", "upper"] | None = None,
    tol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete law on [0, H] with few atoms matching the moment sketch (Golub-Welsch).

    Which moments are matched (with m_0 = 1 and k = ceil(N / 2)):

    * N odd (N = 2k - 1): the k-node Gauss rule, matching m_0..m_{2k-1} = all given moments;
    * N even, ``radau=None``: the same k-node Gauss rule, matching m_0..m_{N-1}; m_N is
      *not* used (k nodes have 2k free parameters, one short of N + 1 moments);
    * N even, ``radau="lower"``/``"upper"``: the Gauss-Radau rule, k interior nodes plus a
      node fixed at 0 / at H, matching all moments m_0..m_N. These are the lower/upper
      principal representations of Krein & Nudelman (1977, Ch. III). Built as the Gauss
      rule of x dmu (moments m_1..m_N) resp. (1 - x) dmu, re-weighted by 1/x resp.
      1/(1 - x), with the remaining mass on the fixed node.

    Moments on the boundary of the moment space (laws with fewer atoms) give fewer nodes
    (the recurrence is cut where ||pi_j||^2 <= tol 4^-j); a law with j <= k atoms is then
    recovered exactly. ``radau`` is ignored for odd N. Infeasible moments raise UserError.
    Returns (atoms, probs), sorted by atom, atoms in [0, H], probs > 0 summing to 1.
    """
    mu = _single_vector(psi, H, normalized)
    require(radau in (None, "lower", "upper"), f"radau must be None, 'lower' or 'upper': {radau}")
    N = mu.shape[0]
    margin = float(feasibility_margin(mu, 1.0))
    require(margin >= -1e-9, f"moments are not those of any law on [0, H] (margin {margin:.3g})")
    m = np.concatenate([[1.0], mu])
    if N % 2 == 1 or radau is None:
        k = (N + 1) // 2
        nodes, probs = _gauss_rule(m[: 2 * k], tol)
    else:
        if radau == "lower":
            nodes, w = _gauss_rule(m[1:], tol)  # measure x dmu(x)
            fixed, div = 0.0, nodes
        else:
            nodes, w = _gauss_rule(m[:-1] - m[1:], tol)  # measure (1 - x) dmu(x)
            fixed, div = 1.0, 1.0 - nodes
        keep = div > 1e-14
        nodes, probs = nodes[keep], w[keep] / div[keep]
        rest = 1.0 - float(probs.sum())
        nodes = np.concatenate([nodes, [fixed]])
        probs = np.concatenate([probs, [rest]])
    nodes = np.clip(nodes, 0.0, 1.0)
    probs = np.clip(probs, 0.0, None)
    keep = probs > 0.0
    nodes, probs = nodes[keep], probs[keep] / probs[keep].sum()
    order = np.argsort(nodes)
    return nodes[order] * float(H), probs[order]


def _check_discrete(atoms: np.ndarray, probs: np.ndarray, name: str) -> tuple[np.ndarray, ...]:
    """Validate a discrete law (1-D atoms and nonnegative probs of equal length, mass 1)."""
    a = np.asarray(atoms, dtype=float)
    p = np.asarray(probs, dtype=float)
    require(a.ndim == 1 and a.shape == p.shape and a.size >= 1,
            f"{name}: atoms and probs must be 1-D arrays of the same non-zero length")
    require(bool(np.all(np.isfinite(a)) and np.all(np.isfinite(p))), f"{name}: non-finite values")
    require(bool(np.all(p >= 0)), f"{name}: probabilities must be >= 0")
    require(abs(float(p.sum()) - 1.0) <= 1e-6, f"{name}: probabilities must sum to 1")
    return a, p / p.sum()


def w1_discrete(
    atoms_a: np.ndarray, probs_a: np.ndarray, atoms_b: np.ndarray, probs_b: np.ndarray
) -> float:
    """Exact W1 between two discrete laws, int |F_a - F_b| over the merged atoms.

    Both CDFs are step functions, constant between consecutive merged atoms, so the
    integral is a finite sum (Vallender 1973: W1 = ||F - G||_1 on the real line).
    """
    a, p = _check_discrete(atoms_a, probs_a, "law a")
    b, q = _check_discrete(atoms_b, probs_b, "law b")
    xs = np.concatenate([a, b])
    d = np.concatenate([p, -q])
    order = np.argsort(xs, kind="stable")
    diff_cdf = np.cumsum(d[order])[:-1]
    return float(np.sum(np.abs(diff_cdf) * np.diff(xs[order])))


def w1_to_discrete(
    x_grid: np.ndarray, density: np.ndarray, atoms: np.ndarray, probs: np.ndarray
) -> float:
    """Exact W1 between a gridded density and a discrete law.

    The density's CDF F is its cumulative trapezoid integral at the grid points, joined
    linearly in between (0 left of the grid, 1 right of it) and normalised so F ends at 1.
    The discrete CDF G is a step function, so on every cell of the merged breakpoints F - G
    is linear and int |F - G| is computed in closed form, including a sign change inside a
    cell (Vallender 1973: W1 = ||F - G||_1).
    """
    x = np.asarray(x_grid, dtype=float)
    f = np.asarray(density, dtype=float)
    require(x.ndim == 1 and x.shape == f.shape and x.size >= 2,
            "x_grid and density must be 1-D arrays of the same length >= 2")
    require(bool(np.all(np.isfinite(x)) and np.all(np.isfinite(f))), "density: non-finite values")
    require(bool(np.all(np.diff(x) > 0)), "x_grid must be strictly increasing")
    require(bool(np.all(f >= 0)), "density must be >= 0")
    a, p = _check_discrete(atoms, probs, "discrete law")
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(x))])
    require(cdf[-1] > 0, "density must have positive mass")
    cdf = cdf / cdf[-1]
    pts = np.union1d(x, a)
    pts = np.union1d(pts, [min(x[0], a.min()), max(x[-1], a.max())])
    F = np.interp(pts, x, cdf, left=0.0, right=1.0)
    order = np.argsort(a)
    G_right = np.cumsum(p[order])
    # G on the open cell (pts[i], pts[i+1]) = mass of atoms <= pts[i]
    idx = np.searchsorted(a[order], pts[:-1], side="right")
    G = np.where(idx > 0, G_right[np.maximum(idx - 1, 0)], 0.0)
    da = F[:-1] - G
    db = F[1:] - G
    width = np.diff(pts)
    same = da * db >= 0
    denom = np.where(same, 1.0, np.abs(da) + np.abs(db))
    cell = np.where(same, 0.5 * np.abs(da + db), 0.5 * (da**2 + db**2) / denom)
    return float(np.sum(cell * width))
