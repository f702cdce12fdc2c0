"""A sketch that steers (beyond the dissertation): exponential-utility control with the
exponential sketch E[exp(lam Z)], judged against the exact optimum."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from distalign.envs.finite import (
    one_hot_features,
    optimal_policy,
    random_mdp,
    return_distribution,
)
from distalign.errors import UserError
from distalign.lsvi import LSVIConfig
from distalign.lsvi.risk import (
    ExpUtilityLSVI,
    exp_utility,
    gamble_mdp,
    optimal_exp_utility_policy,
    run_utility_regret,
)
from distalign.lsvi.runner import make_learner


@pytest.mark.parametrize("lam", [-1.5, 0.7])
def test_backward_induction_is_the_optimum_over_all_markov_policies(lam):
    mdp = random_mdp(S=2, A=2, H=2, rng=np.random.default_rng(4))
    best = max(exp_utility(mdp, lam, np.array(p).reshape(2, 2))
               for p in itertools.product(range(2), repeat=4))
    assert exp_utility(mdp, lam) == pytest.approx(best, abs=1e-12)
    assert exp_utility(mdp, lam, optimal_exp_utility_policy(mdp, lam)) == pytest.approx(best)


def test_the_closed_recursion_equals_the_utility_of_the_exact_return_law():
    mdp = random_mdp(S=3, A=2, H=4, rng=np.random.default_rng(5))
    pi = np.random.default_rng(6).integers(0, 2, size=(mdp.H, mdp.S))
    laws = return_distribution(mdp, pi)
    for lam in (-2.0, 0.5):
        w = sum(mdp.init[s] * (p @ np.exp(lam * z)) for s, (z, p) in enumerate(laws))
        # the law's atoms are rounded to 10 decimals: agreement to ~1e-10, not bitwise
        assert exp_utility(mdp, lam, pi) == pytest.approx(np.log(w) / lam, rel=1e-9)


def test_the_exponential_sketch_steers_to_the_risk_averse_optimum():
    """The gamble is mean-optimal; for lam = -2 the sure reward is utility-optimal. The
    risk-neutral learner heads for the gamble, the exponential-sketch learner for the sure
    reward, and its utility regret per episode falls towards 0."""
    mdp, lam, K = gamble_mdp(H=5), -2.0, 300
    assert np.all(optimal_policy(mdp) == 1) and np.all(optimal_exp_utility_policy(mdp, lam) == 0)
    gap = exp_utility(mdp, lam) - exp_utility(mdp, lam, optimal_policy(mdp))
    assert gap > 0.5
    risk = ExpUtilityLSVI(mdp.H, 1, 2, one_hot_features(1, 2), lam, bonus=0.03, ridge=0.01)
    neutral = make_learner(mdp, LSVIConfig(algo="lsvi-ucb", bonus=0.3, lam=0.01), K)
    r_risk = run_utility_regret(mdp, risk, K, 0, lam)
    r_neutral = run_utility_regret(mdp, neutral, K, 0, lam)
    assert r_risk[-30:].mean() < 0.1 < 0.2 < r_neutral[-30:].mean()
    assert r_risk.sum() < 0.5 * r_neutral.sum()  # about 0.25 over seeds 0..5
    assert np.all(risk.plan(np.random.default_rng(0)) == 0)
    assert np.all(r_risk >= -1e-12)


def test_bad_arguments():
    with pytest.raises(UserError, match="lambda"):
        exp_utility(gamble_mdp(), 0.0)
    with pytest.raises(UserError, match="bonus"):
        ExpUtilityLSVI(2, 1, 2, one_hot_features(1, 2), -1.0, bonus=-1.0)
