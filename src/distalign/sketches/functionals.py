"""Sketches psi_{1:N} (Def. 4.3.1), their sketch Bellman operators (Def. 4.3.2) and their
unbiased estimators phi_psi (Def. 4.3.4).

A :class:`Sketch` maps a :class:`~distalign.sketches.distribution.DiscreteDist` to R^N and may
supply

* ``bellman(r, weights, child_values, gamma)``: the operator T_psi that returns
  psi((B_{r,gamma})# sum_i weights_i eta_i) from r, the transition weights and the sketches
  psi(eta_i) alone (Def. 4.3.2; the mixture form is the one-step MDP of Lemma B.3.3). It
  returns ``None`` where the sketch has no such operator (then :mod:`.checks` must refute
  closedness by a counterexample, not by our failure to write one down);
* ``estimator(samples)``: phi_psi of Def. 4.3.4 from k sampled sketches
  psi((B_r)# eta(s'_i)), an array (k, N) or a batch (B, k, N); ``None`` where none is known;
* ``plugin(samples)``: the natural plug-in a practitioner would use (for illustration of
  bias; equal to ``estimator`` where that exists).

Sketches that are polynomials in the raw moments of the law (moments, normalised moments,
mean-variance, central moments, variance alone) share one implementation,
:class:`MomentPolynomialSketch`: psi(eta) = poly(E_eta[Z], ..., E_eta[Z^A]). Because mixture raw
moments are linear in the mixture weights, the U-statistic of :func:`u_statistic` (averages
of products of per-sample raw moments over *distinct* sample indices) is an unbiased
estimator from k >= degree samples: the constructive direction of Lemma 4.3.5. It needs the
raw moments of each sampled law to be a function of its sketch (``to_raw``); for the
variance alone they are not (the mean is missing), which is why that sketch is not Bellman
unbiased although the variance is a homogeneous functional of degree 2 (see
:mod:`.checks`).

Where the text is wrong or ambiguous, and what is implemented instead:

* §4.4 display (normalised moments): it omits C(n, n') and writes H^(n') where
  E[Z^(n')] = H^(n'-1) psi_(n') needs H^(n'-1) (the n' = 0 term is r^n);
  :func:`normalized_moment_recursion` is the corrected map,
  :func:`text_normalized_moment_recursion` the literal one (tests show it is wrong).
* §4.3.2 mean-variance estimator: the display's 1/k on the between-state term is biased by
  (k - 1)/k; :class:`MeanVariance` uses 1/(k - 1) (``between_ddof=0`` reproduces the text).
* Lemma 4.3.5, (<=) direction: the proof replaces the k-fold product of the mixture,
  prod_i E_{s'}[F_{s'}](dx_i), by E_{s'}[prod_i F_{s'}(dx_i)]; the correct expansion is over
  k *independent* next states, and the resulting estimator is a function of the sampled
  *laws*. It is a function of the sampled sketches only when the cross terms are, which holds
  for polynomials in raw moments that the sketch determines (:class:`MomentPolynomialSketch`
  with ``to_raw``) and fails for the variance alone.
* §4.3.2 writes Var = E[Z_1^2 - 2 Z_1 Z_2 + Z_2^2]; that is 2 Var (h needs a factor 1/2).
* App. B.3.3 Example 2 prints (k^2 + 5)/4 for the mixture variance; it is (k^2 + 4)/4.
* Estimators are not required to land in the image I_psi (Def. 4.3.4 asks for it); the
  averages and U-statistics here are unbiased but, e.g., a U-statistic third central moment
  need not be realisable together with its variance.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from itertools import permutations
from math import comb, factorial

import numpy as np

from distalign.errors import require
from distalign.sketches.distribution import DiscreteDist

Poly = list[list[tuple[float, tuple[int, ...]]]]  # per component: sum_t coef_t prod M_{a}


# ---------------------------------------------------------------------------------------
# argument checking shared by every sketch
# ---------------------------------------------------------------------------------------
def _bellman_args(r, weights, child_values, dim: int, gamma: float):
    require(np.isfinite(r), f"reward r must be finite, got {r}")
    require(np.isfinite(gamma), f"gamma must be finite, got {gamma}")
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    v = np.asarray(child_values, dtype=np.float64)
    if v.ndim == 1:
        v = v.reshape(1, -1)
    require(v.ndim == 2 and v.shape[1] == dim,
            f"child_values must have shape (k, {dim}), got {np.shape(child_values)}")
    require(w.size == v.shape[0] and w.size > 0,
            f"got {w.size} transition weights for {v.shape[0]} child sketches")
    require(bool(np.all(np.isfinite(w))) and bool(np.all(w >= 0)),
            "transition weights must be finite and >= 0")
    require(abs(float(w.sum()) - 1.0) <= 1e-9,
            f"transition weights must sum to 1, got {float(w.sum()):.12g}")
    require(bool(np.all(np.isfinite(v))), "child sketch values must be finite")
    return float(r), w, v, float(gamma)


def _samples(samples, dim: int, min_k: int) -> tuple[np.ndarray, bool]:
    """(B, k, N) view of ``samples`` and whether the input was a single (k, N) set."""
    s = np.asarray(samples, dtype=np.float64)
    single = s.ndim == 2
    if single:
        s = s[None]
    require(s.ndim == 3 and s.shape[2] == dim,
            f"samples must have shape (k, {dim}) or (B, k, {dim}), got {np.shape(samples)}")
    require(s.shape[1] >= min_k,
            f"this estimator needs k >= {min_k} sampled sketches, got k = {s.shape[1]}")
    require(bool(np.all(np.isfinite(s))), "sampled sketch values must be finite")
    return s, single


def _as_dist(dist) -> DiscreteDist:
    require(isinstance(dist, DiscreteDist),
            f"a sketch is evaluated on a DiscreteDist, got {type(dist).__name__}")
    return dist


class Sketch:
    """psi_{1:N}: P(R) -> R^N (Def. 4.3.1). Subclasses implement :meth:`values`."""

    name: str = "sketch"
    dim: int = 1
    linear: bool = False  # psi(eta) = E_eta[h(Z)] for some h
    description: str = ""
    estimator_min_k: int | None = None  # smallest k at which ``estimator`` is defined
    # D where psi(sum_s P_s eta_s) is a polynomial of degree <= D in the weights P for all
    # laws eta_s (D = 1: linear); None where it is not one or the degree is unknown. It is what
    # lets :func:`~distalign.sketches.checks.check_unbiasedness` decide "not BU" for every k
    # by solving at k = D alone.
    polynomial_degree: int | None = None

    def values(self, dist: DiscreteDist) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, dist: DiscreteDist) -> np.ndarray:
        out = np.asarray(self.values(_as_dist(dist)), dtype=np.float64).reshape(self.dim)
        return out

    def bellman(self, r: float, weights, child_values, gamma: float = 1.0) -> np.ndarray | None:
        """T_psi of Def. 4.3.2, or ``None`` where this sketch has no operator."""
        return None

    def estimator(self, samples) -> np.ndarray | None:
        """phi_psi of Def. 4.3.4, or ``None`` where no unbiased estimator is known."""
        return None

    def plugin(self, samples) -> np.ndarray | None:
        """The natural plug-in: :meth:`estimator` where one exists, else the empirical
        operator hat T_psi of §4.3.2, psi of the equal-weight mixture of the sampled laws,
        computed by :meth:`bellman` with r = 0 (the samples are already shifted) and weights
        1/k; ``None`` where neither exists."""
        est = self.estimator(samples)
        if est is not None:
            return est
        s, single = _samples(samples, self.dim, 1)
        k = s.shape[1]
        w = np.full(k, 1.0 / k)
        if self.bellman(0.0, w, s[0]) is None:
            return None
        out = np.array([self.bellman(0.0, w, x) for x in s])
        return out[0] if single else out

    def params(self) -> dict:
        return {}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim})"


class LinearSketch(Sketch):
    """psi(eta) = E_eta[h(Z)] with h: R -> R^N. Mixture-linear, so the plain average of the
    sampled sketches is unbiased from k = 1 sample (the identity phi of §4.5)."""

    linear = True
    estimator_min_k = 1
    polynomial_degree = 1

    def estimator(self, samples) -> np.ndarray:
        s, single = _samples(samples, self.dim, 1)
        out = s.mean(axis=1)
        return out[0] if single else out


# ---------------------------------------------------------------------------------------
# raw-moment polynomials
# ---------------------------------------------------------------------------------------
def shift_raw_moments(raw: np.ndarray, r: float, gamma: float = 1.0) -> np.ndarray:
    """Raw moments of (B_{r,gamma})# eta from those of eta, by the binomial theorem:
    E[(r + gamma Z)^n] = sum_{j=0}^n C(n, j) r^(n-j) gamma^j E[Z^j] (§4.4 display, with the
    binomial coefficients the display omits). ``raw[..., j]`` is E[Z^j], ``raw[..., 0]`` = 1.
    """
    raw = np.asarray(raw, dtype=np.float64)
    a = raw.shape[-1] - 1
    out = np.empty_like(raw)
    for n in range(a + 1):
        out[..., n] = sum(comb(n, j) * r ** (n - j) * gamma ** j * raw[..., j]
                          for j in range(n + 1))
    return out


def eval_poly(poly: Poly, raw: np.ndarray) -> np.ndarray:
    """sum_t coef_t prod_{a in orders_t} M_a for each component; ``raw[..., a]`` is M_a."""
    raw = np.asarray(raw, dtype=np.float64)
    out = np.zeros(raw.shape[:-1] + (len(poly),))
    for n, terms in enumerate(poly):
        for coef, orders in terms:
            term = np.full(raw.shape[:-1], float(coef))
            for a in orders:
                term = term * raw[..., a]
            out[..., n] += term
    return out


def poly_degree(poly: Poly) -> int:
    return max((len(o) for terms in poly for _, o in terms), default=0)


@lru_cache(maxsize=64)
def _distinct_tuples(k: int, d: int) -> np.ndarray:
    return np.array(list(permutations(range(k), d)), dtype=np.intp).reshape(-1, d)


def u_statistic(poly: Poly, raw_samples: np.ndarray) -> np.ndarray:
    """Unbiased estimate of poly(M) from k i.i.d. per-sample raw-moment vectors (Lemma 4.3.5,
    constructive direction).

    ``raw_samples`` is (B, k, A+1): row i holds E[Z^a] under the i-th sampled law
    (B_r)# eta(s'_i). Mixture raw moments are linear in the transition law, so
    E[raw_i[a]] = M_a (the mixture's), and for distinct indices i_1, ..., i_d independence
    gives E[prod_t raw_{i_t}[a_t]] = prod_t M_{a_t}. Averaging every product term over all
    ordered tuples of distinct indices is therefore unbiased as soon as k >= degree.
    """
    raw_samples = np.asarray(raw_samples, dtype=np.float64)
    b, k, _ = raw_samples.shape
    require(k >= poly_degree(poly),
            f"the U-statistic of a degree-{poly_degree(poly)} sketch needs k >= "
            f"{poly_degree(poly)} samples, got k = {k}")
    out = np.zeros((b, len(poly)))
    for n, terms in enumerate(poly):
        for coef, orders in terms:
            d = len(orders)
            if d == 0:
                out[:, n] += coef
                continue
            idx = _distinct_tuples(k, d)  # (T, d)
            prod = np.ones((b, idx.shape[0]))
            for t, a in enumerate(orders):
                prod = prod * raw_samples[:, idx[:, t], a]
            out[:, n] += coef * prod.mean(axis=1)
    return out


def central_moment_poly(n: int) -> list[tuple[float, tuple[int, ...]]]:
    """E[(Z - M_1)^n] = sum_{j=0}^n C(n, j) M_j (-M_1)^(n-j) as a raw-moment polynomial."""
    terms: dict[tuple[int, ...], float] = {}
    for j in range(n + 1):
        orders = tuple(sorted(((j,) if j > 0 else ()) + (1,) * (n - j)))
        terms[orders] = terms.get(orders, 0.0) + comb(n, j) * (-1.0) ** (n - j)
    return [(c, o) for o, c in terms.items() if c != 0.0]


def central_to_raw(mean: np.ndarray, central: Sequence[np.ndarray]) -> np.ndarray:
    """Raw moments (M_0, ..., M_A) from the mean and central moments mu_2..mu_A:
    M_n = sum_j C(n, j) mu_j m^(n-j), mu_0 = 1, mu_1 = 0. ``central[i]`` is mu_{i+2}."""
    mean = np.asarray(mean, dtype=np.float64)
    mu = [np.ones_like(mean), np.zeros_like(mean)] + [np.asarray(c, float) for c in central]
    a = len(mu) - 1
    raw = np.empty(mean.shape + (a + 1,))
    for n in range(a + 1):
        raw[..., n] = sum(comb(n, j) * mu[j] * mean ** (n - j) for j in range(n + 1))
    return raw


class MomentPolynomialSketch(Sketch):
    """psi(eta) = poly(E[Z], ..., E[Z^A]).

    ``to_raw`` maps sketch values (..., N) to raw moments (..., A+1) when the sketch
    determines them; then the sketch is Bellman closed (mixture raw moments are the weighted
    average, :func:`shift_raw_moments` applies B_{r,gamma}) and Bellman unbiased with the
    :func:`u_statistic` estimator from k >= degree samples. Without ``to_raw`` neither
    construction is available.
    """

    def __init__(self, name: str, poly: Poly, order: int,
                 to_raw: Callable[[np.ndarray], np.ndarray] | None = None,
                 linear: bool = False, description: str = "", params: dict | None = None):
        require(len(poly) >= 1, "a sketch needs at least one component")
        self.name, self.poly, self.order, self._to_raw = name, poly, int(order), to_raw
        self.dim = len(poly)
        self.linear = linear
        self.description = description
        self.degree = poly_degree(poly)
        self.polynomial_degree = self.degree  # raw moments are linear in the mixture weights
        self.estimator_min_k = self.degree if to_raw is not None else None
        self._params = dict(params or {})

    def params(self) -> dict:
        return dict(self._params)

    def values(self, dist: DiscreteDist) -> np.ndarray:
        return eval_poly(self.poly, dist.raw_moments(self.order))

    def to_raw(self, values) -> np.ndarray | None:
        """Raw moments (M_0..M_A) of a law with these sketch values, or ``None``."""
        if self._to_raw is None:
            return None
        return self._to_raw(np.asarray(values, dtype=np.float64))

    def bellman(self, r, weights, child_values, gamma: float = 1.0):
        """Mix the children's raw moments, push through B_{r,gamma} (binomial theorem), map
        back (Def. 4.3.2 via Lemma B.3.3's mixture step and §4.4's binomial display)."""
        if self._to_raw is None:
            return None
        r, w, v, gamma = _bellman_args(r, weights, child_values, self.dim, gamma)
        mixed = w @ self._to_raw(v)
        return eval_poly(self.poly, shift_raw_moments(mixed, r, gamma))

    def estimator(self, samples):
        if self._to_raw is None:
            return None
        s, single = _samples(samples, self.dim, self.degree)
        out = u_statistic(self.poly, self._to_raw(s))
        return out[0] if single else out


def _prepend_one(v: np.ndarray) -> np.ndarray:
    return np.concatenate([np.ones(v.shape[:-1] + (1,)), v], axis=-1)


def raw_moments(n: int = 3) -> MomentPolynomialSketch:
    """(E[Z], ..., E[Z^n]) (§4.4, Thm 4.3.6)."""
    require(int(n) == n and n >= 1, f"number of moments N must be >= 1, got {n}")
    n = int(n)
    return MomentPolynomialSketch(
        "moments", [[(1.0, (j,))] for j in range(1, n + 1)], n, to_raw=_prepend_one,
        linear=True, description=f"raw moments E[Z^n], n = 1..{n} (§4.4)", params={"N": n})


class NormalizedMoments(MomentPolynomialSketch):
    """psi_n(eta) = E[Z^n] / H^(n-1), n = 1..N (§4.4, used in Lemma 4.5.3 to keep every
    coordinate in [0, H]).

    Its Bellman operator is :func:`normalized_moment_recursion` applied to the mixture of
    the children's sketches (linear, so a weighted average).
    """

    def __init__(self, n: int = 3, horizon: float = 5.0):
        require(int(n) == n and n >= 1, f"number of moments N must be >= 1, got {n}")
        require(np.isfinite(horizon) and horizon > 0, f"H must be > 0, got {horizon}")
        n, h = int(n), float(horizon)
        scale = h ** np.arange(n)  # H^(n-1) for n = 1..N

        def to_raw(v):
            return _prepend_one(v * scale)

        super().__init__("normalized_moments",
                         [[(1.0 / h ** (j - 1), (j,))] for j in range(1, n + 1)], n,
                         to_raw=to_raw, linear=True,
                         description=f"normalized moments E[Z^n]/H^(n-1), n = 1..{n}, "
                                     f"H = {h:g} (§4.4)",
                         params={"N": n, "H": h})
        self.horizon = h

    def bellman(self, r, weights, child_values, gamma: float = 1.0):
        r, w, v, gamma = _bellman_args(r, weights, child_values, self.dim, gamma)
        return normalized_moment_recursion(w @ v, r, self.horizon, gamma)


def normalized_moment_recursion(psi, r: float, horizon: float, gamma: float = 1.0):
    """psi_n((B_{r,gamma})# eta) from psi_{1:N}(eta), psi_n = E[Z^n] / H^(n-1) (§4.4 display,
    corrected):

        psi_n' = ( r^n + sum_{j=1}^n C(n, j) r^(n-j) gamma^j H^(j-1) psi_j ) / H^(n-1).

    The display in §4.4 writes sum_{n'=0}^n H^(n') psi_{n'} r^(n-n') / H^(n-1): it drops
    C(n, n') and scales by H^(n') where E[Z^(n')] = H^(n'-1) psi_{n'} needs H^(n'-1); its
    n' = 0 term must be r^n (E[Z^0] = 1). See :func:`text_normalized_moment_recursion`.
    """
    psi = np.asarray(psi, dtype=np.float64)
    n_max = psi.shape[-1]
    h = float(horizon)
    out = np.empty_like(psi)
    for n in range(1, n_max + 1):
        acc = np.full(psi.shape[:-1], float(r) ** n)
        for j in range(1, n + 1):
            acc = acc + comb(n, j) * r ** (n - j) * gamma ** j * h ** (j - 1) * psi[..., j - 1]
        out[..., n - 1] = acc / h ** (n - 1)
    return out


def text_normalized_moment_recursion(psi, r: float, horizon: float):
    """The §4.4 display taken literally, with psi_0 = 1: sum_{n'=0}^n H^(n') psi_{n'}
    r^(n-n') / H^(n-1). Kept only to show (in the tests) that it is not the Bellman map."""
    psi = np.asarray(psi, dtype=np.float64)
    full = np.concatenate([[1.0], psi])
    h = float(horizon)
    return np.array([sum(h ** j * full[j] * r ** (n - j) for j in range(n + 1)) / h ** (n - 1)
                     for n in range(1, psi.size + 1)])


def central_moments(n: int = 3) -> MomentPolynomialSketch:
    """(mean, variance, mu_3, ..., mu_n): mean and central moments up to order n >= 2.

    Bellman closed through the raw moments (a bijection), Bellman unbiased through the
    U-statistic from k >= n samples (mu_n of a mixture is a degree-n polynomial in the
    mixture raw moments, Lemma 4.3.5).
    """
    require(int(n) == n and n >= 2, f"central moments need order n >= 2, got {n}")
    n = int(n)
    poly: Poly = [[(1.0, (1,))]] + [central_moment_poly(j) for j in range(2, n + 1)]

    def to_raw(v):
        return central_to_raw(v[..., 0], [v[..., j] for j in range(1, n)])

    return MomentPolynomialSketch(
        "central_moments", poly, n, to_raw=to_raw,
        description=f"(mean, variance, central moments up to order {n})",
        params={"order": n})


class MeanVariance(MomentPolynomialSketch):
    """(mu, sigma^2) with the §4.3.2 estimator.

    phi((mu_i, s2_i)_{i<=k}) = ( mean_i mu_i,
                                 1/(k - ddof) sum_i (mu_i - mean mu)^2 + 1/k sum_i s2_i ).

    The mixture variance is E_S[sigma_S^2] + Var_S(mu_S) (law of total variance), so the
    between-state term needs the unbiased sample variance, ddof = 1 (the default). The §4.3.2
    display uses 1/k (``between_ddof=0``), whose expectation is
    E[sigma^2] + (k - 1)/k Var(mu): biased, e.g. by -Var(mu)/2 at k = 2. With ddof = 1 this
    equals the generic :func:`u_statistic` (tested).
    """

    def __init__(self, between_ddof: int = 1):
        require(between_ddof in (0, 1), f"between_ddof must be 0 or 1, got {between_ddof}")
        base = central_moments(2)
        super().__init__("mean_variance", base.poly, 2, to_raw=base._to_raw,
                         description="mean-variance (mu, sigma^2) (§4.3.2)",
                         params={"between_ddof": int(between_ddof)})
        self.between_ddof = int(between_ddof)
        self.estimator_min_k = 2 if between_ddof == 1 else 1

    def estimator(self, samples):
        s, single = _samples(samples, 2, self.estimator_min_k)
        k = s.shape[1]
        mu, s2 = s[..., 0], s[..., 1]
        mbar = mu.mean(axis=1)
        between = ((mu - mbar[:, None]) ** 2).sum(axis=1) / (k - self.between_ddof)
        out = np.stack([mbar, between + s2.mean(axis=1)], axis=1)
        return out[0] if single else out


class VarianceOnly(MomentPolynomialSketch):
    """sigma^2 alone (App. B.3.3 Example 2). A degree-2 polynomial of the raw moments (and a
    homogeneous functional of degree 2, §4.3.2), but the sampled sketch does not carry the
    means, so there is no ``to_raw``: no operator, no estimator. The plug-in averages the
    sampled variances, which misses the between-state term Var_S(mu_S)."""

    def __init__(self):
        super().__init__("variance", [central_moment_poly(2)], 2, to_raw=None,
                         description="variance alone (App. B.3.3 Example 2)")

    def plugin(self, samples):
        s, single = _samples(samples, 1, 1)
        out = s.mean(axis=1)
        return out[0] if single else out


def variance_only() -> VarianceOnly:
    """The variance-alone sketch, :class:`VarianceOnly`."""
    return VarianceOnly()


class MeanVarSkewness(Sketch):
    """(mu, sigma^2, skewness mu_3 / sigma^3), skewness := 0 for a Dirac.

    A bijective reparametrisation of :func:`central_moments` (3) where sigma > 0, hence
    Bellman closed; but the mixture skewness is not a polynomial in the transition law, so no
    unbiased estimator exists from any finite k (E_P[phi] is a polynomial of degree k in P).
    """

    name = "mean_var_skewness"
    dim = 3
    description = "(mean, variance, standardized skewness mu3/sigma^3)"

    @staticmethod
    def _skew(m: float, v: float, mu3: float) -> float:
        # a variance at rounding level (relative to the mean) is a Dirac: skewness 0, so the
        # exact value and the operator (which recomputes v from raw moments) agree
        return mu3 / v ** 1.5 if v > 1e-12 * (1.0 + m * m) else 0.0

    def values(self, dist):
        m, v = dist.mean(), dist.variance()
        return np.array([m, v, self._skew(m, v, dist.central_moment(3))])

    def bellman(self, r, weights, child_values, gamma: float = 1.0):
        """Mix central moments about the mixture mean (numerically stable, unlike going
        through raw moments: the skewness divides by sigma^3), then apply B_{r,gamma}:
        mean -> r + gamma m, sigma^2 -> gamma^2 sigma^2, mu_3 -> gamma^3 mu_3."""
        r, w, vals, gamma = _bellman_args(r, weights, child_values, 3, gamma)
        mu, var = vals[:, 0], np.clip(vals[:, 1], 0.0, None)
        mu3 = vals[:, 2] * var ** 1.5
        m = float(w @ mu)
        d = mu - m
        v = float(w @ (var + d ** 2))
        c3 = float(w @ (mu3 + 3.0 * d * var + d ** 3))
        m, v, c3 = r + gamma * m, gamma ** 2 * v, gamma ** 3 * c3
        return np.array([m, v, self._skew(m, v, c3)])


# ---------------------------------------------------------------------------------------
# quantiles, categorical, support extremes, exponential polynomials
# ---------------------------------------------------------------------------------------
def _pooled_quantiles(values: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """F^-1(tau) of the equal-weight law on the last axis (batched), same convention as
    :meth:`DiscreteDist.quantile`: index ceil(tau n) - 1 of the sorted atoms."""
    srt = np.sort(values, axis=-1)
    n = srt.shape[-1]
    idx = np.clip(np.ceil(taus * n - 1e-9).astype(int) - 1, 0, n - 1)
    return srt[..., idx]


class QuantileSketch(Sketch):
    """(F^-1(tau_1), ..., F^-1(tau_N)), F^-1(tau) = inf{x : F(x) >= tau}.

    The default levels are the midpoints tau_i = (2i - 1) / (2N) (QR-DQN). No operator
    (Thm 4.3.3 / Lemma B.3.2) and no unbiased estimator; ``plugin`` is what QR-style updates
    do: the quantiles of the equal-weight pool of all sampled quantile atoms.
    """

    def __init__(self, taus=None, n: int | None = None, name: str = "quantiles"):
        if taus is None:
            require(n is not None and int(n) == n and n >= 1,
                    f"number of quantiles N must be >= 1, got {n}")
            taus = (2.0 * np.arange(1, int(n) + 1) - 1.0) / (2.0 * int(n))
        t = np.asarray(taus, dtype=np.float64).reshape(-1)
        require(t.size >= 1, "at least one quantile level is needed")
        require(bool(np.all((t > 0) & (t <= 1))), "quantile levels must lie in (0, 1]")
        self.taus = t
        self.dim = t.size
        self.name = name
        self.description = ("quantiles at taus " + ", ".join(f"{x:g}" for x in t))

    def params(self) -> dict:
        return {"taus": self.taus.tolist()}

    def values(self, dist):
        return np.atleast_1d(dist.quantile(self.taus))

    def plugin(self, samples):
        s, single = _samples(samples, self.dim, 1)
        out = _pooled_quantiles(s.reshape(s.shape[0], -1), self.taus)
        return out[0] if single else out


def median() -> QuantileSketch:
    """F^-1(1/2) under the same inf{x : F(x) >= 1/2} convention (the lower median);
    App. B.3.3 Example 5. Its plug-in is the lower median of the sampled medians."""
    q = QuantileSketch([0.5], name="median")
    q.description = "median F^-1(1/2), lower-median convention (App. B.3.3 Example 5)"
    return q


class CategoricalSketch(LinearSketch):
    """C51 projection onto z_1 < ... < z_N: psi_i(eta) = E_eta[h_i(Z)], h_i the triangular hat
    on the grid, mass outside [z_1, z_N] clipped to the end atoms (Rowland et al. 2018).

    Linear, hence Bellman unbiased by averaging; not Bellman closed, because after B_r the
    projection depends on where inside a cell the mass sat, which psi forgets (Rowland et al.
    2019, Lemmas 3.2 and 4.4; Fig. 4.1).
    """

    name = "categorical"

    def __init__(self, support=None, n: int = 5, low: float = 0.0, high: float = 4.0):
        z = (np.linspace(low, high, int(n)) if support is None
             else np.asarray(support, dtype=np.float64).reshape(-1))
        require(z.size >= 2, "the categorical support needs at least two atoms")
        require(bool(np.all(np.isfinite(z))) and bool(np.all(np.diff(z) > 0)),
                "the categorical support must be finite and strictly increasing")
        self.support = z
        self.dim = z.size
        self.description = (f"categorical (C51) projection on {z.size} atoms "
                            f"[{z[0]:g}, {z[-1]:g}] (Fig. 4.1)")

    def params(self) -> dict:
        return {"support": self.support.tolist()}

    def hats(self, x: np.ndarray) -> np.ndarray:
        """h(x) in R^N for each x: barycentric weights of the clipped x on the grid."""
        z = self.support
        xc = np.clip(np.asarray(x, dtype=np.float64), z[0], z[-1])
        j = np.clip(np.searchsorted(z, xc, side="right") - 1, 0, z.size - 2)
        frac = (xc - z[j]) / (z[j + 1] - z[j])
        out = np.zeros(xc.shape + (z.size,))
        np.put_along_axis(out, j[..., None], (1.0 - frac)[..., None], axis=-1)
        np.put_along_axis(out, (j + 1)[..., None], frac[..., None], axis=-1)
        return out

    def values(self, dist):
        return self.hats(dist.atoms).T @ dist.probs


class SupportMax(Sketch):
    """max supp(eta) (App. B.3.2). Closed by T(v) = max_{i: w_i > 0} (r + gamma v_i) for
    gamma >= 0; not unbiased (the plug-in max of sampled maxima under-shoots)."""

    name = "max"
    description = "maximum of the support (App. B.3.2)"
    _sign = 1.0

    def values(self, dist):
        return np.array([dist.support_max() if self._sign > 0 else dist.support_min()])

    def bellman(self, r, weights, child_values, gamma: float = 1.0):
        r, w, v, gamma = _bellman_args(r, weights, child_values, 1, gamma)
        if gamma < 0:
            return None  # a negative scale swaps max and min: no operator on max alone
        live = v[w > 0, 0]
        return np.array([r + gamma * (live.max() if self._sign > 0 else live.min())])

    def plugin(self, samples):
        s, single = _samples(samples, 1, 1)
        out = s.max(axis=1) if self._sign > 0 else s.min(axis=1)
        return out[0] if single else out


class SupportMin(SupportMax):
    """min supp(eta) (App. B.3.2), the mirror of :class:`SupportMax`."""

    name = "min"
    description = "minimum of the support (App. B.3.2)"
    _sign = -1.0


class ExpPolySketch(LinearSketch):
    """psi_l(eta) = E[Z^l exp(lambda Z)], l = 0..L (Thm 4.3.6).

    Undiscounted operator (binomial theorem on (r + Z)^l, exp(lambda (r + Z)) =
    exp(lambda r) exp(lambda Z)):
        psi_l((B_r)# eta) = exp(lambda r) sum_{j=0}^l C(l, j) r^(l-j) psi_j(eta).
    Under B_{r,gamma} with gamma != 1 the right side needs E[Z^j exp(lambda gamma Z)], which
    the sketch does not carry: for lambda != 0 there is no operator (Thm 4.3.6's discounted
    remark; only moments, lambda = 0, survive).
    """

    name = "exp_poly"

    def __init__(self, degree: int = 2, lam: float = 0.5):
        require(int(degree) == degree and degree >= 0, f"L must be >= 0, got {degree}")
        require(np.isfinite(lam), f"lambda must be finite, got {lam}")
        self.degree_l, self.lam = int(degree), float(lam)
        self.dim = self.degree_l + 1
        self.description = (f"exponential polynomial E[Z^l exp({self.lam:g} Z)], "
                            f"l = 0..{self.degree_l} (Thm 4.3.6)")

    def params(self) -> dict:
        return {"L": self.degree_l, "lambda": self.lam}

    def values(self, dist):
        x = dist.atoms
        basis = x[:, None] ** np.arange(self.dim)[None, :] * np.exp(self.lam * x)[:, None]
        return basis.T @ dist.probs

    def bellman(self, r, weights, child_values, gamma: float = 1.0):
        r, w, v, gamma = _bellman_args(r, weights, child_values, self.dim, gamma)
        if self.lam != 0.0 and gamma != 1.0:
            return None
        mixed = w @ v
        out = np.array([sum(comb(ell, j) * r ** (ell - j) * gamma ** j * mixed[j]
                            for j in range(ell + 1)) for ell in range(self.dim)])
        return np.exp(self.lam * r) * out


# ---------------------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SketchEntry:
    factory: Callable[[], Sketch]
    description: str


SKETCHES: dict[str, SketchEntry] = {
    "moments": SketchEntry(lambda: raw_moments(3), "raw moments E[Z^n], n = 1..3 (§4.4)"),
    "normalized_moments": SketchEntry(lambda: NormalizedMoments(3, 5.0),
                                      "E[Z^n] / H^(n-1), n = 1..3, H = 5 (§4.4)"),
    "mean_variance": SketchEntry(MeanVariance, "(mu, sigma^2), unbiased §4.3.2 estimator"),
    "central_moments": SketchEntry(lambda: central_moments(3),
                                   "(mean, variance, third central moment)"),
    "mean_var_skewness": SketchEntry(MeanVarSkewness,
                                     "(mean, variance, standardized skewness mu3/sigma^3)"),
    "exp_poly": SketchEntry(lambda: ExpPolySketch(2, 0.5),
                            "E[Z^l exp(0.5 Z)], l = 0..2 (Thm 4.3.6)"),
    "categorical": SketchEntry(lambda: CategoricalSketch(n=5, low=0.0, high=4.0),
                               "C51 projection on 5 atoms in [0, 4]"),
    "max": SketchEntry(SupportMax, "maximum of the support (App. B.3.2)"),
    "min": SketchEntry(SupportMin, "minimum of the support (App. B.3.2)"),
    "quantiles": SketchEntry(lambda: QuantileSketch(n=4),
                             "quantiles at (2i-1)/(2N), N = 4"),
    "median": SketchEntry(median, "median, lower-median convention"),
    "variance": SketchEntry(variance_only, "variance alone (App. B.3.3 Example 2)"),
}


def make_sketch(name: str) -> Sketch:
    """The registered sketch ``name`` (see :data:`SKETCHES`)."""
    require(name in SKETCHES, f"unknown sketch {name!r}; choose from {', '.join(SKETCHES)}")
    return SKETCHES[name].factory()


def exact_expectation(fn: Callable[[np.ndarray], np.ndarray], values: np.ndarray,
                      probs: np.ndarray, k: int) -> np.ndarray:
    """E[fn(V_{S_1}, ..., V_{S_k})] with S_i i.i.d. ~ probs, by enumerating all m^k tuples.

    ``values`` is (m, N); ``fn`` takes a batch (B, k, N). Exact, for small m^k.
    """
    values = np.asarray(values, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    m = values.shape[0]
    require(m ** k <= 200_000, f"{m}^{k} tuples is too many to enumerate")
    grids = np.indices((m,) * k).reshape(k, -1).T  # (m^k, k)
    w = np.prod(probs[grids], axis=1)
    out = np.asarray(fn(values[grids]), dtype=np.float64)
    return w @ out


def multinomial(counts: Sequence[int]) -> float:
    """k! / prod(counts!)."""
    out = factorial(int(sum(counts)))
    for c in counts:
        out //= factorial(int(c))
    return float(out)
