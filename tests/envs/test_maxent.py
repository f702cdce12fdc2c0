"""Chapter 5's theory on exact discounted MDPs: Lemma 5.2.2, Thm 5.2.4, Cor 5.2.5, Eq. 5.3."""

from __future__ import annotations

import numpy as np
import pytest

from distalign.envs.finite import (
    DiscountedMDP,
    equivalent_reward,
    gridworld,
    policy_kl,
    policy_return,
    random_discounted_mdp,
    regret,
    sequential_kl,
    soft_policy_evaluation,
    soft_value_iteration,
)
from distalign.errors import UserError

ALPHA = 0.3


@pytest.fixture(params=[0, 1, 2])
def mdp(request):
    rng = np.random.default_rng(request.param)
    if request.param == 2:
        return gridworld(n=3, gamma=0.8, slip=0.3, rng=rng)
    return random_discounted_mdp(S=6, A=3, gamma=0.85, rng=rng)


def _random_policy(mdp, rng):
    return rng.dirichlet(np.ones(mdp.A), size=mdp.S)


def test_soft_vi_satisfies_ziebarts_relations_and_is_the_maxent_optimum(mdp):
    Q, V, pi = soft_value_iteration(mdp, ALPHA)
    assert np.allclose(V, ALPHA * np.log(np.exp(Q / ALPHA).sum(-1)), atol=1e-10)
    assert np.allclose(pi, np.exp((Q - V[:, None]) / ALPHA), atol=1e-10)
    Qe, Ve = soft_policy_evaluation(mdp, pi, ALPHA)  # pi*'s own soft values are Q*, V*
    assert np.allclose(Qe, Q, atol=1e-8) and np.allclose(Ve, V, atol=1e-8)
    rng = np.random.default_rng(0)
    for _ in range(20):  # no other policy has a larger soft value anywhere
        assert np.all(soft_policy_evaluation(mdp, _random_policy(mdp, rng), ALPHA)[1]
                      <= V + 1e-9)


def test_soft_policy_evaluation_matches_monte_carlo():
    mdp = random_discounted_mdp(S=4, A=2, gamma=0.7, rng=np.random.default_rng(3))
    rng = np.random.default_rng(1)
    pi = _random_policy(mdp, rng)
    _, V = soft_policy_evaluation(mdp, pi, ALPHA)
    G = np.zeros(4000)
    for i in range(G.size):
        s, disc = 0, 1.0
        for _ in range(60):
            a = rng.choice(mdp.A, p=pi[s])
            G[i] += disc * (mdp.reward[s, a] - ALPHA * np.log(pi[s, a]))
            s = rng.choice(mdp.S, p=mdp.P[s, a])
            disc *= mdp.gamma
    assert abs(G.mean() - V[0]) < 4 * G.std() / np.sqrt(G.size)


def test_lemma_5_2_2_every_equivalent_reward_keeps_pi_star_and_q_has_that_form(mdp):
    _, _, pi_star = soft_value_iteration(mdp, ALPHA)
    rng = np.random.default_rng(4)
    for _ in range(3):
        beta = rng.normal(size=mdp.S) * 3
        r = equivalent_reward(mdp, pi_star, ALPHA, beta)
        Q, V, pi = soft_value_iteration(mdp.with_reward(r), ALPHA)
        assert np.allclose(pi, pi_star, atol=1e-8)
        assert np.allclose(Q, ALPHA * np.log(pi_star) + beta[:, None], atol=1e-8)
        assert np.allclose(V, beta, atol=1e-8)  # soft V* = beta(s)
    # and a reward outside the class (an action-dependent perturbation) changes pi*
    r_bad = equivalent_reward(mdp, pi_star, ALPHA, np.zeros(mdp.S)) + rng.normal(size=(mdp.S,
                                                                                       mdp.A))
    assert not np.allclose(soft_value_iteration(mdp.with_reward(r_bad), ALPHA)[2], pi_star,
                           atol=1e-3)


def test_theorem_5_2_4_policy_deviation(mdp):
    """Q_*^{pi*} - Q_*^pi = alpha D-bar(pi || pi*), for any pi, to numerical precision."""
    Q_star, _, pi_star = soft_value_iteration(mdp, ALPHA)
    rng = np.random.default_rng(5)
    for _ in range(5):
        pi = _random_policy(mdp, rng)
        Q_pi, _ = soft_policy_evaluation(mdp, pi, ALPHA)
        assert np.allclose(Q_star - Q_pi, ALPHA * sequential_kl(mdp, pi, pi_star), atol=1e-8)
    assert np.allclose(sequential_kl(mdp, pi_star, pi_star), 0.0, atol=1e-12)


def test_corollary_5_2_5_regret_does_not_depend_on_beta(mdp):
    _, _, pi_star = soft_value_iteration(mdp, ALPHA)
    rng = np.random.default_rng(6)
    pi = _random_policy(mdp, rng)
    regs = [regret(mdp, pi, ALPHA, reward=equivalent_reward(mdp, pi_star, ALPHA, b))
            for b in (np.zeros(mdp.S), rng.normal(size=mdp.S) * 5, rng.normal(size=mdp.S))]
    for r in regs[1:]:
        assert np.allclose(r, regs[0], atol=1e-8)
    # ... while Q^pi itself does depend on beta
    qs = [soft_policy_evaluation(mdp, pi, ALPHA, equivalent_reward(mdp, pi_star, ALPHA, b))[0]
          for b in (np.zeros(mdp.S), np.ones(mdp.S))]
    assert not np.allclose(qs[0], qs[1])


def test_eq_5_3_regret_decomposition(mdp):
    """-Reg(s, a) = alpha (log pi*(a|s) - D-bar(pi || pi*; s, a))."""
    _, _, pi_star = soft_value_iteration(mdp, ALPHA)
    rng = np.random.default_rng(7)
    pi = _random_policy(mdp, rng)
    lhs = -regret(mdp, pi, ALPHA)
    rhs = ALPHA * (np.log(pi_star) - sequential_kl(mdp, pi, pi_star))
    assert np.allclose(lhs, rhs, atol=1e-8)
    assert np.all(regret(mdp, pi, ALPHA) >= -ALPHA * np.log(pi_star).max() - 1e-9)


def test_sequential_kl_matches_its_series():
    mdp = random_discounted_mdp(S=3, A=2, gamma=0.6, rng=np.random.default_rng(8))
    rng = np.random.default_rng(2)
    pi, ref = _random_policy(mdp, rng), _random_policy(mdp, rng)
    kl = policy_kl(pi, ref)
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    series, dist = np.zeros((mdp.S, mdp.A)), mdp.P.copy()  # dist[s, a, :] = law of s_l
    for level in range(1, 80):
        series += mdp.gamma**level * dist @ kl
        dist = dist @ P_pi
    assert np.allclose(sequential_kl(mdp, pi, ref), series, atol=1e-10)


def test_gridworld_and_returns():
    g = gridworld(n=4, slip=0.1, rng=np.random.default_rng(0))
    assert np.allclose(g.P.sum(-1), 1.0) and g.P[15, :, 15].min() == 1.0
    _, _, pi_star = soft_value_iteration(g, 0.05)
    unif = np.full((g.S, g.A), 0.25)
    assert policy_return(g, pi_star) > policy_return(g, unif)


@pytest.mark.parametrize("call, match", [
    (lambda m: soft_value_iteration(m, 0.0), "alpha"),
    (lambda m: soft_policy_evaluation(m, np.ones((m.S, m.A)), 0.1), "probability"),
    (lambda m: soft_policy_evaluation(m, np.ones((2, 2)) / 2, 0.1), "shape"),
    (lambda m: equivalent_reward(m, np.eye(m.A)[np.zeros(m.S, int)], 0.1, np.zeros(m.S)),
     "full support"),
    (lambda m: DiscountedMDP(m.P, m.reward, 1.0, m.init), "gamma"),
    (lambda m: DiscountedMDP(m.P[:, :, :-1], m.reward, 0.9, m.init), "shape"),
])
def test_bad_input(call, match):
    m = random_discounted_mdp(S=3, A=2, gamma=0.9, rng=np.random.default_rng(0))
    with pytest.raises(UserError, match=match):
        call(m)
