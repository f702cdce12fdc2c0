"""DiscreteDist: exact mixture / pushforward / quantile / W1, and input validation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import wasserstein_distance

from distalign.errors import UserError
from distalign.sketches.distribution import (
    DiscreteDist,
    dirac,
    mixture,
    random_discrete,
    w1,
)


def test_canonical_form_merges_duplicates_and_drops_zeros():
    d = DiscreteDist([2.0, 0.0, 2.0, 1.0], [0.25, 0.25, 0.5, 0.0])
    assert d.atoms.tolist() == [0.0, 2.0]
    assert d.probs.tolist() == [0.25, 0.75]
    kept = DiscreteDist([1.0, 0.0], [1.0, 0.0], drop_zeros=False)
    assert kept.atoms.tolist() == [0.0, 1.0] and kept.probs.tolist() == [0.0, 1.0]
    assert kept.support_max() == 1.0 and kept.support_min() == 1.0  # zero mass is no support
    assert kept.quantile(0.5) == 1.0 and kept.mean() == 1.0
    with pytest.raises(ValueError, match="read-only"):
        d.atoms[0] = 5.0  # read-only


@pytest.mark.parametrize("atoms, probs, msg", [
    ([], [], "empty support"),
    ([0.0, 1.0], [0.5, 0.6], "sum to 1"),
    ([0.0, 1.0], [1.5, -0.5], ">= 0"),
    ([0.0, 1.0], [1.0], "same length"),
    ([0.0, np.inf], [0.5, 0.5], "finite"),
])
def test_bad_distributions_raise_user_error(atoms, probs, msg):
    with pytest.raises(UserError, match=msg):
        DiscreteDist(atoms, probs)


def test_mixture_shift_affine_exact():
    a = DiscreteDist([0.0, 2.0], [0.5, 0.5])
    b = DiscreteDist([1.0, 2.0], [0.25, 0.75])
    m = mixture([a, b], [0.2, 0.8])
    assert m.atoms.tolist() == [0.0, 1.0, 2.0]
    np.testing.assert_allclose(m.probs, [0.1, 0.2, 0.7], atol=1e-15)
    assert mixture([a, b], [1.0, 0.0]).isclose(a)
    s = m.shift(0.5)
    np.testing.assert_allclose(s.atoms, [0.5, 1.5, 2.5])
    np.testing.assert_allclose(s.probs, m.probs)
    f = m.affine(1.0, 0.5)
    np.testing.assert_allclose(f.atoms, [1.0, 1.5, 2.0])
    assert m.affine(3.0, 0.0).isclose(dirac(3.0))  # gamma = 0 merges every atom
    assert m.mean() == pytest.approx(0.2 + 1.4)
    assert s.mean() == pytest.approx(m.mean() + 0.5)
    with pytest.raises(UserError, match="sum to 1"):
        mixture([a, b], [0.5, 0.6])
    with pytest.raises(UserError, match="2 components but 3"):
        mixture([a, b], [0.5, 0.25, 0.25])


def test_cdf_is_right_continuous_and_quantile_is_generalized_inverse():
    d = DiscreteDist([0.0, 1.0, 3.0], [0.2, 0.3, 0.5])
    np.testing.assert_allclose(d.cdf([-1.0, 0.0, 0.5, 1.0, 2.9, 3.0, 9.0]),
                               [0.0, 0.2, 0.2, 0.5, 0.5, 1.0, 1.0])
    # F^-1(tau) = inf{x : F(x) >= tau}: at tau = F(atom) it is that atom (left-continuous)
    assert d.quantile(0.2) == 0.0 and d.quantile(0.2000001) == 1.0
    assert d.quantile(0.5) == 1.0 and d.quantile(1.0) == 3.0
    assert DiscreteDist([0.0, 1.0], [0.5, 0.5]).quantile(0.5) == 0.0  # lower median
    # rounding: 0.1 + 0.2 + 0.2 reaches 0.5
    assert DiscreteDist([0, 1, 2, 3], [0.1, 0.2, 0.2, 0.5]).quantile(0.5) == 2.0
    with pytest.raises(UserError, match=r"\(0, 1\]"):
        d.quantile(0.0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        e = random_discrete(rng, 5, 0.0, 1.0)
        for tau in rng.uniform(0.01, 1.0, 5):
            brute = min(x for x in e.atoms if e.cdf(x) >= tau - 1e-12)
            assert e.quantile(tau) == brute


def test_app_b33_example5_median_of_mixture():
    k = 0.3
    z = DiscreteDist([0.0, 1.0], [0.2, 0.8])
    y = DiscreteDist([0.0, k], [0.6, 0.4])
    assert z.quantile(0.5) == 1.0 and y.quantile(0.5) == 0.0
    assert mixture([z, y], [0.5, 0.5]).quantile(0.5) == pytest.approx(k)


def test_w1_matches_independent_computations():
    rng = np.random.default_rng(1)
    for _ in range(30):
        p, q = random_discrete(rng, 4, -1, 2), random_discrete(rng, 6, 0, 3)
        ref = wasserstein_distance(p.atoms, q.atoms, p.probs, q.probs)
        assert w1(p, q) == pytest.approx(ref, abs=1e-12)
        # brute force: integrate |F_p - F_q| on a fine grid
        xs = np.linspace(-1.5, 3.5, 200_001)
        brute = np.sum(np.abs(p.cdf(xs[:-1]) - q.cdf(xs[:-1])) * np.diff(xs))
        assert w1(p, q) == pytest.approx(brute, abs=2e-4)
    # equal weights: W1 = mean |sorted x - sorted y|
    x, y = rng.uniform(size=7), rng.uniform(size=7)
    ex = DiscreteDist(x, np.full(7, 1 / 7))
    ey = DiscreteDist(y, np.full(7, 1 / 7))
    assert w1(ex, ey) == pytest.approx(np.mean(np.abs(np.sort(x) - np.sort(y))))
    assert w1(dirac(0.0), dirac(2.5)) == 2.5 and w1(ex, ex) == 0.0


def test_moments_sample_and_random_discrete():
    d = DiscreteDist([-1.0, 0.5, 2.0], [0.3, 0.3, 0.4])
    assert d.moment(0) == 1.0
    assert d.moment(3) == pytest.approx(0.3 * -1 + 0.3 * 0.125 + 0.4 * 8)
    np.testing.assert_allclose(d.raw_moments(3), [d.moment(j) for j in range(4)])
    assert d.variance() == pytest.approx(d.moment(2) - d.mean() ** 2)
    assert d.central_moment(3) == pytest.approx(
        d.moment(3) - 3 * d.mean() * d.moment(2) + 2 * d.mean() ** 3)
    x = d.sample(np.random.default_rng(2), 200_000)
    assert set(np.unique(x)) <= set(d.atoms)
    assert x.mean() == pytest.approx(d.mean(), abs=0.02)
    g = random_discrete(np.random.default_rng(3), 3, grid=[0.0, 1.0, 2.0, 3.0])
    assert len(g) == 3 and set(g.atoms) <= {0.0, 1.0, 2.0, 3.0}
    with pytest.raises(UserError, match="n_atoms"):
        random_discrete(np.random.default_rng(0), 0)
    with pytest.raises(UserError, match="integer >= 0"):
        d.moment(-1)
