"""Chapter 4, part 2: SF-LSVI (Alg. 3/5) and the regret baselines LSVI-UCB, epsilon-greedy
LSVI, UCBVI (Hoeffding / Bernstein) and uniform random, on episodic finite MDPs.

Every learner exposes ``plan(rng) -> policy`` (the whole (H, S) or (H, S, A) policy of the
episode, so its value can be computed exactly) and ``observe(states, actions, rewards)``;
:func:`distalign.lsvi.runner.run_learner` plays K episodes and accounts the exact regret.
"""

from distalign.lsvi.config import ALGORITHMS, LSVIConfig
from distalign.lsvi.runner import make_learner, run_learner

__all__ = ["ALGORITHMS", "LSVIConfig", "make_learner", "run_learner"]
