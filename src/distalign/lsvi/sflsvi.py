"""SF-LSVI (Alg. 3 / Alg. 5) with a linear function class, by sufficient statistics.

Per step h the learner keeps one inverse Gram matrix Lambda_h^-1 (Sherman-Morrison updates) and
the statistics G_h[p, s', :] = sum_tau phi(s_h^tau, a_h^tau) (r_h^tau)^p 1{s_{h+1}^tau = s'},
p = 0..N. Because the normalized-moment target of Sec. 4.4 is linear in the next state's
moments,

    psi_n((B_r)# eta(s')) = [sum_{j=0}^n C(n, j) r^(n-j) m_j(s')] / H^(n-1),
    m_j = E[Z^j] = H^(j-1) psi_j (j >= 1), m_0 = 1,

the right-hand side of all N ridge regressions, sum_tau phi_tau psi_n(target_tau), is
sum_j C(n, j) G_h[n-j]^T m_j / H^(n-1): the cost of an episode does not grow with the number of
past episodes, and the result equals re-solving the regression on all raw data with the current
targets (what Alg. 3 line 5-6 says; the tests check the equality). This needs a finite state
space, which every MDP of this package has.

Reading of the text (each is a config option where the other reading is reasonable):
* the §4.4 display omits the binomial coefficients C(n, j) and writes H^{n'} for H^{n'-1}; we
  use the derivation above (``sketches.functionals`` tests it against Monte Carlo);
* Alg. 5 line 5 pools the transitions of every step h' into the regression at step h; with
  step-dependent dynamics that is biased, so per-step data (Lemma 4.5.3's Z_h^k) is the default
  and ``pooled=True`` the literal option;
* the bonus is the width 2 sqrt(beta) ||phi||_{Lambda^-1} on the first moment only (lines 7-8,
  :func:`distalign.lsvi.linear.ellipsoid_width`), configured as ``bonus`` = 2 sqrt(beta);
* line 10-12 put the optimistic Q into psi_1, so the cross terms of the higher-moment targets
  see the bonus; ``cross_term_bonus=False`` uses the regression's own first moment there;
* line 11 clips the higher moments at H, which keeps each one in range but not the vector
  jointly feasible (e.g. H psi_2 < psi_1^2 is a negative variance). With ``project=True`` an
  infeasible (psi_1, ..., psi_N) at a greedy action is replaced by the nearest moment vector of
  a law with the same psi_1 (so the policy is untouched); the count is reported. The law's
  support is that of the return still to come, [0, H - h + 1] at step h (1-indexed), widened
  to [0, psi_1] where the optimistic psi_1 exceeds it (no law on the shorter interval has
  that mean; the vector becomes that of the point mass at psi_1).

Whatever the function class, the actions are those of LSVI-UCB at the same bonus: the
regression over a product class F^(1) x ... x F^(N) decouples into one least-squares problem
per component, the first has target psi_1 = r + V_{h+1}(s'), and the width w^(1) of the joint
confidence region is that of the first component alone (``ellipsoid_width``). Nothing computed
from psi_{2:N} reaches Q (see docs/algorithms/chapter4-errata.md).
"""

from __future__ import annotations

import math

import numpy as np

from distalign.lsvi.config import LSVIConfig
from distalign.lsvi.linear import ellipsoid_width, greedy_random_ties, sherman_morrison
from distalign.sketches.moment_space import project_moments, project_moments_sequential


class SFLSVI:
    """Statistical Functional LSVI (Alg. 3); with N = 1 it is LSVI-UCB."""

    def __init__(self, H: int, S: int, A: int, features: np.ndarray, cfg: LSVIConfig):
        self.H, self.S, self.A, self.cfg = H, S, A, cfg
        self.Phi = np.ascontiguousarray(features.reshape(S * A, -1), dtype=np.float64)
        d = self.d = self.Phi.shape[1]
        N = self.N = cfg.n_moments
        groups = 1 if cfg.pooled else H
        self.Lam = np.repeat(cfg.lam * np.eye(d)[None], groups, 0)
        self.Linv = np.repeat(np.eye(d)[None] / cfg.lam, groups, 0)
        self.G = np.zeros((groups, N + 1, S, d))
        # psi_n = m_n / H^(n-1) when normalized; scale[n] converts psi_n -> m_n
        self.scale = (np.array([float(H) ** (n - 1) if n else 1.0 for n in range(N + 1)])
                      if cfg.normalize else np.ones(N + 1))
        # coef[n-1, p, j] = C(n, j) / scale[n] where p = n - j: target_n = sum coef * T[p, j]
        self.coef = np.zeros((N, N + 1, N + 1))
        for n in range(1, N + 1):
            for j in range(n + 1):
                self.coef[n - 1, n - j, j] = math.comb(n, j) / self.scale[n]
        # with cross_term_bonus=False the j = 1 terms of n >= 2 use another first moment
        self.coef_cross = np.zeros((N, N + 1))
        if not cfg.cross_term_bonus:
            for n in range(2, N + 1):
                self.coef_cross[n - 1, n - 1] = self.coef[n - 1, n - 1, 1]
                self.coef[n - 1, n - 1, 1] = 0.0
        self.episodes = 0
        self.n_checked = 0
        self.n_projected = 0
        self.n_decisions = 0
        self.n_all_capped = 0  # decisions where every action's Q sat at the cap H
        self.last: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------------------ planning
    def plan(self, rng: np.random.Generator) -> np.ndarray:
        """Alg. 3 lines 3-12: backward induction over h = H..1; returns pi^k (H, S)."""
        u = rng.random((self.H, self.S))
        return self._backward(u=u, bonus=True)

    def policy_moments(self, policy: np.ndarray) -> np.ndarray:
        """The same regressions with no bonus, following ``policy``: the learner's estimate of
        psi_{1:N}(eta-bar^pi_1(s)) for every s, shape (S, N) (normalized if configured)."""
        self._backward(policy=policy, bonus=False)
        return self.last["psi_v"][0].copy()

    def _backward(self, u: np.ndarray | None = None, policy: np.ndarray | None = None,
                  bonus: bool = True) -> np.ndarray:
        H, S, A, N, cfg = self.H, self.S, self.A, self.N, self.cfg
        rows = np.arange(S)
        m_next = np.zeros((S, N + 1))
        m_next[:, 0] = 1.0  # psi(eta_{H+1}) = 0^N: the terminal return is 0 (line 3)
        m_cross = m_next.copy()
        pi = np.empty((H, S), dtype=np.int64)
        psi_v = np.zeros((H + 1, S, N))
        Q_all = np.empty((H, S, A))
        for h in reversed(range(H)):
            g = 0 if cfg.pooled else h
            G, Linv = self.G[g], self.Linv[g]
            TT = np.einsum("psd,sj->pjd", G, m_next)  # sum_tau phi r^p m_j(s')
            B = np.einsum("npj,pjd->nd", self.coef, TT)  # sum_tau phi psi_n(target_tau)
            if not cfg.cross_term_bonus and N >= 2:
                B += self.coef_cross @ np.einsum("psd,s->pd", G, m_cross[:, 1])
            F = self.Phi @ (Linv @ B.T)  # (SA, N): the regression f~ of line 6
            q = F[:, 0]
            if bonus and cfg.bonus > 0:  # width bonus b = w^(1), lines 7-8 (bonus = 2 sqrt(beta))
                q = q + ellipsoid_width(self.Phi, Linv, (cfg.bonus / 2.0) ** 2)
            Q = np.minimum(q, H).reshape(S, A)
            Q_all[h] = Q
            if policy is None:
                pi[h] = greedy_random_ties(Q, u[h])
                self.n_decisions += S
                self.n_all_capped += int((Q >= H - 1e-10).all(-1).sum())
            else:
                pi[h] = policy[h]
            idx = rows * A + pi[h]
            v = Q[rows, pi[h]]  # line 9 / 12
            vec = np.empty((S, N))
            vec[:, 0] = v if cfg.cross_term_bonus else np.clip(F[idx, 0], 0.0, H)
            if N >= 2:
                vec[:, 1:] = np.minimum(F[idx, 1:], H)  # line 11
                if cfg.project:
                    vec = self._project(vec, H - h)
            psi_v[h] = vec
            psi_v[h, :, 0] = v
            m_next = np.empty((S, N + 1))
            m_next[:, 0] = 1.0
            m_next[:, 1:] = psi_v[h] * self.scale[1:]
            m_cross = m_next.copy()
            m_cross[:, 1] = vec[:, 0] * self.scale[1]
        self.last = {"psi_v": psi_v, "Q": Q_all}
        return pi

    def _project(self, vec: np.ndarray, remaining: int) -> np.ndarray:
        """Keep (psi_1, ..., psi_N) the moment vector of a law with psi_1 fixed, supported on
        [0, b], b = max(remaining, psi_1): the return of the ``remaining`` steps still to come
        lies in [0, remaining] (rewards in [0, 1]), and where the optimistic psi_1 exceeds
        that no law on it has mean psi_1 (then only the point mass at b = psi_1 is left).

        Works on unit moments E[(Z/b)^n] so one call handles a different b per row.
        ``sequential`` clips each moment into its interval given the lower ones (exact and
        cheap); ``nearest`` solves the least-squares projection on a grid (slower)."""
        self.n_checked += vec.shape[0]
        n = np.arange(1, self.N + 1)
        b = np.maximum(float(remaining), vec[:, 0])[:, None] ** n  # b^n per row and order
        unit = vec * self.scale[1:] / b  # psi_n -> E[Z^n] -> E[(Z/b)^n]
        if self.cfg.projection == "nearest":
            out, changed = project_moments(unit, 1.0, fix_first=True, normalized=False)
        else:
            out, changed = project_moments_sequential(unit, 1.0, normalized=False, tol=1e-10)
        self.n_projected += int(changed.sum())
        out = np.where(changed[:, None], out * b / self.scale[1:], vec)
        out[:, 0] = vec[:, 0]  # psi_1 steers; never moved
        return out

    # ------------------------------------------------------------------------------- update
    def observe(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """Add the episode's H transitions to the statistics of their step (Alg. 3 line 5)."""
        powers = np.arange(self.N + 1)
        for h in range(self.H):
            g = 0 if self.cfg.pooled else h
            x = self.Phi[states[h] * self.A + actions[h]]
            self.Lam[g] += np.outer(x, x)
            sherman_morrison(self.Linv[g], x)
            self.G[g, :, states[h + 1], :] += rewards[h] ** powers[:, None] * x[None, :]
        self.episodes += 1
        if self.episodes % self.cfg.refresh == 0:  # bound Sherman-Morrison round-off
            self.Linv = np.linalg.inv(self.Lam)

    def stats(self) -> dict:
        return {"moment_vectors_checked": self.n_checked,
                "moment_vectors_projected": self.n_projected,
                "decisions": self.n_decisions, "decisions_all_capped": self.n_all_capped}
