"""The chapter-4 front door: ``run`` returns the exact regret and the moment estimates."""

from __future__ import annotations

import numpy as np

from distalign import LSVIUCB, SFLSVI, UCBVI, LSVIConfig, make_mdp
from distalign.envs.finite import return_moments
from distalign.lsvi.runner import run_learner


def test_sflsvi_run_on_a_tiny_mdp():
    mdp = make_mdp("riverswim", 4, np.random.default_rng(0), S=3)
    r = SFLSVI(n_moments=3, bonus=1.0, seed=5).run(mdp, 30)
    # the engine's own run, unchanged
    ref = run_learner(mdp, LSVIConfig(algo="sf-lsvi", n_moments=3, bonus=1.0), 30, 5)
    np.testing.assert_array_equal(r.regret, ref["regret"])
    assert r.regret.min() >= -1e-12 and np.all(np.diff(r.cum_regret) >= -1e-12)
    # moments of the last policy's return at h = 1: estimated and exact, E[Z^n] for n = 1..3
    assert r.moments.shape == r.exact_moments.shape == (mdp.S, 3)
    np.testing.assert_allclose(r.exact_moments, return_moments(mdp, r.policy, 3)[1][0, :, 1:])
    assert np.all((r.moments[:, 0] >= -1e-9) & (r.moments[:, 0] <= mdp.H + 1e-9))


def test_sflsvi_with_one_moment_is_lsvi_ucb():
    """N = 1 reduces Alg. 3 to LSVI-UCB, which is coded separately: the same actions."""
    mdp = make_mdp("random", 3, np.random.default_rng(1), S=4, A=2)
    a = SFLSVI(n_moments=1, bonus=0.5).run(mdp, 25)
    b = LSVIUCB(bonus=0.5).run(mdp, 25)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert b.moments is None
    c = UCBVI(algo="ucbvi-bernstein").run(mdp, 10)
    assert c.cum_regret.shape == (10,)
