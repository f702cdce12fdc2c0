"""UCBVI (Azar, Osband & Munos 2017) for step-dependent tabular MDPs, with the two bonuses.

Model-based optimistic value iteration on the empirical model of each step h (their Alg. 1
with Alg. 2, UCB-Q-values):
Q_{k,h}(s, a) = min(Q_{k-1,h}(s, a), H, r^_h(s, a) + P^_h V_{k,h+1}(s, a) + b_h(s, a)),
Q_{k,h} = H where (h, s, a) was never tried, Q_{0,h} = H. The min with the previous episode's
Q makes the optimistic values non-increasing in k, as in the paper (Azar, Osband & Munos 2017,
"Minimax Regret Bounds for Reinforcement Learning", ICML, PMLR 70, Alg. 2). Counts are per
step because our kernels are step-dependent (the paper's model is stationary; per-step counts,
i.e. the state (s, h), are the standard episodic adaptation). Rewards are estimated from their
samples (the paper assumes R known); their estimation error is of lower order.

Bonuses, L = ln(5 S A T / delta), T = K H, n = N_h(s, a), both multiplied by ``bonus``:
* Hoeffding (UCBVI-CH): b = 7 H L sqrt(1 / n);
* Bernstein-Freedman (UCBVI-BF, their Alg. 4):
  b = sqrt(8 L Var_{P^}(V_{h+1}) / n) + 14 H L / (3 n)
      + sqrt(8 sum_y P^(y) min(10^4 H^3 S^2 A L^2 / N'_{h+1}(y), H^2) / n),
  with N'_{h+1}(y) the visits to y at step h + 1; the last term vanishes at the last step,
  where V_{h+1} = 0 is known exactly.
"""

from __future__ import annotations

import math

import numpy as np

from distalign.lsvi.config import LSVIConfig
from distalign.lsvi.linear import greedy_random_ties


class UCBVI:
    def __init__(self, H: int, S: int, A: int, K: int, cfg: LSVIConfig):
        self.H, self.S, self.A, self.cfg = H, S, A, cfg
        self.bernstein = cfg.algo == "ucbvi-bernstein"
        self.L = math.log(5 * S * A * max(K * H, 1) / cfg.delta)
        self.n_sas = np.zeros((H, S, A, S))
        self.r_sum = np.zeros((H, S, A))
        self.Q_prev = np.full((H, S, A), float(H))  # Q_{k-1,h}; Q_{0,h} = H

    def plan(self, rng: np.random.Generator) -> np.ndarray:
        H, S, A, L, c = self.H, self.S, self.A, self.L, self.cfg.bonus
        u = rng.random((H, S))
        pi = np.empty((H, S), dtype=np.int64)
        v_next = np.zeros(S)
        n_state_next = None  # N'_{h+1}(y)
        for h in reversed(range(H)):
            n = self.n_sas[h].sum(-1)
            seen = n > 0
            nn = np.maximum(n, 1.0)
            P = self.n_sas[h] / nn[..., None]
            ev = P @ v_next
            if self.bernstein:
                var = np.maximum(P @ v_next**2 - ev**2, 0.0)
                b = np.sqrt(8 * L * var / nn) + 14 * H * L / (3 * nn)
                if h < H - 1:
                    big = 1e4 * H**3 * S**2 * A * L**2
                    corr = np.full(S, float(H**2))
                    visited = n_state_next > 0
                    corr[visited] = np.minimum(big / n_state_next[visited], H**2)
                    b = b + np.sqrt(8 * (P @ corr) / nn)
            else:
                b = 7 * H * L * np.sqrt(1.0 / nn)
            Q = np.where(seen, np.minimum(self.r_sum[h] / nn + ev + c * b, H), float(H))
            Q = self.Q_prev[h] = np.minimum(Q, self.Q_prev[h])  # Alg. 2: min with Q_{k-1,h}
            pi[h] = greedy_random_ties(Q, u[h])
            v_next = Q[np.arange(S), pi[h]]
            n_state_next = n.sum(-1)  # visits to each state at step h, for step h - 1
        return pi

    def observe(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        for h in range(self.H):
            self.n_sas[h, states[h], actions[h], states[h + 1]] += 1
            self.r_sum[h, states[h], actions[h]] += rewards[h]

    def stats(self) -> dict:
        return {}


class UniformRandom:
    def __init__(self, H: int, S: int, A: int):
        self.policy = np.full((H, S, A), 1.0 / A)

    def plan(self, rng: np.random.Generator) -> np.ndarray:
        return self.policy

    def observe(self, states, actions, rewards) -> None:
        pass

    def stats(self) -> dict:
        return {}
