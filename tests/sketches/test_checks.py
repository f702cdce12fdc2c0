"""The numerical decisions of Bellman closedness and unbiasedness, including that they can
fail: wrong operators are caught and biased estimators rejected."""

from __future__ import annotations

import numpy as np
import pytest

from distalign.errors import UserError
from distalign.sketches.checks import (
    check_closedness,
    check_unbiasedness,
    existence_residuals,
    find_partner,
    transition_grid,
)
from distalign.sketches.distribution import DiscreteDist, mixture, random_discrete
from distalign.sketches.functionals import (
    MeanVariance,
    MomentPolynomialSketch,
    VarianceOnly,
    central_moments,
    make_sketch,
    raw_moments,
)

FAST = dict(trials=4, configs=16, n_verify=15)
FAST_U = dict(n_mc=1000, instances=4, k_max=4)


def rng(seed):
    return np.random.default_rng(seed)


def test_find_partner_has_same_sketch_but_is_different():
    base = DiscreteDist([0.5, 1.5, 3.0], [0.3, 0.3, 0.4])
    for name, same in (("variance", lambda a, b: np.isclose(a.variance(), b.variance())),
                       ("max", lambda a, b: a.support_max() == b.support_max()),
                       ("moments", lambda a, b: np.allclose(a.raw_moments(3), b.raw_moments(3)))):
        p = find_partner(make_sketch(name), base, rng(0))
        assert p is not None and p.residual <= 1e-10, name
        assert same(p.dist, base) and not p.dist.isclose(base, atol=1e-6), name
    p = find_partner(make_sketch("variance"), base, rng(1))
    assert abs(p.dist.mean() - base.mean()) > 1e-6  # Example 2's ingredient


@pytest.mark.parametrize("name, expected", [
    ("moments", True), ("mean_variance", True), ("max", True), ("min", True),
    ("variance", False), ("categorical", False), ("quantiles", False), ("median", False),
])
def test_closedness_verdicts(name, expected):
    res = check_closedness(make_sketch(name), rng(10), **FAST)
    assert res.verdict is expected, res.reason
    if expected is False:
        c = res.counterexample
        assert c["partner_residual"] <= 1e-10 and c["gap"] > 1e-6
        np.testing.assert_allclose(c["psi_eta_1"], c["psi_partner"], atol=1e-9)
    else:
        assert res.operator_max_error <= 1e-10 and res.partners_found > 0


def test_discounting_breaks_exp_poly_but_not_moments():
    assert check_closedness(make_sketch("exp_poly"), rng(11), **FAST).verdict is True
    disc = check_closedness(make_sketch("exp_poly"), rng(12), gamma=0.9, **FAST)
    assert disc.verdict is False and disc.operator_max_error is None
    assert check_closedness(make_sketch("moments"), rng(13), gamma=0.9, **FAST).verdict


class _NoBinomial(MomentPolynomialSketch):
    """Raw moments with the §4.4 display's operator taken literally (no C(n, j))."""

    def __init__(self):
        base = raw_moments(3)
        super().__init__("no_binomial", base.poly, 3, to_raw=base._to_raw, linear=True)

    def bellman(self, r, weights, child_values, gamma=1.0):
        m = np.concatenate([[1.0], np.asarray(weights) @ np.asarray(child_values)])
        return np.array([sum(r ** (n - j) * m[j] for j in range(n + 1)) for n in (1, 2, 3)])


class _FakeVarianceOperator(VarianceOnly):
    """Pretends the variance is closed by averaging the children's variances."""

    def bellman(self, r, weights, child_values, gamma=1.0):
        return np.array([np.asarray(weights) @ np.asarray(child_values)[:, 0] * gamma ** 2])


def test_wrong_operators_are_caught():
    res = check_closedness(_NoBinomial(), rng(14), **FAST)
    assert res.verdict is None and res.operator_max_error > 1e-3
    res = check_closedness(_FakeVarianceOperator(), rng(15), **FAST)
    assert res.verdict is False and res.operator_max_error > 1e-3


@pytest.mark.parametrize("name, verdict, k_min", [
    ("moments", True, 1), ("mean_variance", True, 2), ("central_moments", True, 3),
    ("categorical", True, 1), ("exp_poly", True, 1),
    ("max", False, None), ("quantiles", False, None), ("median", False, None),
    ("variance", False, None), ("mean_var_skewness", False, None),
])
def test_unbiasedness_verdicts(name, verdict, k_min):
    res = check_unbiasedness(make_sketch(name), rng(20), **FAST_U)
    assert res.verdict is verdict, res.reason
    assert res.existence["k_min_unbiased"] == k_min
    if verdict:
        assert res.estimator_mc["passed"]
    else:
        assert res.existence["max_rel_residual"][-1] > 1e-4


def test_text_mean_variance_estimator_is_rejected():
    res = check_unbiasedness(MeanVariance(between_ddof=0), rng(21), ks=(2,), **FAST_U)
    mc = res.estimator_mc
    assert not mc["passed"] and mc["max_abs_z"] > mc["z_crit"]
    assert mc["max_exact_rel_bias"] > 1e-3
    assert res.verdict is None and res.existence["k_min_unbiased"] == 2  # one exists


def test_variance_alone_needs_the_means():
    """Same variance, different means: the estimator sees one value, the target moves."""
    v = make_sketch("variance")
    z = DiscreteDist([0.0, 2.0], [0.5, 0.5])
    y = DiscreteDist([3.0, 5.0], [0.5, 0.5])
    res = existence_residuals(v, [z, y], [1, 2, 3, 4], transition_grid(2, 30, rng(0)))
    assert min(res.values()) > 1e-2
    # with the means carried (mean-variance) the same instance is solvable from k = 2
    res = existence_residuals(MeanVariance(), [z, y], [1, 2, 3],
                              transition_grid(2, 30, rng(0)))
    assert res[1] > 1e-2 and res[2] < 1e-10 and res[3] < 1e-10


def test_plugin_bias_of_max_is_negative_and_shrinks():
    mx = make_sketch("max")
    res = check_unbiasedness(mx, rng(22), ks=(1, 2, 5), **FAST_U)
    b = res.plugin_bias
    assert b[1] > b[2] > b[5] > 0
    ds = [random_discrete(rng(1), 3, 0, 4) for _ in range(3)]
    assert mx(mixture(ds, [0.2, 0.3, 0.5]))[0] == max(d.support_max() for d in ds)


def test_bad_arguments():
    with pytest.raises(UserError, match="ks"):
        check_unbiasedness(make_sketch("moments"), rng(0), ks=(0,))
    with pytest.raises(UserError, match="alpha"):
        check_unbiasedness(make_sketch("moments"), rng(0), alpha=1.5)
    with pytest.raises(UserError, match="gamma"):
        check_closedness(make_sketch("moments"), rng(0), gamma=float("nan"))


def test_not_bu_holds_only_up_to_k_max_unless_the_degree_is_reached():
    """central_moments(6) without its estimator: no unbiased estimator from k <= 5 samples
    exists, one from 6 does. At k_max = 5 the decision is "not BU up to k = 5", never "not BU";
    the default k_max is the sketch's degree, which decides for every k."""
    from distalign.sketches.checks import default_k_max

    cm6 = central_moments(6)
    bare = MomentPolynomialSketch("cm6_bare", cm6.poly, 6)  # same values, no estimator
    assert default_k_max(bare) == 6 and default_k_max(make_sketch("quantiles")) == 4
    short = check_unbiasedness(bare, rng(30), n_mc=200, instances=1, k_max=5)
    assert short.verdict is False and short.refuted_for == "k <= 5" and short.k_max == 5
    assert "not BU up to k = 5" in short.reason
    full = check_unbiasedness(bare, rng(30), n_mc=200, instances=1)
    assert full.k_max == 6 and full.existence["complete"]
    assert full.verdict is None and full.existence["k_min_unbiased"] == 6
    # with the U-statistic supplied the sketch is BU, even when k_max stops short of 6
    assert check_unbiasedness(cm6, rng(31), n_mc=500, instances=2, k_max=5).verdict is True


def test_a_refutation_at_the_degree_or_by_moving_mass_covers_every_k():
    variance = check_unbiasedness(make_sketch("variance"), rng(32), **FAST_U)
    assert variance.refuted_for == "any k" and variance.existence["split_gap"] > 1e-2
    skew = check_unbiasedness(make_sketch("mean_var_skewness"), rng(33), **FAST_U)
    # equal (mean, variance, skewness) fix the mixture's: no split certificate, so the
    # refutation holds for k <= k_max only (non-polynomial in P, so in fact for every k)
    assert skew.verdict is False and skew.refuted_for == "k <= 4"
    assert skew.existence["split_gap"] < 1e-9
