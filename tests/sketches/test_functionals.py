"""Sketches, their Bellman operators (Def. 4.3.2) and estimators (Def. 4.3.4)."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from distalign.errors import UserError
from distalign.sketches.distribution import DiscreteDist, dirac, mixture, random_discrete
from distalign.sketches.functionals import (
    SKETCHES,
    CategoricalSketch,
    ExpPolySketch,
    MeanVariance,
    MeanVarSkewness,
    NormalizedMoments,
    QuantileSketch,
    SupportMax,
    SupportMin,
    central_moments,
    exact_expectation,
    make_sketch,
    normalized_moment_recursion,
    raw_moments,
    shift_raw_moments,
    text_normalized_moment_recursion,
    variance_only,
)


def _instance(rng, m=3, n=4, low=0.0, high=4.0):
    ds = [random_discrete(rng, n, low, high) for _ in range(m)]
    return ds, rng.dirichlet(np.ones(m)), float(rng.uniform(0, 1))


def test_binomial_moment_recursion_exact_and_monte_carlo():
    rng = np.random.default_rng(0)
    sk = raw_moments(4)
    for gamma in (1.0, 0.9):
        ds, w, r = _instance(rng)
        got = sk.bellman(r, w, [sk(d) for d in ds], gamma)
        target = mixture(ds, w).affine(r, gamma)
        np.testing.assert_allclose(got, [target.moment(n) for n in range(1, 5)], rtol=1e-12)
    # Monte Carlo: r + Z with Z from the mixture (independent of the exact arithmetic)
    ds, w, r = _instance(rng)
    s = rng.choice(3, size=400_000, p=w)
    z = np.array([ds[i].sample(rng, 400_000) for i in range(3)])[s, np.arange(s.size)]
    x = (r + z)[:, None] ** np.arange(1, 5)
    got = sk.bellman(r, w, [sk(d) for d in ds])
    se = x.std(axis=0) / np.sqrt(x.shape[0])
    assert np.all(np.abs(x.mean(axis=0) - got) < 5 * se)
    # without the binomial coefficients the recursion is wrong
    raw = mixture(ds, w).raw_moments(4)
    no_binom = np.array([sum(r ** (n - j) * raw[j] for j in range(n + 1)) for n in range(5)])
    assert not np.allclose(no_binom[1:], got, rtol=1e-3)
    np.testing.assert_allclose(shift_raw_moments(raw, r)[1:], got, rtol=1e-12)


def test_normalized_moment_recursion_corrects_the_section_4_4_display():
    rng = np.random.default_rng(1)
    h = 5.0
    sk = NormalizedMoments(4, h)
    for _ in range(20):
        d = random_discrete(rng, 4, 0.0, h - 1)
        r = float(rng.uniform(0, 1))
        exact = np.array([d.shift(r).moment(n) / h ** (n - 1) for n in range(1, 5)])
        np.testing.assert_allclose(sk(d.shift(r)), exact, rtol=1e-12)
        np.testing.assert_allclose(normalized_moment_recursion(sk(d), r, h), exact, rtol=1e-12)
        np.testing.assert_allclose(sk.bellman(r, [1.0], [sk(d)]), exact, rtol=1e-12)
        # the display as printed (no C(n, n'), H^n' instead of H^(n'-1)) is not the Bellman map
        assert not np.allclose(text_normalized_moment_recursion(sk(d), r, h), exact, rtol=1e-3)
    # Monte Carlo check of the corrected recursion
    d = random_discrete(rng, 5, 0.0, 4.0)
    r = 0.7
    x = r + d.sample(rng, 400_000)
    mc = np.array([np.mean(x ** n) / h ** (n - 1) for n in range(1, 5)])
    np.testing.assert_allclose(normalized_moment_recursion(sk(d), r, h), mc, rtol=5e-3)
    # normalised moments of returns in [0, H] stay in [0, H]
    assert np.all((sk(d) >= 0) & (sk(d) <= h))


def _between_var(ds, w, r):
    mus = np.array([d.shift(r).mean() for d in ds])
    return float(w @ mus ** 2 - (w @ mus) ** 2)


def test_mean_variance_estimator_unbiased_with_ddof1_biased_with_text_ddof0():
    rng = np.random.default_rng(2)
    ds, w, r = _instance(rng)
    target = MeanVariance()(mixture(ds, w).shift(r))
    vals = np.array([MeanVariance()(d.shift(r)) for d in ds])
    for k in (2, 3, 5):
        ok = exact_expectation(MeanVariance(1).estimator, vals, w, k)
        np.testing.assert_allclose(ok, target, rtol=1e-12)
        text = exact_expectation(MeanVariance(0).estimator, vals, w, k)
        # E[text] = E[sigma^2] + (k - 1)/k Var(mu): bias exactly -Var(mu)/k
        assert text[1] - target[1] == pytest.approx(-_between_var(ds, w, r) / k, rel=1e-10)
        assert text[0] == pytest.approx(target[0])
    # Monte Carlo at k = 2 sees the same
    idx = rng.choice(3, size=(200_000, 2), p=w)
    est1, est0 = MeanVariance(1).estimator(vals[idx]), MeanVariance(0).estimator(vals[idx])
    se = est1[:, 1].std() / np.sqrt(idx.shape[0])
    assert abs(est1[:, 1].mean() - target[1]) < 4 * se
    assert est0[:, 1].mean() - target[1] < -10 * se
    # the ddof = 1 estimator is the generic U-statistic of Lemma 4.3.5
    np.testing.assert_allclose(MeanVariance(1).estimator(vals[idx[:50]]),
                               central_moments(2).estimator(vals[idx[:50]]), rtol=1e-12)
    with pytest.raises(UserError, match="k >= 2"):
        MeanVariance(1).estimator(vals[:1])
    with pytest.raises(UserError, match="between_ddof"):
        MeanVariance(2)


def test_central_moment_u_statistic_unbiased_from_degree_samples():
    rng = np.random.default_rng(3)
    sk = central_moments(3)
    ds, w, r = _instance(rng)
    target = sk(mixture(ds, w).shift(r))
    vals = np.array([sk(d.shift(r)) for d in ds])
    assert sk.estimator_min_k == 3
    for k in (3, 4):
        np.testing.assert_allclose(exact_expectation(sk.estimator, vals, w, k), target,
                                   rtol=1e-10, atol=1e-12)
    with pytest.raises(UserError, match="k >= 3"):
        sk.estimator(vals[:2])
    d = ds[0]
    np.testing.assert_allclose(sk(d), [d.mean(), d.variance(), d.central_moment(3)])
    np.testing.assert_allclose(sk.bellman(r, w, [sk(e) for e in ds]), target, atol=1e-12)


def test_skewness_operator_and_variance_only_has_none():
    rng = np.random.default_rng(4)
    sk = MeanVarSkewness()
    ds, w, r = _instance(rng)
    np.testing.assert_allclose(sk.bellman(r, w, [sk(d) for d in ds], 0.9),
                               sk(mixture(ds, w).affine(r, 0.9)), rtol=1e-10)
    assert sk(dirac(1.0))[2] == 0.0
    v = variance_only()
    assert v.bellman(r, w, [v(d) for d in ds]) is None and v.estimator([[1.0]]) is None
    assert v(ds[0])[0] == pytest.approx(ds[0].variance())


def test_app_b33_example2_variance_of_mixture():
    # Var(Z) = Var(Y) = 1, Var of the mixture is 1 + k^2/4 = (k^2 + 4)/4 (the text prints
    # (k^2 + 5)/4, which is off by 1/4)
    for k in (0.0, 1.0, 3.0):
        z = DiscreteDist([0.0, 2.0], [0.5, 0.5])
        y = DiscreteDist([k, k + 2.0], [0.5, 0.5]) if k else z
        assert z.variance() == y.variance() == 1.0
        assert mixture([z, y], [0.5, 0.5]).variance() == pytest.approx((k * k + 4) / 4)


def test_categorical_projection():
    sk = CategoricalSketch(support=[0.0, 1.0, 2.0])
    np.testing.assert_allclose(sk(dirac(0.5)), [0.5, 0.5, 0.0])
    np.testing.assert_allclose(sk(dirac(7.0)), [0.0, 0.0, 1.0])  # clipped
    np.testing.assert_allclose(sk(dirac(-1.0)), [1.0, 0.0, 0.0])
    rng = np.random.default_rng(5)
    d = random_discrete(rng, 6, 0.0, 2.0)
    p = sk(d)
    assert p.sum() == pytest.approx(1.0) and np.all(p >= 0)
    assert p @ sk.support == pytest.approx(d.mean())  # C51 projection keeps the mean inside
    # not closed: same projection, different projection after a shift
    a, b = dirac(0.5), DiscreteDist([0.0, 1.0], [0.5, 0.5])
    np.testing.assert_allclose(sk(a), sk(b))
    assert not np.allclose(sk(a.shift(0.5)), sk(b.shift(0.5)))
    assert sk.bellman(0.5, [1.0], [sk(a)]) is None
    with pytest.raises(UserError, match="strictly increasing"):
        CategoricalSketch(support=[0.0, 0.0, 1.0])


def test_max_min_operator_app_b32():
    gamma, big_k = 0.9, 4
    s1 = DiscreteDist(np.linspace(0, gamma, 5), np.full(5, 0.2))
    s2 = DiscreteDist(np.linspace(gamma / big_k, gamma + gamma / big_k, 5), np.full(5, 0.2))
    mx, mn = SupportMax(), SupportMin()
    got = mx.bellman(0.0, [0.5, 0.5], [mx(s1), mx(s2)])
    assert got[0] == pytest.approx(gamma + gamma / big_k)
    assert mn.bellman(1.0, [0.5, 0.5], [mn(s1), mn(s2)], 0.5)[0] == pytest.approx(1.0)
    # a next state with zero transition probability does not count
    assert mx.bellman(0.0, [1.0, 0.0], [mx(s1), mx(s2)])[0] == pytest.approx(gamma)
    assert mx.bellman(0.0, [1.0], [mx(s1)], -1.0) is None
    assert mx.plugin(np.array([[1.0], [3.0], [2.0]]))[0] == 3.0


def test_exp_poly_operator_undiscounted_only():
    rng = np.random.default_rng(6)
    sk = ExpPolySketch(3, 0.5)
    ds, w, r = _instance(rng)
    d = ds[0]
    np.testing.assert_allclose(
        sk(d), [d.expect(lambda x, j=j: x ** j * np.exp(0.5 * x)) for j in range(4)])
    np.testing.assert_allclose(sk.bellman(r, w, [sk(e) for e in ds]),
                               sk(mixture(ds, w).shift(r)), rtol=1e-12)
    assert sk.bellman(r, w, [sk(e) for e in ds], 0.9) is None
    flat = ExpPolySketch(3, 0.0)  # lambda = 0: moments with psi_0 = 1, closed when discounted
    np.testing.assert_allclose(flat.bellman(r, w, [flat(e) for e in ds], 0.9),
                               flat(mixture(ds, w).affine(r, 0.9)), rtol=1e-12)
    manual = np.exp(0.5 * r) * sum(comb(2, j) * r ** (2 - j) * sk(d)[j] for j in range(3))
    assert sk.bellman(r, [1.0], [sk(d)])[2] == pytest.approx(manual)


def test_quantile_sketch_levels_and_plugin():
    q = QuantileSketch(n=4)
    np.testing.assert_allclose(q.taus, [1 / 8, 3 / 8, 5 / 8, 7 / 8])
    d = DiscreteDist(np.arange(8.0), np.full(8, 1 / 8))
    np.testing.assert_allclose(q(d), [0.0, 2.0, 4.0, 6.0])
    pooled = q.plugin(np.array([[0.0, 1.0, 2.0, 3.0], [10.0, 11.0, 12.0, 13.0]]))
    np.testing.assert_allclose(pooled, [0.0, 2.0, 10.0, 12.0])
    med = make_sketch("median")
    assert med(DiscreteDist([0.0, 1.0], [0.5, 0.5]))[0] == 0.0
    assert med.plugin(np.array([[3.0], [1.0], [2.0], [5.0]]))[0] == 2.0  # lower median
    with pytest.raises(UserError, match=r"\(0, 1\]"):
        QuantileSketch([0.0, 0.5])


def test_registry_and_bad_input():
    for name, entry in SKETCHES.items():
        sk = make_sketch(name)
        assert sk.name == name and entry.description
        v = sk(random_discrete(np.random.default_rng(0), 3, 0.0, 4.0))
        assert v.shape == (sk.dim,) and np.all(np.isfinite(v))
        assert sk.linear == (name in {"moments", "normalized_moments", "exp_poly",
                                      "categorical"})
    with pytest.raises(UserError, match="unknown sketch 'nope'"):
        make_sketch("nope")
    with pytest.raises(UserError, match=">= 1"):
        raw_moments(0)
    sk = raw_moments(2)
    with pytest.raises(UserError, match="sum to 1"):
        sk.bellman(0.0, [0.5, 0.6], [[0.0, 0.0], [1.0, 1.0]])
    with pytest.raises(UserError, match=r"shape \(k, 2\)"):
        sk.bellman(0.0, [1.0], [[0.0, 0.0, 0.0]])
    with pytest.raises(UserError, match="DiscreteDist"):
        sk([0.0, 1.0])
