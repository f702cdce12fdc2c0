"""Finitely supported return distributions, computed exactly.

Everything in chapter 4 is a statement about pushforwards and mixtures of return laws
(§4.2: T eta = (B_r)# [P eta], B_r(x) = r + x; App. B.4 proof of Thm 4.3.6 uses
B_{r,gamma}(x) = r + gamma x). On finitely supported laws both operations are exact
finite computations, so every sketch identity of the chapter can be checked to rounding
error instead of by sampling. :class:`DiscreteDist` is that exact object.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import InitVar, dataclass, field

import numpy as np

from distalign.errors import require

_SUM_TOL = 1e-9  # how far sum(probs) may be from 1 before we call it a user error
_NEG_TOL = 1e-12  # probabilities in [-_NEG_TOL, 0) are rounding noise and become 0
_CDF_TOL = 1e-12  # F(x) >= tau - _CDF_TOL counts as F(x) >= tau (rounding of cumsums)


@dataclass(frozen=True, eq=False)
class DiscreteDist:
    """sum_i probs[i] delta_{atoms[i]}, canonical: atoms strictly increasing, probs sum to 1.

    Duplicate atoms are merged (``np.unique``) so that two representations of the same law
    compare equal with :meth:`isclose`; zero-probability atoms are dropped unless
    ``drop_zeros=False`` (keeping them matters only for a fixed-support parametrisation;
    every statistic below ignores them, e.g. :meth:`support_max` is over positive mass).
    """

    atoms: np.ndarray
    probs: np.ndarray
    drop_zeros: InitVar[bool] = True
    _cum: np.ndarray = field(init=False, repr=False)

    def __post_init__(self, drop_zeros: bool) -> None:
        a = np.asarray(self.atoms, dtype=np.float64).reshape(-1)
        p = np.asarray(self.probs, dtype=np.float64).reshape(-1)
        require(a.size > 0, "a distribution needs at least one atom (empty support)")
        require(a.shape == p.shape,
                f"atoms and probs must have the same length, got {a.size} and {p.size}")
        require(bool(np.all(np.isfinite(a))), "atoms must be finite")
        require(bool(np.all(np.isfinite(p))), "probabilities must be finite")
        require(bool(np.all(p >= -_NEG_TOL)),
                f"probabilities must be >= 0, got min {p.min():.3g}")
        s = float(p.sum())
        require(abs(s - 1.0) <= _SUM_TOL, f"probabilities must sum to 1, got {s:.12g}")
        p = np.clip(p, 0.0, None) / s
        u, inv = np.unique(a, return_inverse=True)
        q = np.zeros(u.size)
        np.add.at(q, inv.reshape(-1), p)
        if drop_zeros:
            keep = q > 0.0
            u, q = u[keep], q[keep]
        u.setflags(write=False)
        q.setflags(write=False)
        cum = np.cumsum(q)
        cum.setflags(write=False)
        object.__setattr__(self, "atoms", u)
        object.__setattr__(self, "probs", q)
        object.__setattr__(self, "_cum", cum)

    # -- pushforwards (§4.2) -------------------------------------------------------------
    def shift(self, r: float) -> DiscreteDist:
        """(B_r)# eta with B_r(x) = r + x (§4.2, the undiscounted distributional Bellman map)."""
        return self.affine(r, 1.0)

    def affine(self, r: float, gamma: float) -> DiscreteDist:
        """(B_{r,gamma})# eta with B_{r,gamma}(x) = r + gamma x (App. B.4, proof of Thm 4.3.6).

        gamma = 0 collapses the law to delta_r; atoms that coincide after the map are merged.
        """
        require(np.isfinite(r) and np.isfinite(gamma), "r and gamma must be finite")
        return DiscreteDist(r + gamma * self.atoms, self.probs)

    # -- distribution function and quantiles ---------------------------------------------
    def cdf(self, x) -> np.ndarray | float:
        """F(x) = P(Z <= x) (right-continuous), vectorised over ``x``."""
        xs = np.asarray(x, dtype=np.float64)
        idx = np.searchsorted(self.atoms, xs, side="right")
        out = np.where(idx > 0, self._cum[np.maximum(idx - 1, 0)], 0.0)
        out = np.minimum(out, 1.0)
        return float(out) if out.ndim == 0 else out

    def quantile(self, tau) -> np.ndarray | float:
        """Generalized inverse F^-1(tau) = inf{x : F(x) >= tau} for tau in (0, 1].

        This is the left-continuous quantile, the convention of QR-DQN and of App. B.3.3
        (Example 5: the median of 0.2 delta_0 + 0.8 delta_1 is 1, of 0.6 delta_0 + 0.4 delta_k
        is 0). Under it the median (tau = 0.5) of 0.5 delta_0 + 0.5 delta_1 is 0 (the lower
        median). Cumulative sums are compared with a 1e-12 tolerance so that e.g.
        0.1 + 0.2 + 0.2 counts as reaching 0.5.
        """
        t = np.asarray(tau, dtype=np.float64)
        require(bool(np.all((t > 0.0) & (t <= 1.0))), "quantile levels must lie in (0, 1]")
        idx = np.searchsorted(self._cum, t - _CDF_TOL, side="left")
        idx = np.minimum(idx, self.atoms.size - 1)
        out = self.atoms[idx]
        return float(out) if out.ndim == 0 else out

    # -- moments and expectations ---------------------------------------------------------
    def expect(self, f) -> float | np.ndarray:
        """E[f(Z)] for a vectorised ``f`` (f(atoms) may have trailing dimensions)."""
        vals = np.asarray(f(self.atoms), dtype=np.float64)
        return np.tensordot(self.probs, vals, axes=(0, 0))

    def mean(self) -> float:
        return float(self.probs @ self.atoms)

    def moment(self, n: int) -> float:
        """Raw moment E[Z^n], n >= 0 (E[Z^0] = 1)."""
        require(int(n) == n and n >= 0, f"moment order must be an integer >= 0, got {n}")
        return float(self.probs @ self.atoms ** int(n))

    def raw_moments(self, n_max: int) -> np.ndarray:
        """(E[Z^0], ..., E[Z^n_max])."""
        require(int(n_max) == n_max and n_max >= 0, "n_max must be an integer >= 0")
        return np.vander(self.atoms, int(n_max) + 1, increasing=True).T @ self.probs

    def variance(self) -> float:
        m = self.mean()
        return float(self.probs @ (self.atoms - m) ** 2)

    def central_moment(self, n: int) -> float:
        """E[(Z - E Z)^n]."""
        require(int(n) == n and n >= 0, f"moment order must be an integer >= 0, got {n}")
        m = self.mean()
        return float(self.probs @ (self.atoms - m) ** int(n))

    def support_max(self) -> float:
        """max supp(eta): the largest atom with positive mass."""
        return float(self.atoms[self.probs > 0][-1])

    def support_min(self) -> float:
        """min supp(eta): the smallest atom with positive mass."""
        return float(self.atoms[self.probs > 0][0])

    def sample(self, rng: np.random.Generator, size=None):
        """i.i.d. draws Z ~ eta."""
        return rng.choice(self.atoms, size=size, p=self.probs)

    def isclose(self, other: DiscreteDist, atol: float = 1e-12) -> bool:
        """Same law (to ``atol`` in atoms and probabilities)."""
        return (self.atoms.size == other.atoms.size
                and bool(np.allclose(self.atoms, other.atoms, rtol=0.0, atol=atol))
                and bool(np.allclose(self.probs, other.probs, rtol=0.0, atol=atol)))

    def __len__(self) -> int:
        return int(self.atoms.size)


def dirac(x: float) -> DiscreteDist:
    """delta_x."""
    return DiscreteDist([float(x)], [1.0])


def mixture(dists: Sequence[DiscreteDist], weights) -> DiscreteDist:
    """sum_i weights[i] dists[i], exactly: the law of Z_S with S ~ weights (§4.2 footnote 2,
    E_{s' ~ P} eta(s') is a mixture). Zero weights are allowed and drop their component."""
    dists = list(dists)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    require(len(dists) > 0, "a mixture needs at least one component")
    require(len(dists) == w.size,
            f"got {len(dists)} components but {w.size} mixture weights")
    require(bool(np.all(np.isfinite(w))) and bool(np.all(w >= -_NEG_TOL)),
            "mixture weights must be finite and >= 0")
    require(abs(float(w.sum()) - 1.0) <= _SUM_TOL,
            f"mixture weights must sum to 1, got {float(w.sum()):.12g}")
    atoms = np.concatenate([d.atoms for d in dists])
    probs = np.concatenate([max(wi, 0.0) * d.probs for wi, d in zip(w, dists, strict=True)])
    return DiscreteDist(atoms, probs)


def random_discrete(rng: np.random.Generator, n_atoms: int, low: float = 0.0,
                    high: float = 1.0, grid=None) -> DiscreteDist:
    """A random law with ``n_atoms`` distinct atoms, probabilities ~ Dirichlet(1, ..., 1).

    Atoms are uniform on [low, high], or drawn without replacement from ``grid`` when given
    (for fixed-support experiments).
    """
    require(int(n_atoms) == n_atoms and n_atoms >= 1, f"n_atoms must be >= 1, got {n_atoms}")
    n = int(n_atoms)
    if grid is None:
        require(np.isfinite(low) and np.isfinite(high) and low < high,
                f"need finite low < high, got [{low}, {high}]")
        atoms = rng.uniform(low, high, size=n)
        while np.unique(atoms).size < n:  # measure-zero event, but be exact
            atoms = rng.uniform(low, high, size=n)
    else:
        g = np.unique(np.asarray(grid, dtype=np.float64))
        require(g.size >= n, f"grid has {g.size} distinct points, need {n}")
        atoms = rng.choice(g, size=n, replace=False)
    probs = rng.dirichlet(np.ones(n))
    return DiscreteDist(atoms, probs)


def w1(p: DiscreteDist, q: DiscreteDist) -> float:
    """Exact Wasserstein-1 distance, W1(p, q) = integral |F_p(x) - F_q(x)| dx.

    Both CDFs are step functions that only jump at the union of the atoms, so the integral is
    a finite sum over the gaps between consecutive atoms of the union.
    """
    xs = np.union1d(p.atoms, q.atoms)
    if xs.size < 2:
        return 0.0
    gap = np.diff(xs)
    diff = np.abs(p.cdf(xs[:-1]) - q.cdf(xs[:-1]))
    return float(gap @ diff)
