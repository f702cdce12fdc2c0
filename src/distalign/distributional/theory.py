"""Thm 3.2.3 / 3.2.4 made executable: perturbed distributional value iteration on the N-Chain.

The theorems are about the exact operator iteration Z^(n) = T_{xi_n} Z^(n-1) (Sec. 3.2.2), not
about a learner, so we run that iteration on the exact N-Chain model (Fig. 3.4) and compare
its mean against the exact Q* of :func:`distalign.envs.nchain.optimal_q`:

* Z(s, a) is held as N quantile locations, an array (5, 6, N), as in QR-DQN (Sec. 3.1.2);
* each end reward is represented by F^-1(tau_hat_i), tau_hat_i = (2i - 1) / (2N), the
  quantile midpoints, which are the W1-optimal N-atom quantile projection (Dabney et al.
  2018, QR-DQN, Lemma 2; used as the projection by Rowland et al. 2019). Every N-Chain
  reward law is symmetric and so is the set of midpoints, hence the projection keeps the mean
  exactly (to rounding), and the fixed point's mean is Q* itself;
* transitions are deterministic and rewards are zero outside the end states, so PDBOO
  (Sec. 3.2.1), T_xi Z(s, a) = R(s, a) + gamma Z(S', a*(xi)), a*(xi) = argmax_a' E_xi Z(S', a'),
  needs no projection step: in an end state Z(s, a) is the reward's quantiles (for any a,
  the episode ends), elsewhere Z(s, a) = gamma Z(s'(s, a), a*(xi; s')), the *unperturbed*
  target distribution at the perturbed greedy action;
* one xi_n per iteration, shared by every state (Alg. 1 samples one per decision; here one
  decision rule per sweep), built with the same pure functions the learners use
  (:mod:`distalign.distributional.criteria`).

``constrain=True`` scales the Dirichlet direction by alpha_n = Delta_n / ((N - 1) V_max)
(:func:`~distalign.distributional.criteria.perturbation_gap_bound`), which puts xi_n in the
ambiguity set bar U_{Delta_n}(Z^(n-1)) -- the hypothesis of Thm 3.2.3. ``constrain=False``
uses Delta_n itself, as Alg. 1 does, which for large Delta_n is not in that set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from distalign.distributional.criteria import (
    SCHEDULES,
    opt_direction,
    perturbation_gap_bound,
    perturbed_mean,
    pqr_delta,
    pqr_perturbation,
    quantile_mean,
    sample_dirichlet,
)
from distalign.envs.nchain import (
    END_STATES,
    N_ACTIONS,
    N_STATES,
    NEXT_STATE,
    NChainSpec,
    end_reward_law,
    optimal_actions,
    optimal_q,
)
from distalign.errors import require

SAMPLERS = ("dirichlet", "opt")

#: Number of reward standard deviations added to the largest |end mode| in R_max.
R_MAX_STDS = 6.0


def midpoint_levels(n: int) -> np.ndarray:
    """tau_hat_i = (tau_{i-1} + tau_i) / 2 = (2i - 1) / (2N), i = 1..N (Sec. 3.1.2)."""
    require(isinstance(n, int) and n >= 1, f"n_quantiles must be an integer >= 1, got {n!r}")
    return (2.0 * np.arange(1, n + 1) - 1.0) / (2.0 * n)


def reward_quantiles(spec: NChainSpec, n: int) -> np.ndarray:
    """(2, N): F^-1(tau_hat_i) of the s0 and the s4 reward law (W1 quantile projection)."""
    tau = midpoint_levels(n)
    return np.stack(
        [np.atleast_1d(np.asarray(end_reward_law(spec, s).ppf(tau))) for s in END_STATES]
    )


def reward_bound(spec: NChainSpec, n: int) -> float:
    """R_max: a bound on |reward| for the represented model (Sec. 3.1.1).

    max(|left_mean|, |a|, |b|) + 6 reward stds, raised if needed to cover every represented
    reward quantile (which the bound must, so that E|Z| <= V_max holds for the iterates).
    """
    modes = (spec.left_mean, *spec.right_modes)
    r_max = max(abs(m) for m in modes) + R_MAX_STDS * spec.reward_std
    return max(r_max, float(np.abs(reward_quantiles(spec, n)).max()))


def value_bound(spec: NChainSpec, gamma: float, n: int) -> float:
    """V_max = R_max / (1 - gamma) (Sec. 3.1.1)."""
    return reward_bound(spec, n) / (1.0 - gamma)


def pdboo_step(
    z: np.ndarray, xi: np.ndarray, r_quantiles: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    """One PDBOO sweep T_xi Z on the N-Chain (Sec. 3.2.1, Alg. 1's target line).

    a*(xi; s') = argmax_a' E_xi[Z(s', a')] (ties to the lowest index, as greedy_with_ties),
    then T_xi Z(s, a) = gamma Z(s'(s, a), a*(xi; s')) for interior s and the reward quantiles
    in the end states. Returns the new Z and the perturbed greedy action of every state.
    """
    scores = perturbed_mean(torch.from_numpy(z), torch.from_numpy(xi)).numpy()  # (5, 6)
    greedy = scores.argmax(axis=1)  # (5,)
    v_dist = z[np.arange(N_STATES), greedy]  # (5, N): Z(s', a*(xi; s'))
    out = np.empty_like(z)
    interior = [s for s in range(N_STATES) if s not in END_STATES]
    nxt = NEXT_STATE[interior]  # (3, 6)
    out[interior] = gamma * v_dist[nxt]
    for k, s in enumerate(END_STATES):
        out[s] = r_quantiles[k]
    return out, greedy


@dataclass(frozen=True)
class PerturbedVIResult:
    """Trace of Z^(n) = T_{xi_n} Z^(n-1), n = 1..n_iters (Sec. 3.2.2).

    Entry k of every per-iteration array belongs to iteration n = k + 1:

    * ``errors[k]`` = ||E Z^(n) - Q*||_inf over all (s, a) (the left side of Thm 3.2.3 with
      E Z* = Q*, Thm 3.2.4);
    * ``gaps[k]`` = max_{s,a} |E Z^(n-1)(s, a) - E_{xi_n} Z^(n-1)(s, a)|, the perturbation gap
      of xi_n over the intersection bar U (Def. 3.2.1): xi_n is in bar U_{Delta_n}(Z^(n-1))
      iff gaps[k] <= deltas[k];
    * ``deltas[k]`` = Delta_n (the schedule), ``alphas[k]`` the scale actually used in
      pqr_perturbation (alpha_n when constrained, Delta_n otherwise);
    * ``suboptimal[k]`` = number of interior states whose perturbed greedy action a*(xi_n; s)
      is not optimal for Q*: once Z^(n-1) has propagated (after ~3 sweeps from Z^(0) = 0,
      whose ties argmax resolves to LEFT) this counts the decisions the perturbation flipped.
    """

    errors: np.ndarray
    gaps: np.ndarray
    deltas: np.ndarray
    alphas: np.ndarray
    suboptimal: np.ndarray
    initial_error: float
    z: np.ndarray
    q_star: np.ndarray
    v_max: float

    @property
    def mean(self) -> np.ndarray:
        """E Z^(n_iters) (5, 6)."""
        return self.z.mean(axis=-1)

    @property
    def greedy_policy(self) -> np.ndarray:
        """argmax_a E Z^(n_iters)(s, a) per state, ties to the lowest index."""
        return self.mean.argmax(axis=1)


def perturbed_value_iteration(
    spec: NChainSpec,
    gamma: float,
    n_quantiles: int,
    n_iters: int,
    delta0: float,
    schedule: str = "power",
    eps: float = 1e-3,
    beta: float = 0.05,
    seed: int = 0,
    constrain: bool = True,
    sampler: str = "dirichlet",
    z0: np.ndarray | None = None,
) -> PerturbedVIResult:
    """Run Z^(n) = T_{xi_n} Z^(n-1) for n = 1..n_iters (Thm 3.2.3's iteration).

    xi_n = pqr_perturbation(x_n, alpha_n) with x_n ~ Dir(beta) (``sampler="dirichlet"``) or
    x_n = [0, ..., 0, 1] (``"opt"``, Sec. 3.3.3), Delta_n = pqr_delta(n, delta0, schedule, eps)
    and alpha_n = perturbation_gap_bound(Delta_n, N, V_max) if ``constrain`` else Delta_n
    (Alg. 1, Sec. 3.2.3). ``z0`` (5, 6, N) is Z^(0), zeros by default (so E|Z^(0)| <= V_max,
    as Thm 3.2.3 needs). ``delta0 = 0`` gives xi = 1 and plain distributional value
    iteration (:func:`distributional_value_iteration`).
    """
    require(isinstance(spec, NChainSpec), "spec must be an NChainSpec")
    require(0.0 < float(gamma) < 1.0, f"gamma must lie in (0, 1), got {gamma}")
    require(
        isinstance(n_quantiles, int) and n_quantiles >= 2,
        f"n_quantiles must be an integer >= 2, got {n_quantiles!r}",
    )
    require(isinstance(n_iters, int) and n_iters >= 1, f"n_iters must be >= 1, got {n_iters!r}")
    require(float(delta0) >= 0.0, f"delta0 must be >= 0, got {delta0}")
    require(schedule in SCHEDULES, f"unknown schedule {schedule!r}; choose from {SCHEDULES}")
    require(sampler in SAMPLERS, f"unknown sampler {sampler!r}; choose from {SAMPLERS}")
    gamma = float(gamma)
    n = n_quantiles
    r_q = reward_quantiles(spec, n)
    v_max = value_bound(spec, gamma, n)
    q_star = optimal_q(spec, gamma)
    optimal = optimal_actions(spec, gamma)
    if z0 is None:
        z = np.zeros((N_STATES, N_ACTIONS, n))
    else:
        z = np.array(z0, dtype=np.float64)
        require(z.shape == (N_STATES, N_ACTIONS, n), f"z0 must have shape (5, 6, {n})")
        require(bool(np.all(np.isfinite(z))), "z0 must be finite")
    gen = torch.Generator().manual_seed(int(seed))
    steps = torch.arange(1, n_iters + 1, dtype=torch.float64)
    deltas = pqr_delta(steps, float(delta0), schedule, eps).numpy()
    if constrain:
        alphas = np.array([perturbation_gap_bound(float(d), n, v_max) for d in deltas])
    else:
        alphas = deltas.copy()
    errors = np.empty(n_iters)
    gaps = np.empty(n_iters)
    suboptimal = np.empty(n_iters, dtype=np.int64)
    initial_error = float(np.abs(z.mean(-1) - q_star).max())
    interior = np.array([s for s in range(N_STATES) if s not in END_STATES])
    for k in range(n_iters):
        if sampler == "dirichlet":
            x = sample_dirichlet(gen, beta, n)
        else:
            x = opt_direction(n)
        xi = pqr_perturbation(x, torch.tensor(alphas[k], dtype=torch.float64)).numpy()
        zt = torch.from_numpy(z)
        gap = quantile_mean(zt) - perturbed_mean(zt, torch.from_numpy(xi))
        gaps[k] = float(gap.abs().max())
        z, greedy = pdboo_step(z, xi, r_q, gamma)
        suboptimal[k] = int((~optimal[interior, greedy[interior]]).sum())
        errors[k] = float(np.abs(z.mean(-1) - q_star).max())
    return PerturbedVIResult(
        errors=errors,
        gaps=gaps,
        deltas=deltas,
        alphas=alphas,
        suboptimal=suboptimal,
        initial_error=initial_error,
        z=z,
        q_star=q_star,
        v_max=v_max,
    )


def distributional_value_iteration(
    spec: NChainSpec, gamma: float, n_quantiles: int, n_iters: int, z0: np.ndarray | None = None
) -> np.ndarray:
    """Plain distributional value iteration Z^(n) = T Z^(n-1) (Sec. 3.1.1, xi = 1).

    The reference PDBOO must reduce to when Delta = 0. Returns Z^(n_iters) (5, 6, N).
    """
    require(0.0 < float(gamma) < 1.0, f"gamma must lie in (0, 1), got {gamma}")
    require(isinstance(n_iters, int) and n_iters >= 1, f"n_iters must be >= 1, got {n_iters!r}")
    n = n_quantiles
    r_q = reward_quantiles(spec, n)
    z = np.zeros((N_STATES, N_ACTIONS, n)) if z0 is None else np.array(z0, dtype=np.float64)
    require(z.shape == (N_STATES, N_ACTIONS, n), f"z0 must have shape (5, 6, {n})")
    ones = np.ones(n)
    for _ in range(n_iters):
        z, _ = pdboo_step(z, ones, r_q, float(gamma))
    return z


def theorem_3_2_3_bound(deltas: np.ndarray, gamma: float, v_max: float) -> np.ndarray:
    """The right side of Thm 3.2.3, truncated at the horizon the Delta sequence covers.

    ``deltas[j]`` = Delta_{j+1}, j = 0..K (K + 1 values). Returns b (K,) with
    b[n - 1] = sum_{k=n}^{K} (2 gamma^(k-1) V_max + 2 sum_{i=1}^{k} gamma^i
    (Delta_{k+2-i} + Delta_{k+1-i})), n = 1..K.

    The theorem's sum runs to infinity; dropping the terms k > K (all >= 0) makes this a
    *lower* estimate of the theorem's bound, so it certifies ||E Z^(n) - Q*|| <= b only for
    n well below K (pass a Delta sequence several times longer than the run). We use the
    statement's gamma^(k-1); the proof's last line has gamma^k (smaller), so the statement is
    the safer of the two.
    """
    d = np.asarray(deltas, dtype=np.float64).ravel()
    require(d.size >= 2, "need Delta_1..Delta_{K+1} with K >= 1")
    require(bool(np.all(d >= 0)), "Delta_n must be >= 0")
    require(0.0 < float(gamma) < 1.0, f"gamma must lie in (0, 1), got {gamma}")
    big_k = d.size - 1
    ks = np.arange(1, big_k + 1)
    terms = 2.0 * gamma ** (ks - 1) * v_max
    g = gamma ** np.arange(1, big_k + 1)  # gamma^i, i = 1..K
    # Delta_m is d[m - 1]; for fixed k: sum_i gamma^i (Delta_{k+2-i} + Delta_{k+1-i}), i=1..k
    pair = d[1:] + d[:-1]  # pair[m - 1] = Delta_{m+1} + Delta_m, m = 1..K
    for j, k in enumerate(ks):
        i = np.arange(1, k + 1)
        terms[j] += 2.0 * float(g[:k] @ pair[k - i])  # Delta_{k+2-i} + Delta_{k+1-i}
    return np.cumsum(terms[::-1])[::-1]


__all__ = [
    "R_MAX_STDS",
    "SAMPLERS",
    "PerturbedVIResult",
    "distributional_value_iteration",
    "midpoint_levels",
    "pdboo_step",
    "perturbed_value_iteration",
    "reward_bound",
    "reward_quantiles",
    "theorem_3_2_3_bound",
    "value_bound",
]
