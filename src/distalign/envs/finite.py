"""Episodic finite MDPs with exact answers (chapter 4's setting, §4.2).

An :class:`EpisodicMDP` has S states, A actions, horizon H, step-dependent transition kernels
``P[h, s, a, s']`` and step-dependent reward *distributions* with finite support
(``reward_values[h, s, a, m]`` with probabilities ``reward_probs[h, s, a, m]``), all rewards in
[0, 1] so every return lies in [0, H] as the chapter assumes. Steps are 0-based in code
(h = 0 is the text's h = 1); after step H - 1 the episode ends (the text's s_end, r_{H+1} = 0).

Exact solvers, so that no learner is judged by another learner:

* :func:`optimal_values` -- Q*, V* by backward induction;
* :func:`policy_values` -- Q^pi, V^pi of a deterministic ``(H, S)`` or stochastic
  ``(H, S, A)`` policy;
* :func:`return_moments` -- the raw moments E[Z^n] of the policy's return distribution, exactly,
  by the binomial recursion E[(r + Z')^n] = sum_j C(n, j) E[r^(n-j)] E[Z'^j] (r and Z' are
  independent given (s, a, s'));
* :func:`return_distribution` -- the exact law of the return from each initial state (atoms
  merged after rounding to ``decimals``; it refuses when the support would explode).

Generators: :func:`random_mdp`, :func:`river_swim`, :func:`random_linear_mdp` (features and
mu_h on simplices, so P_h = <phi, mu_h> is a valid kernel) and :func:`hard_linear_mdp` (a
two-state "find the sign vector" instance after the lower-bound construction of Zhou et al.,
2021). Feature maps: :func:`one_hot_features` (tabular) and each linear MDP's own ``features``.

The discounted MDPs and exact MaxEnt solvers of chapter 5 (:class:`DiscountedMDP`,
:func:`soft_value_iteration`, ...) live in :mod:`distalign.envs.maxent` and are re-exported
here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from distalign.envs.maxent import (  # noqa: F401 (re-exported: chapter 5's MaxEnt MDPs)
    GRID_MOVES,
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
from distalign.errors import UserError, require
from distalign.validation import check_kwargs, check_memory

_ATOL = 1e-8


@dataclass(frozen=True, eq=False)
class EpisodicMDP:
    """A finite-horizon MDP. Arrays are validated once here; every solver trusts them."""

    P: np.ndarray  # (H, S, A, S) transition kernels
    reward_values: np.ndarray  # (H, S, A, M) reward atoms in [0, 1]
    reward_probs: np.ndarray  # (H, S, A, M) their probabilities
    init: np.ndarray  # (S,) initial-state distribution
    name: str = "finite"
    features: np.ndarray | None = None  # (S, A, d) the MDP's own feature map, if linear
    info: dict = field(default_factory=dict)  # generator parameters, for config.json

    def __post_init__(self) -> None:
        for key in ("P", "reward_values", "reward_probs", "init"):
            arr = np.asarray(getattr(self, key), dtype=np.float64)
            require(np.all(np.isfinite(arr)), f"MDP array {key} contains NaN or inf")
            object.__setattr__(self, key, arr)
        P, rv, rp, init = self.P, self.reward_values, self.reward_probs, self.init
        require(P.ndim == 4 and P.shape[1] == P.shape[3],
                f"P must have shape (H, S, A, S), got {P.shape}")
        H, S, A, _ = P.shape
        require(H >= 1 and S >= 1 and A >= 1, f"H, S, A must be >= 1, got {(H, S, A)}")
        require(rv.ndim == 4 and rv.shape[:3] == (H, S, A) and rv.shape == rp.shape,
                f"reward_values and reward_probs must both have shape (H={H}, S={S}, A={A}, M),"
                f" got {rv.shape} and {rp.shape}")
        require(init.shape == (S,), f"init must have shape ({S},), got {init.shape}")
        require(np.all(P >= -_ATOL) and np.allclose(P.sum(-1), 1.0, atol=1e-6),
                "every P[h, s, a, :] must be a probability vector")
        require(np.all(rp >= -_ATOL) and np.allclose(rp.sum(-1), 1.0, atol=1e-6),
                "every reward_probs[h, s, a, :] must be a probability vector")
        require(np.all(init >= -_ATOL) and abs(init.sum() - 1.0) < 1e-6,
                "init must be a probability vector")
        require(np.all((rv >= -_ATOL) & (rv <= 1 + _ATOL)),
                "rewards must lie in [0, 1] (chapter 4's assumption; returns then lie in [0, H])")
        if self.features is not None:
            phi = np.asarray(self.features, dtype=np.float64)
            require(phi.ndim == 3 and phi.shape[:2] == (S, A),
                    f"features must have shape (S={S}, A={A}, d), got {phi.shape}")
            object.__setattr__(self, "features", phi)

    @property
    def H(self) -> int:
        return self.P.shape[0]

    @property
    def S(self) -> int:
        return self.P.shape[1]

    @property
    def A(self) -> int:
        return self.P.shape[2]

    @property
    def mean_reward(self) -> np.ndarray:
        """(H, S, A) expected rewards."""
        return (self.reward_values * self.reward_probs).sum(-1)

    def sampler(self) -> MDPSampler:
        return MDPSampler(self)


class MDPSampler:
    """Draws initial states, rewards and next states by inverse-CDF lookups (one uniform each),
    which is several times faster than ``rng.choice`` in the per-step loops of the learners."""

    def __init__(self, mdp: EpisodicMDP):
        self.mdp = mdp
        self._cP = np.cumsum(mdp.P, axis=-1)
        self._cR = np.cumsum(mdp.reward_probs, axis=-1)
        self._cI = np.cumsum(mdp.init)

    def reset(self, rng: np.random.Generator) -> int:
        return min(int(np.searchsorted(self._cI, rng.random(), side="right")), self.mdp.S - 1)

    def step(self, h: int, s: int, a: int, rng: np.random.Generator) -> tuple[float, int]:
        u_r, u_s = rng.random(2)
        m = min(int(np.searchsorted(self._cR[h, s, a], u_r, side="right")),
                self._cR.shape[-1] - 1)
        s2 = min(int(np.searchsorted(self._cP[h, s, a], u_s, side="right")), self.mdp.S - 1)
        return float(self.mdp.reward_values[h, s, a, m]), s2

    def episode(self, policy: np.ndarray, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Roll out a deterministic ``(H, S)`` or stochastic ``(H, S, A)`` policy.

        Returns states (H + 1,), actions (H,), rewards (H,); states[H] is the state reached
        after the last step (it is never acted in)."""
        H = self.mdp.H
        states = np.empty(H + 1, dtype=np.int64)
        actions = np.empty(H, dtype=np.int64)
        rewards = np.empty(H)
        s = self.reset(rng)
        stochastic = policy.ndim == 3
        for h in range(H):
            states[h] = s
            if stochastic:
                a = min(int(np.searchsorted(np.cumsum(policy[h, s]), rng.random(),
                                            side="right")), self.mdp.A - 1)
            else:
                a = int(policy[h, s])
            actions[h] = a
            rewards[h], s = self.step(h, s, a, rng)
        states[H] = s
        return states, actions, rewards


# ------------------------------------------------------------------------------ exact solvers
def _policy_probs(mdp: EpisodicMDP, policy: np.ndarray) -> np.ndarray:
    """(H, S, A) action probabilities of a deterministic or stochastic policy."""
    policy = np.asarray(policy)
    H, S, A = mdp.H, mdp.S, mdp.A
    if policy.shape == (H, S):
        require(np.issubdtype(policy.dtype, np.integer) and policy.min() >= 0
                and policy.max() < A, f"a deterministic policy holds actions in [0, {A})")
        return np.eye(A)[policy]
    require(policy.shape == (H, S, A),
            f"a policy has shape (H, S)={H, S} (actions) or (H, S, A)={H, S, A} (probabilities),"
            f" got {policy.shape}")
    require(np.all(policy >= -_ATOL) and np.allclose(policy.sum(-1), 1.0, atol=1e-6),
            "a stochastic policy's rows must be probability vectors")
    return policy.astype(np.float64)


def optimal_values(mdp: EpisodicMDP) -> tuple[np.ndarray, np.ndarray]:
    """Q*_h(s, a) = r_h(s, a) + [P_h V*_{h+1}](s, a), V*_h = max_a Q*_h, V*_{H+1} = 0 (§4.2).

    Returns Q (H, S, A) and V (H + 1, S)."""
    r = mdp.mean_reward
    Q = np.zeros((mdp.H, mdp.S, mdp.A))
    V = np.zeros((mdp.H + 1, mdp.S))
    for h in reversed(range(mdp.H)):
        Q[h] = r[h] + mdp.P[h] @ V[h + 1]
        V[h] = Q[h].max(-1)
    return Q, V


def optimal_policy(mdp: EpisodicMDP) -> np.ndarray:
    """A deterministic optimal policy (H, S) (first maximiser)."""
    return optimal_values(mdp)[0].argmax(-1)


def policy_values(mdp: EpisodicMDP, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q^pi_h = r_h + P_h V^pi_{h+1}, V^pi_h(s) = sum_a pi_h(a|s) Q^pi_h(s, a) (§4.2)."""
    pi = _policy_probs(mdp, policy)
    r = mdp.mean_reward
    Q = np.zeros((mdp.H, mdp.S, mdp.A))
    V = np.zeros((mdp.H + 1, mdp.S))
    for h in reversed(range(mdp.H)):
        Q[h] = r[h] + mdp.P[h] @ V[h + 1]
        V[h] = (pi[h] * Q[h]).sum(-1)
    return Q, V


def return_moments(mdp: EpisodicMDP, policy: np.ndarray, n_moments: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Raw moments of Z^pi_h(s, a) and Z-bar^pi_h(s), orders 0..N, exactly.

    E[(r + Z')^n] = sum_{j=0}^n C(n, j) E[r^(n-j)] E[Z'^j] (binomial theorem; the §4.4 display
    omits the C(n, j)), with Z' the return from s' ~ P_h(.|s, a), independent of r given (s, a).
    Returns (Qm (H, S, A, N + 1), Vm (H + 1, S, N + 1)), index 0 being the zeroth moment 1."""
    require(n_moments >= 1, f"n_moments must be >= 1, got {n_moments}")
    pi = _policy_probs(mdp, policy)
    N = n_moments
    # E[r^p] for p = 0..N per (h, s, a)
    rpow = (mdp.reward_probs[..., None] * mdp.reward_values[..., None] ** np.arange(N + 1)).sum(-2)
    Qm = np.zeros((mdp.H, mdp.S, mdp.A, N + 1))
    Vm = np.zeros((mdp.H + 1, mdp.S, N + 1))
    Vm[mdp.H, :, 0] = 1.0
    for h in reversed(range(mdp.H)):
        nxt = np.einsum("sat,tj->saj", mdp.P[h], Vm[h + 1])  # E[Z'^j | s, a]
        for n in range(N + 1):
            Qm[h, :, :, n] = sum(math.comb(n, j) * rpow[h, :, :, n - j] * nxt[:, :, j]
                                 for j in range(n + 1))
        Vm[h] = np.einsum("sa,saj->sj", pi[h], Qm[h])
    return Qm, Vm


def return_distribution(mdp: EpisodicMDP, policy: np.ndarray, decimals: int = 10,
                        max_atoms: int = 200_000) -> list[tuple[np.ndarray, np.ndarray]]:
    """The exact law of Z-bar^pi_1(s) for every state s, as (atoms, probs) sorted by atom.

    Distributional DP, eta_h(s) = sum_a pi(a|s) sum_{r, s'} p(r) P(s'|s, a) (B_r)# eta_{h+1}(s')
    (the distributional Bellman equation of §4.2), with atoms merged after rounding to
    ``decimals`` so that sums reached along different paths coincide."""
    pi = _policy_probs(mdp, policy)
    laws = [(np.zeros(1), np.ones(1)) for _ in range(mdp.S)]
    for h in reversed(range(mdp.H)):
        new = []
        for s in range(mdp.S):
            atoms, probs = [], []
            for a in np.flatnonzero(pi[h, s] > 0):
                for m in np.flatnonzero(mdp.reward_probs[h, s, a] > 0):
                    r, pr = mdp.reward_values[h, s, a, m], mdp.reward_probs[h, s, a, m]
                    for s2 in np.flatnonzero(mdp.P[h, s, a] > 0):
                        w = pi[h, s, a] * pr * mdp.P[h, s, a, s2]
                        atoms.append(laws[s2][0] + r)
                        probs.append(laws[s2][1] * w)
            z = np.round(np.concatenate(atoms), decimals)
            u, inv = np.unique(z, return_inverse=True)
            require(u.size <= max_atoms, f"the return law has more than {max_atoms} atoms; "
                    "use return_moments or coarser rewards")
            new.append((u, np.bincount(inv, weights=np.concatenate(probs), minlength=u.size)))
        laws = new
    return laws


# --------------------------------------------------------------------------------- features
def one_hot_features(S: int, A: int) -> np.ndarray:
    """phi(s, a) = e_{s*A + a} in R^{S*A}: the tabular case as a linear MDP."""
    return np.eye(S * A).reshape(S, A, S * A)


# ------------------------------------------------------------------------------- generators
def check_mdp_size(H: int, S: int, A: int, M: int, name: str) -> None:
    """Refuse, before anything is drawn, an MDP whose arrays cannot fit in memory: the
    (H, S, A, S) kernels and (H, S, A, M) reward tables in float64, twice over (the generator's
    draws and the validated copy; the sampler and the solvers hold as much again, counted by
    :func:`distalign.lsvi.runner.estimate_bytes`)."""
    n = H * S * A
    parts = {"kernels": 2 * 8 * n * S, "rewards": 2 * 2 * 8 * n * M}
    check_memory(sum(parts.values()), f"the {name} MDP (H={H}, S={S}, A={A})", parts)


def _rewards_from_means(means: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Rewards with the given means in [0, 1]: exactly (``deterministic``) or Bernoulli."""
    require(kind in ("deterministic", "bernoulli"),
            f"reward kind must be 'deterministic' or 'bernoulli', got {kind!r}")
    if kind == "deterministic":
        return means[..., None].copy(), np.ones(means.shape + (1,))
    values = np.broadcast_to(np.array([0.0, 1.0]), means.shape + (2,)).copy()
    return values, np.stack([1.0 - means, means], -1)


def random_mdp(S: int, A: int, H: int, rng: np.random.Generator, reward_atoms: int = 2,
               concentration: float = 1.0, stationary: bool = False,
               reward_grid: int | None = None) -> EpisodicMDP:
    """A random tabular MDP: P_h(.|s, a) ~ Dirichlet(concentration), reward atoms uniform on
    [0, 1] with Dirichlet(1) probabilities; the start state is 0. ``stationary`` repeats step 0's
    kernel and rewards at every h. With ``reward_grid = g`` the atoms are drawn from
    {0, 1/g, ..., 1}, so returns live on a grid and the exact return law stays small."""
    require(S >= 1 and A >= 1 and H >= 1, f"S, A, H must be >= 1, got {(S, A, H)}")
    require(reward_atoms >= 1 and concentration > 0,
            "reward_atoms must be >= 1 and concentration > 0")
    require(reward_grid is None or reward_grid >= 1, "reward_grid must be >= 1")
    check_mdp_size(H, S, A, reward_atoms, "random")
    Hg = 1 if stationary else H
    P = rng.dirichlet(np.full(S, concentration), size=(Hg, S, A))
    rv = rng.random((Hg, S, A, reward_atoms))
    if reward_grid is not None:
        rv = np.round(rv * reward_grid) / reward_grid
    rv = np.sort(rv, -1)
    rp = rng.dirichlet(np.ones(reward_atoms), size=(Hg, S, A))
    if stationary:
        P, rv, rp = (np.repeat(x, H, 0) for x in (P, rv, rp))
    init = np.eye(S)[0]
    return EpisodicMDP(P, rv, rp, init, name="random",
                       info=dict(S=S, A=A, H=H, reward_atoms=reward_atoms,
                                 concentration=concentration, stationary=stationary,
                                 reward_grid=reward_grid))


def river_swim(S: int = 6, H: int = 20, p_right: float = 0.35, p_stay: float = 0.6,
               p_start_right: float = 0.6, p_end_left: float = 0.4, r_left: float = 0.005,
               r_right: float = 1.0, rewards: str = "deterministic") -> EpisodicMDP:
    """Episodic RiverSwim (Strehl & Littman 2008), in the parametrisation of Osband et al.
    (2013) that most regret papers use; all parameters are arguments because variants differ.

    States 0..S-1 in a row, start in state 0, actions 0 = LEFT (with the current) and
    1 = RIGHT (against it). LEFT moves one state left (stays in 0) with probability 1. RIGHT:
    in a middle state it moves right w.p. ``p_right``, stays w.p. ``p_stay`` and drifts left
    w.p. 1 - p_right - p_stay; in state 0 it moves right w.p. ``p_start_right`` and stays
    otherwise; in state S-1 it stays w.p. 1 - ``p_end_left`` and drifts left otherwise.
    Rewards: ``r_left`` for LEFT in state 0, ``r_right`` for RIGHT in state S-1, else 0; with
    ``rewards='bernoulli'`` they are Bernoulli with those means (a non-degenerate return law).
    The kernel is the same at every step h."""
    require(S >= 2 and H >= 1, f"RiverSwim needs S >= 2 and H >= 1, got S={S}, H={H}")
    for name, p in (("p_right", p_right), ("p_stay", p_stay), ("p_start_right", p_start_right),
                    ("p_end_left", p_end_left), ("r_left", r_left), ("r_right", r_right)):
        require(0.0 <= p <= 1.0, f"{name} must be in [0, 1], got {p}")
    require(p_right + p_stay <= 1.0, "p_right + p_stay must be <= 1")
    check_mdp_size(H, S, 2, 2, "RiverSwim")
    P = np.zeros((S, 2, S))
    for s in range(S):
        P[s, 0, max(s - 1, 0)] = 1.0
    P[0, 1, 1] = p_start_right
    P[0, 1, 0] = 1.0 - p_start_right
    for s in range(1, S - 1):
        P[s, 1, s + 1] = p_right
        P[s, 1, s] = p_stay
        P[s, 1, s - 1] = 1.0 - p_right - p_stay
    P[S - 1, 1, S - 1] = 1.0 - p_end_left
    P[S - 1, 1, S - 2] += p_end_left
    means = np.zeros((S, 2))
    means[0, 0] = r_left
    means[S - 1, 1] = r_right
    rv, rp = _rewards_from_means(np.repeat(means[None], H, 0), rewards)
    return EpisodicMDP(np.repeat(P[None], H, 0), rv, rp, np.eye(S)[0], name="riverswim",
                       info=dict(S=S, H=H, p_right=p_right, p_stay=p_stay,
                                 p_start_right=p_start_right, p_end_left=p_end_left,
                                 r_left=r_left, r_right=r_right, rewards=rewards))


def random_linear_mdp(S: int, A: int, H: int, d: int, rng: np.random.Generator,
                      rewards: str = "bernoulli", concentration: float = 0.3) -> EpisodicMDP:
    """A random linear MDP (Jin et al. 2020): P_h(s'|s, a) = <phi(s, a), mu_h(s')> and
    r_h(s, a) = <phi(s, a), theta_h>.

    phi(s, a) ~ Dirichlet(concentration) on the simplex of R^d and each row mu_h[i, :] is a
    probability vector over next states (Dirichlet(concentration)), so every P_h(.|s, a) is a
    convex combination of probability vectors; theta_h ~ U[0, 1]^d keeps r in [0, 1]. A small
    concentration makes the features nearly one-hot (distinct latent "clusters"). The start state
    is 0."""
    require(S >= 1 and A >= 1 and H >= 1 and d >= 1, f"S, A, H, d must be >= 1, got "
            f"{(S, A, H, d)}")
    require(concentration > 0, "concentration must be > 0")
    check_mdp_size(H, S, A, 2, "linear")
    check_memory(8 * (S * A * d + 2 * H * d * S), f"the linear MDP's features (d={d})")
    phi = rng.dirichlet(np.full(d, concentration), size=(S, A))
    mu = rng.dirichlet(np.full(S, concentration), size=(H, d))
    theta = rng.random((H, d))
    P = np.einsum("sai,hit->hsat", phi, mu)
    P /= P.sum(-1, keepdims=True)  # exact up to rounding already
    means = np.clip(np.einsum("sai,hi->hsa", phi, theta), 0.0, 1.0)
    rv, rp = _rewards_from_means(means, rewards)
    return EpisodicMDP(P, rv, rp, np.eye(S)[0], name="linear", features=phi,
                       info=dict(S=S, A=A, H=H, d=d, rewards=rewards,
                                 concentration=concentration))


def hard_linear_mdp(H: int, d: int, rng: np.random.Generator, delta: float | None = None,
                    gap: float | None = None) -> EpisodicMDP:
    """A two-state linear MDP in which the learner must find a hidden sign vector, after the
    lower-bound construction of Zhou et al. (2021) (there for linear mixture MDPs).

    State 0 is the "chain", state 1 an absorbing goal paying reward 1 per step. Actions are the
    sign vectors a in {-1, +1}^(d-1) (A = 2^(d-1)). From the chain at step h the agent reaches
    the goal w.p. delta + <mu_h, a> and stays otherwise, with mu_h in {-gap, +gap}^(d-1) drawn at
    random; the optimal action at every step is sign(mu_h). Defaults: delta = 1/H and
    gap = delta / (d - 1) / 2, so all probabilities lie in [delta/2, 3 delta/2]. As a linear MDP,
    phi(chain, a) = (1, a, 0) / (something of norm <= sqrt(d)) and phi(goal, a) = (0, 0, 1); we
    store the unnormalised phi (ridge regression does not need ||phi|| <= 1)."""
    require(H >= 1 and d >= 2, f"hard_linear_mdp needs H >= 1 and d >= 2, got H={H}, d={d}")
    require(d <= 11, "hard_linear_mdp has 2^(d-1) actions; use d <= 11")
    delta = 1.0 / H if delta is None else delta
    gap = delta / (d - 1) / 2 if gap is None else gap
    require(0 < delta < 1 and gap >= 0 and delta + (d - 1) * gap <= 1
            and delta - (d - 1) * gap >= 0, "need 0 <= delta +- (d-1)*gap <= 1")
    check_mdp_size(H, 2, 2 ** (d - 1), 1, "hard-linear")
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * (d - 1), indexing="ij")).reshape(d - 1, -1).T
    A = signs.shape[0]
    mu = gap * rng.choice([-1.0, 1.0], size=(H, d - 1))
    P = np.zeros((H, 2, A, 2))
    p_goal = delta + signs @ mu.T  # (A, H)
    P[:, 0, :, 1] = p_goal.T
    P[:, 0, :, 0] = 1.0 - p_goal.T
    P[:, 1, :, 1] = 1.0
    means = np.zeros((H, 2, A))
    means[:, 1, :] = 1.0
    rv, rp = _rewards_from_means(means, "deterministic")
    phi = np.zeros((2, A, d + 1))
    phi[0, :, 0] = 1.0
    phi[0, :, 1:d] = signs
    phi[1, :, d] = 1.0
    return EpisodicMDP(P, rv, rp, np.eye(2)[0], name="hard-linear", features=phi,
                       info=dict(H=H, d=d, delta=delta, gap=gap, mu=mu.tolist()))


def make_mdp(name: str, H: int, rng: np.random.Generator, /, **kwargs) -> EpisodicMDP:
    """Build a named generator's MDP (``riverswim``, ``random``, ``linear``, ``hard-linear``)."""
    makers = {  # generator, its defaults here, whether it draws from rng
        "riverswim": (river_swim, {}, False),
        "random": (random_mdp, {"S": 10, "A": 3}, True),
        "linear": (random_linear_mdp, {"S": 20, "A": 4, "d": 8}, True),
        "hard-linear": (hard_linear_mdp, {"d": 4}, True),
    }
    require(name in makers, f"unknown MDP {name!r}; choose from {', '.join(makers)}")
    fn, defaults, random = makers[name]
    # names and types first, so that S=5.5 or right_modes=... is one line naming the argument
    check_kwargs(fn, kwargs, f"bad parameter for MDP {name!r}", fixed=("H", "rng"))
    try:
        return fn(H=H, **({"rng": rng} if random else {}), **{**defaults, **kwargs})
    except TypeError as e:  # anything the annotations could not tell
        raise UserError(f"bad parameter for MDP {name!r}: {e}") from None


def features_for(mdp: EpisodicMDP, kind: str = "auto") -> np.ndarray:
    """The feature map a linear learner uses: ``onehot``, ``own`` (the linear MDP's) or
    ``auto`` (own if the MDP has one, else one-hot)."""
    require(kind in ("auto", "onehot", "own"),
            f"unknown feature map {kind!r}; choose from auto, onehot, own")
    if kind == "onehot" or (kind == "auto" and mdp.features is None):
        return one_hot_features(mdp.S, mdp.A)
    require(mdp.features is not None, f"MDP {mdp.name!r} has no feature map of its own")
    return mdp.features

