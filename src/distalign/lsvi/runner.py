"""Play K episodes of a learner on an exact MDP and account its regret exactly.

Reg(K) = sum_k V*_1(s_1^k) - V^{pi^k}_1(s_1^k) (§4.2): each episode's policy is evaluated
exactly on the model, so the curve has no Monte-Carlo noise from the returns themselves (the
learner's data are of course sampled). The environment and the learner draw from separate
streams seeded by (seed, 0) and (seed, 1): learners that would take the same actions do.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import numpy as np

from distalign.envs.finite import EpisodicMDP, features_for, optimal_values, policy_values
from distalign.errors import require
from distalign.lsvi.config import LSVIConfig
from distalign.lsvi.lsvi_ucb import LSVIUCB
from distalign.lsvi.sflsvi import SFLSVI
from distalign.lsvi.ucbvi import UCBVI, UniformRandom
from distalign.validation import check_memory, check_seed, is_int


def make_learner(mdp: EpisodicMDP, cfg: LSVIConfig, K: int):
    H, S, A = mdp.H, mdp.S, mdp.A
    if cfg.algo == "sf-lsvi":
        return SFLSVI(H, S, A, features_for(mdp, cfg.features), cfg)
    if cfg.algo in ("lsvi-ucb", "lsvi-egreedy"):
        return LSVIUCB(H, S, A, features_for(mdp, cfg.features), cfg, capacity=max(K, 1))
    if cfg.algo.startswith("ucbvi"):
        return UCBVI(H, S, A, K, cfg)
    return UniformRandom(H, S, A)


def estimate_bytes(mdp: EpisodicMDP, cfg: LSVIConfig, K: int) -> dict[str, int]:
    """Bytes :func:`run_learner` will allocate, by part, before it allocates anything (8-byte
    floats and ints throughout): the sampler's cumulative tables, the exact solvers' value
    arrays (optimal once, the policy's every episode), the learner's statistics and the
    per-episode outputs (regret, return, the H actions of each episode)."""
    H, S, A = mdp.H, mdp.S, mdp.A
    M = mdp.reward_probs.shape[-1]
    f = 8
    parts = {"sampler": f * (H * S * A * (S + M) + S),
             "solvers": f * 2 * 2 * (H * S * A + (H + 1) * S),
             "outputs": f * K * (2 + H)}
    own = mdp.features is not None and cfg.features in ("auto", "own")
    d = mdp.features.shape[-1] if own else S * A
    N = cfg.n_moments
    if cfg.algo == "sf-lsvi":
        groups = 1 if cfg.pooled else H
        learner = groups * (2 * d * d + (N + 1) * S * d) + S * A * d
        learner += (H + 1) * S * N + 2 * H * S * A + 2 * H * S  # one planning pass
    elif cfg.algo in ("lsvi-ucb", "lsvi-egreedy"):
        learner = H * (2 * d * d + max(K, 1) * (d + 2)) + S * A * d + 3 * H * S * A
    elif cfg.algo.startswith("ucbvi"):
        learner = H * S * A * (S + 1) + 4 * S * A * S
    else:
        learner = H * S * A
    parts["learner"] = f * learner
    return parts


def check_run(mdp: EpisodicMDP, cfg: LSVIConfig, K: int, seed: int,
              extra: Mapping[str, int] | None = None) -> None:
    """Refuse, in one line, a run that cannot be: a bad episode count or seed, or one whose
    memory estimate (:func:`estimate_bytes`, plus the caller's ``extra`` parts) exceeds what
    this machine has left."""
    require(is_int(K) and K >= 1, f"the number of episodes K must be an integer >= 1, got {K!r}")
    check_seed(seed)
    parts = {**estimate_bytes(mdp, cfg, K), **(extra or {})}
    check_memory(sum(parts.values()), f"this {cfg.algo} run (H={mdp.H}, S={mdp.S}, A={mdp.A}, "
                                      f"K={K})", parts)


def run_learner(mdp: EpisodicMDP, cfg: LSVIConfig, K: int, seed: int,
                on_episode: Callable[[int, object, np.ndarray], None] | None = None) -> dict:
    """Returns per-episode arrays ``regret`` (exact), ``return`` (sampled), ``actions`` (first
    action taken) plus the learner's counters and the wall time. ``on_episode(k, learner,
    policy)`` is called after planning, before the episode is played (for the moment study)."""
    check_run(mdp, cfg, K, seed)
    rng_env = np.random.default_rng([seed, 0])
    rng_agent = np.random.default_rng([seed, 1])
    learner = make_learner(mdp, cfg, K)
    sampler = mdp.sampler()
    v_star = optimal_values(mdp)[1][0]
    regret = np.empty(K)
    returns = np.empty(K)
    first_actions = np.empty((K, mdp.H), dtype=np.int64)
    t0 = time.perf_counter()
    for k in range(K):
        policy = learner.plan(rng_agent)
        if on_episode is not None:
            on_episode(k, learner, policy)
        states, actions, rewards = sampler.episode(policy, rng_env)
        v_pi = policy_values(mdp, policy)[1][0]
        regret[k] = v_star[states[0]] - v_pi[states[0]]
        returns[k] = rewards.sum()
        first_actions[k] = actions
        learner.observe(states, actions, rewards)
    return {"regret": regret, "return": returns, "actions": first_actions,
            "seconds": time.perf_counter() - t0, **learner.stats()}
