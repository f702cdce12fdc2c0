"""Chapter 4's learners on exact episodic MDPs: ``SFLSVI``, ``LSVIUCB``, ``UCBVI``.

>>> mdp = make_mdp("riverswim", 10, np.random.default_rng(0), S=6)   # doctest: +SKIP
>>> result = SFLSVI(n_moments=3, bonus=2.0).run(mdp, episodes=200)    # doctest: +SKIP
>>> result.cum_regret[-1], result.moments[mdp_start]                  # doctest: +SKIP

``run`` plays K episodes with :func:`distalign.lsvi.runner.run_learner`: each episode's
policy is evaluated exactly on the model, so the regret Reg(K) = sum_k V*_1 - V^{pi^k}_1
(§4.2) carries no Monte-Carlo noise from the returns. For SF-LSVI the result also holds the
learner's moment estimates psi(eta^pi_1(s)) of its last policy (Alg. 3's N regressions, no
bonus) beside the exact moments of that policy's return (``envs.finite.return_moments``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from distalign.errors import require
from distalign.lsvi.config import ALGORITHMS, LSVIConfig
from distalign.validation import check_seed


@dataclass
class LSVIResult:
    """What :meth:`LSVILearner.run` returns. Arrays are per episode k = 1..K."""

    regret: np.ndarray  # (K,) V*_1(s_1^k) - V^{pi^k}_1(s_1^k), exact
    cum_regret: np.ndarray  # (K,) Reg(k)
    returns: np.ndarray  # (K,) sampled undiscounted returns
    actions: np.ndarray  # (K, H) the actions of each episode
    policy: np.ndarray  # the last episode's policy: (H, S) actions or (H, S, A) probabilities
    moments: np.ndarray | None  # (S, N) E[Z^n] of the last policy at h = 1, estimated (SF-LSVI)
    exact_moments: np.ndarray | None  # (S, N) the same moments, exactly
    stats: dict[str, Any]  # the learner's counters (SF-LSVI: moment vectors projected)
    seconds: float


class LSVILearner:
    """A chapter-4 learner with its :class:`~distalign.lsvi.config.LSVIConfig` (keyword
    overrides of its fields); the subclasses fix the family."""

    ALGOS: tuple[str, ...] = tuple(ALGORITHMS)
    DEFAULT_ALGO = "sf-lsvi"

    def __init__(self, config: LSVIConfig | None = None, *, seed: int = 0, **overrides: Any
                 ) -> None:
        import dataclasses

        fields = {f.name for f in dataclasses.fields(LSVIConfig)}
        unknown = sorted(set(overrides) - fields)
        require(not unknown, f"unknown LSVIConfig field {(unknown or [''])[0]!r}")
        if config is None:
            config = LSVIConfig(**{"algo": self.DEFAULT_ALGO, **overrides})
        else:
            require(isinstance(config, LSVIConfig), f"config must be an LSVIConfig, got "
                                                    f"{type(config).__name__}")
            config = config.replace(**overrides) if overrides else config
        require(config.algo in self.ALGOS, f"{type(self).__name__} runs "
                                           f"{', '.join(self.ALGOS)}, not {config.algo!r}")
        self.config = config
        self.seed = check_seed(seed)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(algo={self.config.algo!r}, seed={self.seed})"

    def run(self, mdp: Any, episodes: int) -> LSVIResult:
        """Play ``episodes`` episodes on the :class:`~distalign.envs.finite.EpisodicMDP`
        ``mdp`` from a fresh learner; the interaction's randomness comes from ``seed``."""
        from distalign.envs.finite import EpisodicMDP, return_moments
        from distalign.lsvi.runner import run_learner

        require(isinstance(mdp, EpisodicMDP), "mdp must be an EpisodicMDP (see "
                                              "distalign.envs.finite.make_mdp)")
        last: dict[str, Any] = {}

        def keep(k: int, learner: Any, policy: np.ndarray) -> None:
            last["learner"], last["policy"] = learner, policy

        r = run_learner(mdp, self.config, episodes, self.seed, on_episode=keep)
        policy, learner = last["policy"], last["learner"]
        moments = exact = None
        if hasattr(learner, "policy_moments") and policy.ndim == 2:
            # psi -> raw moments E[Z^n] (psi_n = E[Z^n] / H^(n-1) when normalized, Sec. 4.4)
            moments = learner.policy_moments(policy) * learner.scale[1:]
            exact = return_moments(mdp, policy, self.config.n_moments)[1][0, :, 1:]
        stats = {k: v for k, v in r.items()
                 if k not in ("regret", "return", "actions", "seconds")}
        return LSVIResult(regret=r["regret"], cum_regret=np.cumsum(r["regret"]),
                          returns=r["return"], actions=r["actions"], policy=policy,
                          moments=moments, exact_moments=exact, stats=stats,
                          seconds=float(r["seconds"]))


class SFLSVI(LSVILearner):
    """SF-LSVI (Alg. 3/5): N normalized-moment ridge regressions, width bonus on the first."""

    ALGOS, DEFAULT_ALGO = ("sf-lsvi",), "sf-lsvi"


class LSVIUCB(LSVILearner):
    """LSVI-UCB (Jin et al. 2020) and, with ``algo="lsvi-egreedy"``, epsilon-greedy LSVI."""

    ALGOS, DEFAULT_ALGO = ("lsvi-ucb", "lsvi-egreedy"), "lsvi-ucb"


class UCBVI(LSVILearner):
    """UCBVI (Azar et al. 2017): Hoeffding bonus, or ``algo="ucbvi-bernstein"``."""

    ALGOS, DEFAULT_ALGO = ("ucbvi-hoeffding", "ucbvi-bernstein"), "ucbvi-hoeffding"


__all__ = ["LSVILearner", "LSVIResult", "LSVIUCB", "SFLSVI", "UCBVI"]
