"""Discounted finite MDPs with exact MaxEnt answers (chapter 5's setting, §5.1).

Soft value iteration, soft policy evaluation, regret, sequential KL and the equivalent reward
of a MaxEnt-optimal policy, on a :class:`DiscountedMDP`, plus two generators
(:func:`random_discounted_mdp`, :func:`gridworld`). Re-exported by
:mod:`distalign.envs.finite`; see docs/environments.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from distalign.errors import require

_ATOL = 1e-8  # the tolerance of distalign.envs.finite's probability checks


@dataclass(frozen=True, eq=False)
class DiscountedMDP:
    """A discounted finite MDP (S, A, P, r, gamma) for the MaxEnt framework of §5.1.

    ``P[s, a, s']`` is stationary, ``reward[s, a]`` is a deterministic reward of any sign (the
    chapter's r in [r_min, r_max]) and ``init`` the start distribution."""

    P: np.ndarray  # (S, A, S)
    reward: np.ndarray  # (S, A)
    gamma: float
    init: np.ndarray  # (S,)
    name: str = "discounted"
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("P", "reward", "init"):
            arr = np.asarray(getattr(self, key), dtype=np.float64)
            require(np.all(np.isfinite(arr)), f"MDP array {key} contains NaN or inf")
            object.__setattr__(self, key, arr)
        P = self.P
        require(P.ndim == 3 and P.shape[0] == P.shape[2],
                f"P must have shape (S, A, S), got {P.shape}")
        S, A, _ = P.shape
        require(self.reward.shape == (S, A),
                f"reward must have shape (S={S}, A={A}), got {self.reward.shape}")
        require(self.init.shape == (S,), f"init must have shape ({S},), got {self.init.shape}")
        require(np.all(P >= -_ATOL) and np.allclose(P.sum(-1), 1.0, atol=1e-6),
                "every P[s, a, :] must be a probability vector")
        require(np.all(self.init >= -_ATOL) and abs(self.init.sum() - 1.0) < 1e-6,
                "init must be a probability vector")
        require(0.0 <= self.gamma < 1.0, f"gamma must be in [0, 1), got {self.gamma}")

    @property
    def S(self) -> int:
        return self.P.shape[0]

    @property
    def A(self) -> int:
        return self.P.shape[1]

    def with_reward(self, reward: np.ndarray) -> DiscountedMDP:
        return DiscountedMDP(self.P, reward, self.gamma, self.init, self.name, self.info)


def _check_alpha(alpha: float) -> None:
    require(np.isfinite(alpha) and alpha > 0, f"temperature alpha must be > 0, got {alpha}")


def _check_policy(mdp: DiscountedMDP, pi: np.ndarray, name: str = "policy") -> np.ndarray:
    pi = np.asarray(pi, dtype=np.float64)
    require(pi.shape == (mdp.S, mdp.A),
            f"{name} must have shape (S, A)=({mdp.S}, {mdp.A}), got {pi.shape}")
    require(np.all(pi >= -_ATOL) and np.allclose(pi.sum(-1), 1.0, atol=1e-6),
            f"{name}'s rows must be probability vectors")
    return np.clip(pi, 0.0, 1.0)


def _xlogy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x log y with 0 log 0 = 0 (the entropy convention)."""
    out = np.zeros_like(x)
    pos = x > 0
    out[pos] = x[pos] * np.log(y[pos])
    return out


def soft_value_iteration(mdp: DiscountedMDP, alpha: float, tol: float = 1e-12,
                         max_iter: int = 100_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The alpha-optimal (MaxEnt) solution of §5.1: Q*(s, a) = r + gamma E V*(s'),
    V*(s) = alpha log sum_a exp(Q*(s, a) / alpha), pi*(a|s) = exp((Q* - V*) / alpha)
    (Ziebart's relation, §5.1). Soft Bellman backups are a gamma-contraction; iterate until
    the sup-norm step is below tol (1 - gamma), which bounds the error by tol.

    Returns (Q* (S, A), V* (S,), pi* (S, A)).

    The log-sum-exp is numpy's ``logaddexp.reduce`` (stable, pairwise): scipy's
    ``logsumexp`` costs ~40x more per call on these small (S, A) arrays, and the studies
    call this backup hundreds of thousands of times."""
    _check_alpha(alpha)
    V = np.zeros(mdp.S)
    for _ in range(max_iter):
        Q = mdp.reward + mdp.gamma * mdp.P @ V
        V_new = alpha * np.logaddexp.reduce(Q / alpha, axis=-1)
        done = np.max(np.abs(V_new - V)) <= tol * (1 - mdp.gamma)
        V = V_new
        if done:
            break
    Q = mdp.reward + mdp.gamma * mdp.P @ V
    pi = np.exp((Q - V[:, None]) / alpha)
    return Q, V, pi / pi.sum(-1, keepdims=True)


def soft_policy_evaluation(mdp: DiscountedMDP, policy: np.ndarray, alpha: float,
                           reward: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Soft Q^pi, V^pi of §5.1 exactly, by one linear solve:
    V^pi = (I - gamma P_pi)^-1 (r_pi + alpha H^pi), Q^pi = r + gamma P V^pi, with
    V^pi(s) = E_pi[Q^pi(s, a) - alpha log pi(a|s)]. ``alpha = 0`` gives the ordinary values
    (used for the study's return metric). ``reward`` overrides the MDP's reward."""
    require(np.isfinite(alpha) and alpha >= 0, f"alpha must be >= 0, got {alpha}")
    pi = _check_policy(mdp, policy)
    r = mdp.reward if reward is None else np.asarray(reward, dtype=np.float64)
    require(r.shape == (mdp.S, mdp.A), f"reward must have shape (S, A), got {r.shape}")
    r_pi = (pi * r).sum(-1) - alpha * _xlogy(pi, pi).sum(-1)
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    V = np.linalg.solve(np.eye(mdp.S) - mdp.gamma * P_pi, r_pi)
    return r + mdp.gamma * mdp.P @ V, V


def policy_return(mdp: DiscountedMDP, policy: np.ndarray) -> float:
    """E_{s_0 ~ init} sum_t gamma^t r(s_t, a_t): the study's (entropy-free) return."""
    return float(mdp.init @ soft_policy_evaluation(mdp, policy, 0.0)[1])


def regret(mdp: DiscountedMDP, policy: np.ndarray, alpha: float,
           reward: np.ndarray | None = None) -> np.ndarray:
    """Reg^pi_{pi*}(s, a) = V^{pi*}(s) - Q^pi(s, a) (Eq. 5.2), both soft, pi* alpha-optimal for
    the reward (the MDP's unless ``reward`` is given). Returns (S, A)."""
    m = mdp if reward is None else mdp.with_reward(reward)
    _, V_star, _ = soft_value_iteration(m, alpha)
    Q_pi, _ = soft_policy_evaluation(m, policy, alpha)
    return V_star[:, None] - Q_pi


def policy_kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """KL(p(.|s) || q(.|s)) per state, (S,); inf where p puts mass where q does not."""
    out = np.zeros(p.shape[0])
    for s in range(p.shape[0]):
        m = p[s] > 0
        out[s] = np.inf if np.any(q[s][m] <= 0) else float(p[s][m] @ np.log(p[s][m] / q[s][m]))
    return out


def sequential_kl(mdp: DiscountedMDP, pi: np.ndarray, pi_ref: np.ndarray) -> np.ndarray:
    """The sequential forward KL of Thm 5.2.4,
    D-bar(pi || pi_ref; s, a) = E_{tau ~ P^pi_{s,a}} [sum_{l>0} gamma^l KL(pi || pi_ref)(s_l)],
    by its linear system: with d(s) = KL(s) + gamma E_{a~pi, s'} d(s'), i.e.
    d = (I - gamma P_pi)^-1 KL, D-bar(s, a) = gamma sum_s' P(s'|s, a) d(s'). Returns (S, A)."""
    pi = _check_policy(mdp, pi)
    pi_ref = _check_policy(mdp, pi_ref, "reference policy")
    kl = policy_kl(pi, pi_ref)
    require(bool(np.all(np.isfinite(kl))),
            "the sequential KL is infinite: pi puts mass where the reference has none")
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    d = np.linalg.solve(np.eye(mdp.S) - mdp.gamma * P_pi, kl)
    return mdp.gamma * mdp.P @ d


def equivalent_reward(mdp: DiscountedMDP, pi_star: np.ndarray, alpha: float,
                      beta: np.ndarray) -> np.ndarray:
    """r(s, a) = alpha log pi*(a|s) + beta(s) - gamma E_P[beta(s')]: Lemma 5.2.2's member of the
    (alpha, pi*)-equivalence class for the potential beta (S,). (The proof in App. C.1 writes
    alpha (log pi* + beta - gamma E beta); the lemma's statement, used here, scales only the
    log-likelihood, and the two are the same class with beta rescaled.)"""
    _check_alpha(alpha)
    pi_star = _check_policy(mdp, pi_star, "pi*")
    require(bool(np.all(pi_star > 0)), "an alpha-optimal policy has full support")
    beta = np.asarray(beta, dtype=np.float64)
    require(beta.shape == (mdp.S,), f"beta must have shape ({mdp.S},), got {beta.shape}")
    return alpha * np.log(pi_star) + beta[:, None] - mdp.gamma * mdp.P @ beta


def random_discounted_mdp(S: int, A: int, gamma: float, rng: np.random.Generator,
                          concentration: float = 0.5, reward_scale: float = 1.0
                          ) -> DiscountedMDP:
    """Random kernel P(.|s, a) ~ Dirichlet(concentration) and rewards U[0, reward_scale];
    start state 0."""
    require(S >= 1 and A >= 1, f"S and A must be >= 1, got {(S, A)}")
    require(concentration > 0 and reward_scale > 0,
            "concentration and reward_scale must be > 0")
    P = rng.dirichlet(np.full(S, concentration), size=(S, A))
    r = reward_scale * rng.random((S, A))
    return DiscountedMDP(P, r, gamma, np.eye(S)[0], name="random",
                         info=dict(S=S, A=A, gamma=gamma, concentration=concentration,
                                   reward_scale=reward_scale))


GRID_MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]])  # up, down, left, right


def gridworld(n: int = 5, gamma: float = 0.9, slip: float = 0.2, goal_reward: float = 1.0,
              trap_reward: float = -1.0, n_traps: int = 2,
              rng: np.random.Generator | None = None) -> DiscountedMDP:
    """An n x n grid with stochastic moves: the chosen direction w.p. 1 - slip, each other
    direction w.p. slip / 3; walls keep the agent in place. Start in the top-left corner;
    the bottom-right goal pays ``goal_reward`` per step spent acting in it (it is absorbing),
    and ``n_traps`` random cells pay ``trap_reward`` when acted in (not absorbing), so cheap
    behaviour policies differ in a way a preference can see."""
    require(n >= 2, f"gridworld needs n >= 2, got {n}")
    require(0.0 <= slip <= 1.0, f"slip must be in [0, 1], got {slip}")
    require(0 <= n_traps <= n * n - 2, f"n_traps must be in [0, {n * n - 2}], got {n_traps}")
    rng = np.random.default_rng(0) if rng is None else rng
    S, goal = n * n, n * n - 1
    P = np.zeros((S, 4, S))
    for s in range(S):
        if s == goal:
            P[s, :, s] = 1.0
            continue
        y, x = divmod(s, n)
        for a in range(4):
            for b in range(4):
                p = 1.0 - slip if a == b else slip / 3
                ny, nx = y + GRID_MOVES[b, 0], x + GRID_MOVES[b, 1]
                s2 = ny * n + nx if (0 <= ny < n and 0 <= nx < n) else s
                P[s, a, s2] += p
    r = np.zeros((S, 4))
    r[goal] = goal_reward
    traps = rng.choice(np.arange(1, S - 1), size=n_traps, replace=False) if n_traps else []
    for t in traps:
        r[t] = trap_reward
    return DiscountedMDP(P, r, gamma, np.eye(S)[0], name="gridworld",
                         info=dict(n=n, gamma=gamma, slip=slip, goal_reward=goal_reward,
                                   trap_reward=trap_reward, traps=[int(t) for t in traps]))
