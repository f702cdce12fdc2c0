"""LSVI-UCB (Jin et al. 2020, Alg. 1) and epsilon-greedy LSVI, written the textbook way.

Unlike :mod:`distalign.lsvi.sflsvi` this keeps the raw transitions and recomputes every target
r + V_{h+1}(s') each episode (O(k d) per step, on top of the O(d^2) Sherman-Morrison update).
It is deliberately a separate code path: SF-LSVI with N = 1 must take exactly its actions
(tests), which checks SF-LSVI's sufficient-statistics shortcut against the plain algorithm.

Jin et al. assume the reward function r_h known and regress only V_{h+1}(s'); here the target
is the sampled r + V_{h+1}(s'), as in SF-LSVI, whose higher-moment targets need the sampled
reward anyway. With deterministic rewards the two coincide; with random rewards the
regression also averages the reward noise, a lower-order term of the same kind as the
transition noise it already averages.
"""

from __future__ import annotations

import numpy as np

from distalign.lsvi.config import LSVIConfig
from distalign.lsvi.linear import greedy_random_ties, phi_norms, sherman_morrison


class LSVIUCB:
    """Q_h = min(w_h^T phi + c ||phi||_{Lambda_h^-1}, H), w_h = Lambda_h^-1 sum phi (r + V_h+1)."""

    def __init__(self, H: int, S: int, A: int, features: np.ndarray, cfg: LSVIConfig,
                 capacity: int = 1024):
        self.H, self.S, self.A, self.cfg = H, S, A, cfg
        self.Phi = np.ascontiguousarray(features.reshape(S * A, -1), dtype=np.float64)
        d = self.Phi.shape[1]
        self.bonus = 0.0 if cfg.algo == "lsvi-egreedy" else cfg.bonus
        self.Lam = np.repeat(cfg.lam * np.eye(d)[None], H, 0)
        self.Linv = np.repeat(np.eye(d)[None] / cfg.lam, H, 0)
        self.X = np.zeros((H, capacity, d))
        self.R = np.zeros((H, capacity))
        self.S2 = np.zeros((H, capacity), dtype=np.int64)
        self.k = 0

    def plan(self, rng: np.random.Generator) -> np.ndarray:
        H, S, A, k = self.H, self.S, self.A, self.k
        u = rng.random((H, S))
        pi = np.empty((H, S), dtype=np.int64)
        v_next = np.zeros(S)
        for h in reversed(range(H)):
            y = self.R[h, :k] + v_next[self.S2[h, :k]]
            w = self.Linv[h] @ (self.X[h, :k].T @ y)
            q = self.Phi @ w
            if self.bonus > 0:
                q = q + self.bonus * phi_norms(self.Phi, self.Linv[h])
            Q = np.minimum(q, H).reshape(S, A)
            pi[h] = greedy_random_ties(Q, u[h])
            v_next = Q[np.arange(S), pi[h]]
        if self.cfg.algo == "lsvi-egreedy":
            probs = np.full((H, S, A), self.cfg.epsilon / A)
            probs[np.arange(H)[:, None], np.arange(S)[None, :], pi] += 1.0 - self.cfg.epsilon
            return probs
        return pi

    def observe(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        if self.k == self.X.shape[1]:
            grow = self.X.shape[1]
            self.X = np.concatenate([self.X, np.zeros_like(self.X[:, :grow])], 1)
            self.R = np.concatenate([self.R, np.zeros_like(self.R[:, :grow])], 1)
            self.S2 = np.concatenate([self.S2, np.zeros_like(self.S2[:, :grow])], 1)
        for h in range(self.H):
            x = self.Phi[states[h] * self.A + actions[h]]
            self.X[h, self.k] = x
            self.R[h, self.k] = rewards[h]
            self.S2[h, self.k] = states[h + 1]
            self.Lam[h] += np.outer(x, x)
            sherman_morrison(self.Linv[h], x)
        self.k += 1
        if self.k % self.cfg.refresh == 0:
            self.Linv = np.linalg.inv(self.Lam)

    def stats(self) -> dict:
        return {}
