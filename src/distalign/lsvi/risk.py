"""Moments that steer: optimistic LSVI for the exponential utility of the return.

This goes beyond the dissertation. In SF-LSVI the higher moments never reach the policy (see
docs/algorithms/chapter4-errata.md, error 2). Here a sketch does steer. The objective is the
exponential (entropic) utility U_lam(Z) = (1/lam) log E[exp(lam Z)] of the return, which is
risk-averse for lam < 0 and risk-seeking for lam > 0. Its sketch psi(eta) = E_eta[exp(lam Z)] is
the l = 0 member of Thm 4.3.6's exponential polynomials. It is Bellman closed, with
psi((B_r)# eta) = E[exp(lam r)] psi(eta), and Bellman unbiased, being linear in the law.

On a finite MDP the optimal policy for this utility is Markov and deterministic, and comes
from backward induction on ``W_h(s) = opt_a E[exp(lam r_h)] [P_h W_{h+1}](s, a)``, W_{H+1} = 1,
with opt = max for lam > 0 and min for lam < 0 (:func:`exp_utility_values`). So the learner is
judged against the exact optimum. It regresses the target exp(lam r) W_{h+1}(s'), linear in
W_{h+1}, with the sufficient statistics SF-LSVI uses. Its optimistic W carries a bonus
c (w_hi - w_lo) ||phi||_{Lambda^-1}, where [w_lo, w_hi] is the range of exp(lam Z) over the
returns still to come, and it acts greedily on (1/lam) log W.
"""

from __future__ import annotations

import math

import numpy as np

from distalign.envs.finite import EpisodicMDP
from distalign.errors import require
from distalign.lsvi.linear import greedy_random_ties, phi_norms, sherman_morrison


def _check_lam(lam: float) -> float:
    require(math.isfinite(lam) and lam != 0.0,
            f"the utility's lambda must be finite and nonzero, got {lam}")
    return float(lam)


def exp_reward_moment(mdp: EpisodicMDP, lam: float) -> np.ndarray:
    """E[exp(lam r_h(s, a))] for every (h, s, a), from the finite reward laws."""
    return (mdp.reward_probs * np.exp(lam * mdp.reward_values)).sum(-1)


def exp_utility_values(mdp: EpisodicMDP, lam: float, policy: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """W_h(s, a) = E[exp(lam Z_h(s, a))] and W_h(s), of ``policy`` or (None) of the optimal
    policy for U_lam, by the closed Bellman recursion of the exponential sketch.

    Returns Qw (H, S, A) and W (H + 1, S), with W[H] = 1."""
    lam = _check_lam(lam)
    m = exp_reward_moment(mdp, lam)
    pi = None
    if policy is not None:
        policy = np.asarray(policy)
        pi = np.eye(mdp.A)[policy] if policy.ndim == 2 else policy.astype(np.float64)
        require(pi.shape == (mdp.H, mdp.S, mdp.A), f"policy must be (H, S) actions or (H, S, A) "
                f"probabilities, got shape {policy.shape}")
    Qw = np.empty((mdp.H, mdp.S, mdp.A))
    W = np.ones((mdp.H + 1, mdp.S))
    for h in reversed(range(mdp.H)):
        Qw[h] = m[h] * (mdp.P[h] @ W[h + 1])
        if pi is None:
            W[h] = Qw[h].max(-1) if lam > 0 else Qw[h].min(-1)
        else:
            W[h] = (pi[h] * Qw[h]).sum(-1)
    return Qw, W


def exp_utility(mdp: EpisodicMDP, lam: float, policy: np.ndarray | None = None) -> float:
    """U_lam of the return from s_1 ~ init: (1/lam) log E[exp(lam Z)], exactly."""
    W = exp_utility_values(mdp, lam, policy)[1]
    return float(np.log(mdp.init @ W[0]) / lam)


def optimal_exp_utility_policy(mdp: EpisodicMDP, lam: float) -> np.ndarray:
    """A deterministic policy (H, S) that is optimal for U_lam (first optimiser)."""
    Qw = exp_utility_values(mdp, lam)[0]
    return Qw.argmax(-1) if lam > 0 else Qw.argmin(-1)


def gamble_mdp(H: int = 5, safe: float = 0.5, p_win: float = 0.6) -> EpisodicMDP:
    """One state, two actions per step: a sure reward ``safe`` or a Bernoulli(``p_win``) reward.
    With p_win > safe the gamble is mean-optimal, yet a risk-averse utility prefers the sure
    reward (for lam < 0 small enough)."""
    require(H >= 1 and 0 <= safe <= 1 and 0 <= p_win <= 1, "H >= 1 and safe, p_win in [0, 1]")
    rv = np.zeros((H, 1, 2, 2))
    rp = np.zeros((H, 1, 2, 2))
    rv[:, 0, 0] = (safe, safe)
    rp[:, 0, 0] = (1.0, 0.0)
    rv[:, 0, 1] = (0.0, 1.0)
    rp[:, 0, 1] = (1.0 - p_win, p_win)
    return EpisodicMDP(P=np.ones((H, 1, 2, 1)), reward_values=rv, reward_probs=rp,
                       init=np.ones(1), name="gamble",
                       info={"H": H, "safe": safe, "p_win": p_win})


class ExpUtilityLSVI:
    """Optimistic least-squares value iteration on psi = E[exp(lam Z)]: the policy maximises
    the optimistic U_lam, so this sketch steers (unlike SF-LSVI's higher moments)."""

    def __init__(self, H: int, S: int, A: int, features: np.ndarray, lam: float,
                 bonus: float = 1.0, ridge: float = 1.0):
        require(bonus >= 0 and math.isfinite(bonus), f"bonus must be >= 0, got {bonus}")
        require(ridge > 0 and math.isfinite(ridge), f"ridge must be > 0, got {ridge}")
        self.H, self.S, self.A, self.lam = H, S, A, _check_lam(lam)
        self.bonus = float(bonus)
        self.Phi = np.ascontiguousarray(features.reshape(S * A, -1), dtype=np.float64)
        d = self.Phi.shape[1]
        self.Linv = np.repeat(np.eye(d)[None] / ridge, H, 0)
        self.G = np.zeros((H, S, d))  # sum_tau phi_tau exp(lam r_tau) 1{s'_tau = s'}

    def plan(self, rng: np.random.Generator) -> np.ndarray:
        H, S, A, lam = self.H, self.S, self.A, self.lam
        u = rng.random((H, S))
        rows = np.arange(S)
        pi = np.empty((H, S), dtype=np.int64)
        w_next = np.ones(S)  # E[exp(lam * 0)] after the last step
        sign = 1.0 if lam > 0 else -1.0  # optimism: larger U is larger W iff lam > 0
        for h in reversed(range(H)):
            lo, hi = sorted((1.0, math.exp(lam * (H - h))))  # exp(lam Z), Z in [0, H - h]
            f = self.Phi @ (self.Linv[h] @ (self.G[h].T @ w_next))
            if self.bonus > 0:
                f = f + sign * self.bonus * (hi - lo) * phi_norms(self.Phi, self.Linv[h])
            w = np.clip(f, lo, hi).reshape(S, A)
            pi[h] = greedy_random_ties(np.log(w) / lam, u[h])
            w_next = w[rows, pi[h]]
        return pi

    def observe(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        for h in range(self.H):
            x = self.Phi[states[h] * self.A + actions[h]]
            sherman_morrison(self.Linv[h], x)
            self.G[h, states[h + 1]] += math.exp(self.lam * rewards[h]) * x

    def stats(self) -> dict:
        return {}


def run_utility_regret(mdp: EpisodicMDP, learner, K: int, seed: int, lam: float) -> np.ndarray:
    """Per-episode exact utility regret U*_lam - U_lam(pi^k) of any learner with
    ``plan``/``observe`` (a risk-neutral one included), with the environment and learner
    streams of :func:`distalign.lsvi.runner.run_learner`."""
    require(K >= 1, f"K must be >= 1, got {K}")
    rng_env = np.random.default_rng([seed, 0])
    rng_agent = np.random.default_rng([seed, 1])
    sampler = mdp.sampler()
    best = exp_utility(mdp, lam)
    out = np.empty(K)
    for k in range(K):
        policy = learner.plan(rng_agent)
        out[k] = best - exp_utility(mdp, lam, policy)
        learner.observe(*sampler.episode(policy, rng_env))
    return out
