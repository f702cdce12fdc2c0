"""Executable counterexamples to the chapter-4 statements that are wrong
(docs/algorithms/chapter4-errata.md lists each with the test that demonstrates it)."""

from __future__ import annotations

import numpy as np
import pytest

from distalign.envs.finite import one_hot_features, random_mdp
from distalign.experiments.sflsvi_regret import steering_job
from distalign.lsvi import LSVIConfig
from distalign.lsvi.bounds import (
    bandit_lower_bound,
    bonus_sum_bound,
    expected_regret_bound,
    lemma_b43_count_bound,
    linear_eluder_dimension,
    one_state_bonuses,
    proof_step,
    thm_4_5_5_bound,
)
from distalign.lsvi.runner import make_learner
from distalign.sketches.checks import check_closedness, check_unbiasedness
from distalign.sketches.distribution import dirac, mixture, random_discrete
from distalign.sketches.functionals import central_moments, make_sketch

# ----------------------------------------------------------------------- Lemma B.4.4


@pytest.fixture(scope="module")
def one_state():
    """SF-LSVI's own widths on one state-action pair, H = 1, beta = 1, lambda = 1."""
    return one_state_bonuses(10_000, beta=1.0, lam=1.0)


def test_lemma_b44_bonus_sum_exceeds_its_claimed_bound(one_state):
    b = one_state
    k = np.arange(1, b.size + 1)
    np.testing.assert_allclose(b, 2.0 / np.sqrt(k), rtol=1e-9)  # 2 sqrt(beta / (lam + k - 1))
    dim_e = linear_eluder_dimension(one_hot_features(1, 1).reshape(1, -1))
    assert dim_e == 1
    H = 1
    claimed = H * dim_e  # Lemma B.4.4: sum_k b^k <= H dim_E(F^N, 1/T)
    assert b.sum() > 390 * claimed  # 397 at K = 10^4
    assert np.minimum(b, H).sum() > 390 * claimed  # capping each bonus at H changes nothing
    # ... and it grows like sqrt(K): no bound independent of K and beta can hold
    assert b[:2500].sum() == pytest.approx(b.sum() / 2, rel=0.02)


def test_lemma_b43_holds_and_the_corrected_bound_holds(one_state):
    b = one_state
    for eps in (0.03, 0.1, 0.5, 1.0):
        assert (b > eps).sum() <= lemma_b43_count_bound(eps, beta=1.0, dim_e=1)
    T = b.size
    assert np.minimum(b, 1.0).sum() <= bonus_sum_bound(H=1, T=T, dim_e=1, beta=1.0)
    # the correct bound grows with beta: the regret bound depends on beta, hence on N
    assert bonus_sum_bound(1, T, 1, 4.0) > 1.9 * bonus_sum_bound(1, T, 1, 1.0) - 2


def test_the_proof_step_of_lemma_b44_needs_at_least_t_bonuses_above_the_threshold(one_state):
    """At threshold sqrt(M) e_t, M > 1, fewer than t bonuses exceed it, so Lemma B.4.3 (which
    holds) says nothing about t, and the inferred t <= (4 beta/(M e_t^2) + 1) dim_E fails."""
    step = proof_step(one_state, beta=1.0, dim_e=1, M=4.0)
    assert step["b43_holds"]
    assert np.all(step["count_above"] < step["t"])
    assert not step["inference_holds"] and step["first_failure"] == 2
    ok = proof_step(one_state, beta=1.0, dim_e=1, M=1.0)  # the legitimate threshold e_t
    assert ok["b43_holds"] and ok["inference_holds"]


def test_thm_455_is_below_the_bandit_lower_bound():
    """The A-armed bandit is SF-LSVI's setting with S = H = 1 and one-hot features
    (dim_E = A); the theorem's bound on E[Reg] falls below the minimax lower bound."""
    assert linear_eluder_dimension(np.eye(4)) == 4  # one-hot features: dim_E = A
    A, K = 10**6, 10**13
    bound, delta = expected_regret_bound(H=1, K=K, dim_e=A)
    lower = bandit_lower_bound(A, K)
    assert bound < lower / 2  # 5.5e7 vs 1.6e8
    assert 0 < delta < 1e-3
    # the minimiser: no delta does better (a coarse scan)
    for d in np.geomspace(1e-12, 0.5, 40):
        assert thm_4_5_5_bound(1, K, A, d) + d * K >= bound * (1 - 1e-9)


# ------------------------------------------------------- SF-LSVI's actions are LSVI-UCB's


@pytest.mark.parametrize("spec", [
    {"name": "random", "H": 4, "kwargs": {"S": 4, "A": 3}},
    {"name": "linear", "H": 4, "kwargs": {"S": 6, "A": 3, "d": 3}},  # the MDP's own features
])
def test_sf_lsvi_takes_lsvi_ucbs_actions_whatever_the_moments(spec):
    """N in {1, 2, 4, 8}, raw or normalized moments, with or without projection or the
    cross-term bonus: 24 learners, one sequence of actions."""
    acts = steering_job(spec, bonus=1.0, lam=0.1, K=40, seed=3, n_list=[1, 2, 4, 8])["actions"]
    assert acts.shape[0] == 1 + 4 * 2 * 3
    for a in acts[1:]:
        np.testing.assert_array_equal(a, acts[0])


def test_the_higher_moment_statistics_never_reach_q():
    """Scramble every statistic that only the higher-moment targets use: Q and the policy do
    not move (Q uses the first-moment fit and width only, whose target is r + V_{h+1})."""
    mdp = random_mdp(S=4, A=2, H=4, rng=np.random.default_rng(0))
    agent = make_learner(mdp, LSVIConfig(n_moments=4, bonus=1.0, lam=0.5), 0)
    rng, sampler = np.random.default_rng(1), mdp.sampler()
    for _ in range(50):
        agent.observe(*sampler.episode(agent.plan(rng), rng))
    u = np.random.default_rng(2).random((mdp.H, mdp.S))
    pi = agent._backward(u=u)
    Q, psi = agent.last["Q"].copy(), agent.last["psi_v"].copy()
    agent.G[:, 2:] = np.random.default_rng(3).normal(size=agent.G[:, 2:].shape) * 1e3
    pi2 = agent._backward(u=u)
    np.testing.assert_array_equal(pi2, pi)
    np.testing.assert_allclose(agent.last["Q"], Q, rtol=0, atol=1e-12)
    assert not np.allclose(agent.last["psi_v"][:-1, :, 1:], psi[:-1, :, 1:])  # moments moved


# ------------------------------------------------------------------- Thm 4.3.6, Lemma 4.3.5


def test_bu_and_bc_sketches_of_degree_two_are_not_affine_in_the_law():
    """Thm 4.3.6's proof: 'BU and Lemma 4.3.5 make psi affine in the law'. The mean-variance
    sketch is BC and BU (computed), yet psi of a mixture is not the mixture of psi; every
    functional in the span of exponential polynomials E[Z^l exp(lambda Z)] is affine, so its
    span is no such span, and the theorem's conclusion would exclude it."""
    rng = np.random.default_rng(0)
    for sketch in (make_sketch("mean_variance"), central_moments(3)):
        assert check_closedness(sketch, rng, trials=3, configs=8, n_verify=10).verdict is True
        assert check_unbiasedness(sketch, rng, n_mc=500, instances=2).verdict is True
        a, b = dirac(0.0), dirac(2.0)
        mix = sketch(mixture([a, b], [0.5, 0.5]))
        affine = 0.5 * sketch(a) + 0.5 * sketch(b)
        assert mix[1] == pytest.approx(1.0) and affine[1] == pytest.approx(0.0)
    # the exp-polynomial sketch is affine (its own operator is a weighted average)
    ep = make_sketch("exp_poly")
    d1, d2 = random_discrete(rng, 3, 0, 2), random_discrete(rng, 3, 0, 2)
    np.testing.assert_allclose(ep(mixture([d1, d2], [0.3, 0.7])), 0.3 * ep(d1) + 0.7 * ep(d2),
                               rtol=1e-12)


def test_lemma_435_converse_fails_for_the_variance_alone():
    """Var is homogeneous of degree 2, Var = E[(Z_1 - Z_2)^2 / 2] over two independent draws,
    yet no estimator from any number of sampled variances is unbiased."""
    rng = np.random.default_rng(1)
    for _ in range(5):
        d = random_discrete(rng, 4, 0.0, 3.0)
        x, p = d.atoms, d.probs
        h = 0.5 * (x[:, None] - x[None, :]) ** 2
        assert p @ h @ p == pytest.approx(d.variance(), rel=1e-12)
        # §4.3.2's display without the 1/2 is twice the variance
        assert p @ (x[:, None] ** 2 - 2 * np.outer(x, x) + x[None, :] ** 2) @ p == (
            pytest.approx(2 * d.variance(), rel=1e-12))
    res = check_unbiasedness(make_sketch("variance"), rng, n_mc=500, instances=4)
    assert res.verdict is False and res.refuted_for == "any k"
    assert res.existence["max_rel_residual"][-1] > 1e-2

