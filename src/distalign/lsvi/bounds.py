"""Thm 4.5.5's regret bound and Lemma B.4.4's bonus sum, computed, with what refutes them.

Lemma B.4.4 claims sum_{k,h} b_h^k(s_h^k, a_h^k) <= H dim_E(F^N, 1/T) for any bonuses at least
the width of the confidence region, whatever beta. Its proof sorts the bonuses e_1 >= ... >=
e_T and applies Lemma B.4.3 at the threshold sqrt(M) e_t for an arbitrary M > 0, inferring
t <= (4 beta / (M e_t^2) + 1) dim_E. Lemma B.4.3 bounds the number of bonuses *above* the
threshold; at the threshold e_t at least t of them are >= e_t, which is what the inference
needs, but above sqrt(M) e_t with M > 1 there are at most t - 1, so nothing follows, and letting
M -> infinity then removes beta from the bound. The correct use of Lemma B.4.3 (M = 1; Wang et
al. 2020, Lemma 10) gives :func:`bonus_sum_bound`, with a sqrt(dim_E beta T) term.

This module supplies the pieces the counterexamples of docs/algorithms/chapter4-errata.md
are made of: the widths SF-LSVI itself computes on a one-state MDP (:func:`one_state_bonuses`),
the eluder dimension of a finite linear class (:func:`linear_eluder_dimension`), the proof's
step (:func:`proof_step`), the theorem's bound (:func:`thm_4_5_5_bound`) turned into a bound
on the expected regret (:func:`expected_regret_bound`), and the minimax lower bound of the
A-armed bandit (:func:`bandit_lower_bound`), a special case of the theorem's setting.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize_scalar

from distalign.envs.finite import EpisodicMDP
from distalign.errors import require
from distalign.lsvi.config import LSVIConfig
from distalign.lsvi.linear import ellipsoid_width
from distalign.lsvi.runner import make_learner


def one_state_mdp(reward: float = 0.5) -> EpisodicMDP:
    """One state, one action, H = 1, a deterministic reward: the smallest instance of §4.2."""
    return EpisodicMDP(P=np.ones((1, 1, 1, 1)), reward_values=np.full((1, 1, 1, 1), reward),
                       reward_probs=np.ones((1, 1, 1, 1)), init=np.ones(1), name="one-state")


def one_state_bonuses(K: int, beta: float = 1.0, lam: float = 1.0) -> np.ndarray:
    """The bonus b^k = w^(1)((F^N)^k, s, a) SF-LSVI adds at the visited pair in episodes
    k = 1..K on :func:`one_state_mdp` (Alg. 3 line 7, Lemma 4.5.4's region with radius beta):
    2 sqrt(beta / (lam + k - 1)), read off the learner's own Gram matrix before each episode
    (the bonus depends on nothing else, so the episodes are fed to ``observe`` without
    planning). It is the width itself, so Lemma B.4.4's hypothesis b >= w^(1) holds with
    equality."""
    require(K >= 1 and beta > 0 and lam > 0, "K >= 1, beta > 0 and lam > 0 are needed")
    mdp = one_state_mdp()
    cfg = LSVIConfig(algo="sf-lsvi", n_moments=1, bonus=2.0 * math.sqrt(beta), lam=lam)
    learner = make_learner(mdp, cfg, K)
    states, actions = np.zeros(2, dtype=np.int64), np.zeros(1, dtype=np.int64)
    rewards = mdp.reward_values[:, 0, 0, 0]
    out = np.empty(K)
    for k in range(K):
        out[k] = ellipsoid_width(learner.Phi, learner.Linv[0], beta)[0]
        learner.observe(states, actions, rewards)
    return out


def linear_eluder_dimension(X: np.ndarray, max_len: int = 12) -> int:
    """dim_E of F = {x -> w^T x : w in R^d} over the finite set of rows of X (Def. 4.5.1).

    x is eps-dependent on Z iff every w with sum_{z in Z} (w^T z)^2 <= eps^2 has |w^T x| <= eps,
    i.e. iff x lies in the span of Z and x^T G^+ x <= 1, G = sum z z^T; the test does not
    depend on eps, so neither does dim_E. For the product class F^N = F x ... x F the norm
    ||f - g||_Z adds the components, and the components other than the first can agree, so
    dim_E(F^N) = dim_E(F). Depth-first search over sequences (repetitions allowed) of length
    at most ``max_len``: for small sets only."""
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    d = X.shape[1]

    def independent(x, G):
        sol, *_ = np.linalg.lstsq(G, x, rcond=None)
        in_span = np.allclose(G @ sol, x, atol=1e-10)
        return (not in_span) or float(x @ sol) > 1.0 + 1e-10

    best = 0

    def search(G, length):
        nonlocal best
        best = max(best, length)
        require(length < max_len, f"no bound found below max_len = {max_len}")
        for x in X:
            if independent(x, G):
                search(G + np.outer(x, x), length + 1)

    search(np.zeros((d, d)), 0)
    return best


def lemma_b43_count_bound(eps: float, beta: float, dim_e: int) -> float:
    """Lemma B.4.3: #{(k, h) : b_h^k > eps} <= (4 beta / eps^2 + 1) dim_E(F^N, eps)."""
    return (4.0 * beta / eps**2 + 1.0) * dim_e


def proof_step(bonuses: np.ndarray, beta: float, dim_e: int, M: float) -> dict:
    """The step of Lemma B.4.4's proof at constant M, for every rank t of the sorted bonuses:
    the number of bonuses above the threshold sqrt(M) e_t (what Lemma B.4.3 bounds), the bound
    itself, and whether the inferred t <= (4 beta / (M e_t^2) + 1) dim_E holds."""
    e = np.sort(np.asarray(bonuses, dtype=np.float64))[::-1]
    t = np.arange(1, e.size + 1)
    thr = math.sqrt(M) * e
    above = e.size - np.searchsorted(e[::-1], thr, side="right")  # #{e_j > thr}
    bound = lemma_b43_count_bound(thr, beta, dim_e)
    return {"t": t, "count_above": above, "b43_bound": bound,
            "b43_holds": bool(np.all(above <= bound + 1e-9)),
            "inference_holds": bool(np.all(t <= bound + 1e-9)),
            "first_failure": int(t[np.argmax(t > bound + 1e-9)]) if np.any(t > bound + 1e-9)
            else None}


def bonus_sum_bound(H: float, T: int, dim_e: float, beta: float) -> float:
    """What Lemma B.4.3 does give for bonuses e_1 >= ... >= e_T in [0, H] (the proof with
    M = 1; Wang et al. 2020, "Reinforcement learning with general value function
    approximation", Lemma 10): sum_t e_t <= 1 + H dim_E + 4 sqrt(dim_E beta T).

    Bonuses <= 1/T add at most 1 and the first dim_E at most H each. For the others, at least
    t bonuses are >= e_t, so Lemma B.4.3 at thresholds just below e_t gives
    t <= (4 beta / e_t^2 + 1) dim_E, i.e. e_t <= sqrt(4 beta dim_E / (t - dim_E)), and
    sum_{t > dim_E} sqrt(4 beta dim_E / (t - dim_E)) <= 4 sqrt(beta dim_E T)."""
    return 1.0 + H * dim_e + 4.0 * math.sqrt(dim_e * beta * T)


def thm_4_5_5_bound(H: int, K: int, dim_e: float, delta: float) -> float:
    """Thm 4.5.5 (App. B.4 form): Reg(K) <= 2 H dim_E(F^N, 1/T) + 4 H sqrt(K H log(2/delta)),
    with probability at least 1 - delta."""
    require(0 < delta < 1, f"delta must lie in (0, 1), got {delta}")
    return 2.0 * H * dim_e + 4.0 * H * math.sqrt(K * H * math.log(2.0 / delta))


def expected_regret_bound(H: int, K: int, dim_e: float) -> tuple[float, float]:
    """The bound on E[Reg(K)] that Thm 4.5.5 implies: Reg(K) <= K H always, so
    E[Reg(K)] <= thm_4_5_5_bound(delta) + delta K H for every delta; returns the minimum over
    delta and the minimising delta."""
    def f(log_delta: float) -> float:
        delta = math.exp(log_delta)
        return thm_4_5_5_bound(H, K, dim_e, delta) + delta * K * H

    res = minimize_scalar(f, bounds=(-80.0, math.log(0.999)), method="bounded",
                          options={"xatol": 1e-10})
    return float(res.fun), float(math.exp(res.x))


def bandit_lower_bound(A: int, K: int) -> float:
    """Minimax lower bound for A >= 2 arms with rewards in [0, 1] over K rounds: every algorithm
    has expected regret >= min(sqrt(A K), K) / 20 on some Bernoulli instance (Auer, Cesa-Bianchi,
    Freund & Schapire 2002, "The nonstochastic multiarmed bandit problem", SIAM J. Comput. 32,
    Thm 5.1). The A-armed bandit is the MDP with S = 1, H = 1, one-hot features: Assumption
    4.3.7 holds (every function of the action is linear in them) and dim_E = A."""
    require(A >= 2 and K >= 1, "A >= 2 arms and K >= 1 rounds are needed")
    return min(math.sqrt(A * K), K) / 20.0
