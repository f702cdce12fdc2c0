"""Finite MDPs: validation, exact solvers against brute force and Monte Carlo, generators."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from distalign.envs.finite import (
    EpisodicMDP,
    features_for,
    hard_linear_mdp,
    make_mdp,
    one_hot_features,
    optimal_policy,
    optimal_values,
    policy_values,
    random_linear_mdp,
    random_mdp,
    return_distribution,
    return_moments,
    river_swim,
)
from distalign.errors import UserError


@pytest.fixture
def tiny():
    return random_mdp(S=2, A=2, H=3, rng=np.random.default_rng(1), reward_atoms=2)


def test_optimal_values_match_brute_force_over_all_policies(tiny):
    best = -np.inf
    for flat in itertools.product(range(tiny.A), repeat=tiny.H * tiny.S):
        pi = np.array(flat).reshape(tiny.H, tiny.S)
        best = max(best, policy_values(tiny, pi)[1][0, 0])
    Q, V = optimal_values(tiny)
    assert V[0, 0] == pytest.approx(best, abs=1e-12)
    assert policy_values(tiny, optimal_policy(tiny))[1][0] == pytest.approx(V[0], abs=1e-12)
    assert np.allclose(V[:-1], Q.max(-1)) and np.all(V[-1] == 0)


def test_policy_values_and_moments_match_monte_carlo(tiny):
    rng = np.random.default_rng(0)
    pi = rng.dirichlet(np.ones(tiny.A), size=(tiny.H, tiny.S))  # a stochastic policy
    sampler = tiny.sampler()
    G = np.array([sampler.episode(pi, rng)[2].sum() for _ in range(40_000)])
    _, V = policy_values(tiny, pi)
    _, Vm = return_moments(tiny, pi, 3)
    assert Vm[0, 0, 1] == pytest.approx(V[0, 0], abs=1e-12)
    for n in (1, 2, 3):
        mc = (G**n).mean()
        se = (G**n).std() / np.sqrt(G.size)
        assert abs(mc - Vm[0, 0, n]) < 4.5 * se, n


def test_return_distribution_is_exact_and_agrees_with_moments():
    mdp = random_mdp(S=3, A=2, H=4, rng=np.random.default_rng(2), reward_atoms=2)
    pi = optimal_policy(mdp)
    laws = return_distribution(mdp, pi)
    _, Vm = return_moments(mdp, pi, 4)
    for s, (atoms, probs) in enumerate(laws):
        assert probs.sum() == pytest.approx(1.0) and np.all(np.diff(atoms) > 0)
        assert atoms.min() >= 0 and atoms.max() <= mdp.H
        for n in range(5):
            assert (probs * atoms**n).sum() == pytest.approx(Vm[0, s, n], rel=1e-9, abs=1e-12)


def test_river_swim_is_as_documented():
    m = river_swim(S=6, H=20)
    P = m.P[0]
    assert P[0, 0, 0] == 1.0 and P[3, 0, 2] == 1.0  # LEFT moves left (stays in 0)
    assert P[0, 1, 1] == pytest.approx(0.6) and P[2, 1, 3] == pytest.approx(0.35)
    assert P[2, 1, 1] == pytest.approx(0.05) and P[5, 1, 5] == pytest.approx(0.6)
    assert m.mean_reward[0, 0, 0] == 0.005 and m.mean_reward[0, 5, 1] == 1.0
    assert np.all(optimal_policy(m)[:10] == 1)  # swim right early in the episode
    bern = river_swim(rewards="bernoulli")
    assert np.allclose(bern.mean_reward, river_swim().mean_reward)


def test_linear_mdps_are_linear():
    m = random_linear_mdp(S=12, A=3, H=4, d=5, rng=np.random.default_rng(0))
    phi = m.features.reshape(-1, 5)
    for h in range(m.H):
        M, *_ = np.linalg.lstsq(phi, m.P[h].reshape(-1, m.S), rcond=None)
        assert np.allclose(phi @ M, m.P[h].reshape(-1, m.S), atol=1e-12)
        assert np.all(M >= -1e-9)  # mu_h rows are distributions
    hard = hard_linear_mdp(H=5, d=4, rng=np.random.default_rng(3))
    phi = hard.features.reshape(-1, hard.features.shape[-1])
    for h in range(hard.H):
        M, *_ = np.linalg.lstsq(phi, hard.P[h].reshape(-1, 2), rcond=None)
        assert np.allclose(phi @ M, hard.P[h].reshape(-1, 2), atol=1e-12)
    # the optimal action in the chain is the hidden sign vector sign(mu_h)
    signs = hard.features[0, :, 1:4]
    mu = np.array(hard.info["mu"])
    pi = optimal_policy(hard)
    assert np.array_equal(signs[pi[:-1, 0]], np.sign(mu[:-1]))


def test_features():
    phi = one_hot_features(3, 2)
    assert phi.shape == (3, 2, 6) and np.array_equal(phi.reshape(6, 6), np.eye(6))
    m = random_linear_mdp(5, 2, 3, 4, np.random.default_rng(0))
    assert features_for(m).shape == (5, 2, 4) and features_for(m, "onehot").shape == (5, 2, 10)
    with pytest.raises(UserError, match="no feature map"):
        features_for(river_swim(), "own")


@pytest.mark.parametrize("bad, match", [
    (dict(P=np.full((2, 2, 2, 2), 0.3)), "probability vector"),
    (dict(P=np.ones((2, 2, 2))), "shape"),
    (dict(reward_values=np.full((2, 2, 2, 1), 2.0)), r"\[0, 1\]"),
    (dict(reward_values=np.full((2, 2, 2, 1), np.nan)), "NaN"),
    (dict(init=np.array([0.5, 0.6])), "init"),
    (dict(reward_probs=np.ones((2, 2, 2, 2))), "shape"),
])
def test_malformed_arrays_are_refused(bad, match):
    arrays = dict(P=np.full((2, 2, 2, 2), 0.5), reward_values=np.zeros((2, 2, 2, 1)),
                  reward_probs=np.ones((2, 2, 2, 1)), init=np.array([1.0, 0.0]))
    with pytest.raises(UserError, match=match):
        EpisodicMDP(**{**arrays, **bad})


def test_make_mdp_names_and_errors():
    rng = np.random.default_rng(0)
    for name in ("riverswim", "random", "linear", "hard-linear"):
        assert make_mdp(name, 5, rng).H == 5
    with pytest.raises(UserError, match="unknown MDP"):
        make_mdp("gridworld", 5, rng)
    with pytest.raises(UserError, match="bad parameter"):
        make_mdp("riverswim", 5, rng, colour="red")
    with pytest.raises(UserError, match="S >= 2"):
        river_swim(S=1)


@pytest.mark.parametrize("call", [lambda: river_swim(H=0), lambda: random_mdp(3, 2, 0, None),
                                  lambda: random_linear_mdp(3, 2, 0, 2, None),
                                  lambda: hard_linear_mdp(0, 3, None)])
def test_horizon_below_one_is_refused(call):
    with pytest.raises(UserError, match="H"):
        call()
