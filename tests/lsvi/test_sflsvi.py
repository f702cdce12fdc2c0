"""SF-LSVI against a brute-force re-solve of Alg. 3 and against LSVI-UCB; the baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from distalign.envs.finite import (
    one_hot_features,
    optimal_values,
    random_linear_mdp,
    random_mdp,
    return_moments,
    river_swim,
)
from distalign.errors import UserError
from distalign.lsvi import LSVIConfig, linear, lsvi_ucb, run_learner, sflsvi
from distalign.lsvi.runner import make_learner
from distalign.lsvi.sflsvi import SFLSVI

# Two learners computing the same Q by differently ordered float64 sums (sufficient statistics
# vs raw data, N = 1 vs N moments: other shapes, other BLAS kernels) agree to ~1e-14, not bit
# for bit. Their actions still agree exactly when every decision is clear-cut: greedy_random_ties
# calls gaps below 1e-10 ties, so a gap of at least CLEAR (or an exact tie) cannot change side
# under rounding. The tests check that margin instead of relying on bit-equal Q.
CLEAR = 1e-6
Q_ATOL = 1e-9  # float64 reassociation over <= 150 episodes of returns <= H: ~1e-14 seen


def _smallest_gap(Q):
    """The smallest nonzero gap max_a Q - Q(a) over all decisions (inf if none)."""
    gaps = Q.max(-1, keepdims=True) - Q
    gaps = gaps[gaps > 0]
    return float(gaps.min()) if gaps.size else math.inf


def _run_recording_q(monkeypatch, mdp, cfg, episodes, seed):
    """run_learner, also returning every Q table the learner took a greedy decision on."""
    seen = []

    def recording(Q, u, atol=1e-10):
        seen.append(Q.copy())
        return linear.greedy_random_ties(Q, u, atol)

    for module in (sflsvi, lsvi_ucb):
        monkeypatch.setattr(module, "greedy_random_ties", recording)
    return run_learner(mdp, cfg, episodes, seed=seed), np.array(seen)


def _collect(mdp, episodes, seed=0):
    rng = np.random.default_rng(seed)
    pi = rng.integers(0, mdp.A, size=(mdp.H, mdp.S))
    sampler = mdp.sampler()
    return [sampler.episode(pi, rng) for _ in range(episodes)]


def _brute_force(mdp, phi, data, cfg, u):
    """Alg. 3 lines 3-12 read literally: rebuild D_h^k from the raw transitions with the
    current targets psi_n((B_r)# eta_{h+1}(s')) and re-solve every ridge regression."""
    H, S, A, N = mdp.H, mdp.S, mdp.A, cfg.n_moments
    Phi = phi.reshape(S * A, -1)
    psi_next = np.zeros((S, N))  # psi_{1:N}(eta_{H+1}) = 0
    out = np.zeros((H, S, N))
    pis = np.zeros((H, S), dtype=int)
    for h in reversed(range(H)):
        X = np.array([Phi[st[h] * A + ac[h]] for st, ac, _ in data])
        Y = np.zeros((len(data), N))
        for i, (st, _, rw) in enumerate(data):
            r, m = rw[h], psi_next[st[h + 1]]
            mom = [1.0] + [m[j - 1] * H ** (j - 1) for j in range(1, N + 1)]  # E[Z'^j]
            for n in range(1, N + 1):
                Y[i, n - 1] = sum(math.comb(n, j) * r ** (n - j) * mom[j]
                                  for j in range(n + 1)) / H ** (n - 1)
        Lam = X.T @ X + cfg.lam * np.eye(X.shape[1])
        F = Phi @ np.linalg.solve(Lam, X.T @ Y)
        width = np.sqrt(np.einsum("nd,de,ne->n", Phi, np.linalg.inv(Lam), Phi))
        Q = np.minimum(F[:, 0] + cfg.bonus * width, H).reshape(S, A)
        is_max = Q >= Q.max(-1, keepdims=True) - 1e-10
        pick = np.minimum((u[h] * is_max.sum(-1)).astype(int), is_max.sum(-1) - 1)
        pis[h] = [np.flatnonzero(is_max[s])[pick[s]] for s in range(S)]
        idx = np.arange(S) * A + pis[h]
        psi_next = np.column_stack([Q[np.arange(S), pis[h]], np.minimum(F[idx, 1:], H)])
        out[h] = psi_next
    return pis, out


@pytest.mark.parametrize("features", ["onehot", "own"])
def test_sufficient_statistics_equal_a_full_resolve(features):
    mdp = random_linear_mdp(S=5, A=2, H=4, d=3, rng=np.random.default_rng(4))
    phi = one_hot_features(5, 2) if features == "onehot" else mdp.features
    cfg = LSVIConfig(n_moments=3, bonus=0.7, lam=0.5, project=False)
    data = _collect(mdp, 40)
    agent = SFLSVI(mdp.H, mdp.S, mdp.A, phi, cfg)
    for ep in data:
        agent.observe(*ep)
    u = np.random.default_rng(9).random((mdp.H, mdp.S))
    pi = agent._backward(u=u, bonus=True)
    pi_ref, psi_ref = _brute_force(mdp, phi, data, cfg, u)
    assert _smallest_gap(agent.last["Q"]) > CLEAR  # so the argmaxes are equal (see CLEAR)
    assert np.array_equal(pi, pi_ref)
    assert np.allclose(agent.last["psi_v"][:-1], psi_ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("make", [lambda: river_swim(S=5, H=8),
                                  lambda: random_linear_mdp(8, 3, 5, 4, np.random.default_rng(1))])
def test_sf_lsvi_with_one_moment_takes_lsvi_ucbs_actions(make, monkeypatch):
    mdp = make()
    a, qa = _run_recording_q(monkeypatch, mdp, LSVIConfig(algo="sf-lsvi", n_moments=1,
                                                          bonus=2.0), 150, 3)
    b, qb = _run_recording_q(monkeypatch, mdp, LSVIConfig(algo="lsvi-ucb", bonus=2.0), 150, 3)
    assert _smallest_gap(qa) > CLEAR  # every decision clear-cut, so rounding cannot flip one
    assert np.array_equal(a["actions"], b["actions"])
    np.testing.assert_allclose(qa, qb, rtol=0, atol=Q_ATOL)
    assert np.allclose(a["regret"], b["regret"])


@pytest.mark.parametrize("cross", [True, False])
def test_higher_moments_never_steer(cross, monkeypatch):
    mdp = random_mdp(S=4, A=3, H=5, rng=np.random.default_rng(2))
    runs = [_run_recording_q(monkeypatch, mdp, LSVIConfig(n_moments=n, bonus=1.0,
                                                          cross_term_bonus=cross), 120, 5)
            for n in (1, 2, 4)]
    (first, q_first) = runs[0]
    assert _smallest_gap(q_first) > CLEAR  # every decision clear-cut (see CLEAR)
    for r, q in runs[1:]:
        assert np.array_equal(r["actions"], first["actions"])
        np.testing.assert_allclose(q, q_first, rtol=0, atol=Q_ATOL)
    assert runs[2][0]["moment_vectors_checked"] > 0


def test_moment_estimates_converge_to_the_policys_exact_moments():
    """The regression of the normalized moments is unbiased (Lemma 4.5.3's martingale): with
    enough data its estimate for a fixed policy approaches the exact moments."""
    mdp = random_mdp(S=3, A=2, H=4, rng=np.random.default_rng(7), reward_atoms=3)
    cfg = LSVIConfig(n_moments=4, lam=1e-3)
    agent = make_learner(mdp, cfg, 0)
    rng = np.random.default_rng(0)
    pi = rng.integers(0, 2, size=(mdp.H, mdp.S))
    behaviour = np.full((mdp.H, mdp.S, mdp.A), 0.5)  # covers every (s, a)
    sampler = mdp.sampler()
    _, Vm = return_moments(mdp, pi, 4)
    exact = Vm[0, 0, 1:] / mdp.H ** np.arange(4)
    errors = []
    for k in range(1, 4001):
        agent.observe(*sampler.episode(behaviour, rng))
        if k in (100, 4000):
            errors.append(np.abs(agent.policy_moments(pi)[0] - exact).max())
    assert errors[1] < 0.02 < errors[0] * 1.5 or errors[1] < errors[0] / 3
    assert errors[1] < 0.02


def test_tuned_baselines_beat_random_on_a_small_mdp():
    mdp = random_mdp(S=4, A=3, H=5, rng=np.random.default_rng(3))
    K = 400
    reg = {algo: run_learner(mdp, LSVIConfig(algo=algo, bonus=b), K, seed=0)["regret"].sum()
           for algo, b in [("random", 1), ("sf-lsvi", 3.0), ("ucbvi-hoeffding", 0.003),
                           ("ucbvi-bernstein", 0.01), ("lsvi-egreedy", 1)]}
    for algo in ("sf-lsvi", "ucbvi-hoeffding", "ucbvi-bernstein"):
        assert reg[algo] < 0.5 * reg["random"], (algo, reg)
    assert reg["lsvi-egreedy"] < 0.8 * reg["random"], reg
    v_star = optimal_values(mdp)[1][0, 0]
    assert reg["random"] <= K * v_star


def test_pooled_reading_differs_on_step_dependent_dynamics():
    mdp = random_mdp(S=4, A=2, H=5, rng=np.random.default_rng(5))
    a = run_learner(mdp, LSVIConfig(bonus=0.5), 200, seed=1)
    b = run_learner(mdp, LSVIConfig(bonus=0.5, pooled=True), 200, seed=1)
    assert not np.array_equal(a["actions"], b["actions"])


@pytest.mark.parametrize("kw, match", [
    (dict(n_moments=0), "n_moments"), (dict(lam=0.0), "lam"), (dict(lam=-1.0), "lam"),
    (dict(bonus=-1.0), "bonus"), (dict(algo="dqn"), "unknown algorithm"),
    (dict(epsilon=1.5), "epsilon"), (dict(delta=0.0), "delta"), (dict(features="rbf"), "features"),
])
def test_bad_config_is_refused(kw, match):
    with pytest.raises(UserError, match=match):
        LSVIConfig(**kw)


@pytest.mark.parametrize("projection", ["sequential", "nearest"])
def test_projection_keeps_every_carried_moment_vector_feasible(projection):
    """Clipping alone leaves (psi_1, ..., psi_N) infeasible (an optimistic psi_1 = V^k with
    regression higher moments is often a negative variance); with projection every vector
    the learner carries is the moment vector of a law on [0, H], and psi_1 is untouched."""
    from distalign.sketches.moment_space import is_feasible

    mdp = random_mdp(S=4, A=2, H=5, rng=np.random.default_rng(8))
    runs = {}
    for project in (False, True):
        cfg = LSVIConfig(n_moments=4, bonus=1.0, project=project, projection=projection)
        agent = make_learner(mdp, cfg, 0)
        rng, sampler = np.random.default_rng(0), mdp.sampler()
        for _ in range(60):
            agent.observe(*sampler.episode(agent.plan(rng), rng))
        agent.plan(np.random.default_rng(1))
        runs[project] = agent
    raw = runs[False].last["psi_v"][:-1]
    fixed = runs[True].last["psi_v"][:-1]
    assert not is_feasible(raw, mdp.H).all()
    assert is_feasible(fixed, mdp.H, tol=1e-8).all()
    # ... and of a law on the support of the return still to come, [0, H - h] (0-based h),
    # or [0, psi_1] where the optimistic psi_1 exceeds it
    n = np.arange(1, 5)
    for h in range(mdp.H):
        b = np.maximum(mdp.H - h, fixed[h, :, 0])[:, None]
        unit = fixed[h] * float(mdp.H) ** (n - 1) / b ** n
        assert is_feasible(unit, 1.0, tol=1e-8, normalized=False).all(), h
    assert not all(is_feasible(raw[h] * float(mdp.H) ** (n - 1) / (mdp.H - h) ** n, 1.0,
                               normalized=False).all() for h in range(mdp.H))
    # exact: both runs compute psi_1 by the same ops on the same shapes, and the higher
    # moments (the only values that differ) enter it with coefficient 0
    assert np.array_equal(raw[..., 0], fixed[..., 0])
    assert 0 < runs[True].n_projected <= runs[True].n_checked


@pytest.mark.parametrize("algo", ["ucbvi-hoeffding", "ucbvi-bernstein"])
def test_ucbvi_q_values_never_increase(algo):
    """Azar et al. 2017, Alg. 2 (UCB-Q-values): Q_{k,h} = min(Q_{k-1,h}, H, r + PV + b), so the
    optimistic values are non-increasing in k and start at H."""
    mdp = random_mdp(S=4, A=2, H=4, rng=np.random.default_rng(6))
    agent = make_learner(mdp, LSVIConfig(algo=algo, bonus=0.01), 100)
    assert np.all(agent.Q_prev == mdp.H)
    rng, sampler, prev = np.random.default_rng(0), mdp.sampler(), agent.Q_prev.copy()
    shrank = False
    for _ in range(100):
        agent.observe(*sampler.episode(agent.plan(rng), rng))
        assert np.all(agent.Q_prev <= prev)
        shrank |= bool(np.any(agent.Q_prev < prev))
        prev = agent.Q_prev.copy()
    assert shrank
