"""The biased behaviour policy: an exact Gaussian label around a systematically wrong mean."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from distalign.envs.metaworld import (  # noqa: E402
    BiasedExpert,
    ExpertPolicy,
    NoisyExpert,
    make_behaviour,
    make_env,
    success_rate,
)
from distalign.errors import UserError  # noqa: E402


def test_biased_mean_is_the_expert_on_displaced_positions():
    env = make_env("button-press", seed=0)
    obs, _ = env.reset()
    expert = ExpertPolicy("button-press")
    for _ in range(60):  # near the button, where the controller is no longer saturated
        obs, *_ = env.step(expert.mean(obs))
    pol = BiasedExpert("button-press", 0.3, 0.1, offset="fixed")
    shifted = obs.copy()
    shifted[4:7] += 0.1 * pol.direction
    shifted[-3:] += 0.1 * pol.direction
    assert np.allclose(pol.mean(obs), ExpertPolicy("button-press").mean(shifted))
    assert not np.allclose(pol.mean(obs), ExpertPolicy("button-press").mean(obs))
    a, mu, log_std = pol.act(obs, np.random.default_rng(0))
    assert np.allclose(mu, pol.mean(obs)) and np.allclose(log_std, np.log(0.3))
    zero = BiasedExpert("button-press", 0.3, 0.0)  # goal offset, b = 0
    assert np.allclose(zero.mean(obs), NoisyExpert("button-press", 0.3).mean(obs))


@pytest.mark.parametrize("kind", ["biased", "goal-biased"])
def test_a_large_displacement_breaks_the_task_while_the_expert_succeeds(kind):
    ok = success_rate("button-press", make_behaviour("button-press", kind, 0.0), 3, 0)
    bad = success_rate("button-press", make_behaviour("button-press", kind, 0.3), 3, 0)
    assert ok == 1.0 and bad < ok
    with pytest.raises(UserError, match="behaviour"):
        make_behaviour("button-press", "greedy", 0.1)
    with pytest.raises(UserError, match="offset"):
        BiasedExpert("button-press", 0.3, 0.1, offset="sometimes")


def test_goal_displacement_is_a_fixed_smooth_function_of_the_observed_goal():
    """The goal-biased mean is a function of the state alone (what BC can recover): episode
    draws change nothing, goals redrawn at reset move it, each axis is bounded by b, and it
    is the sin field of the docstring."""
    pol = make_behaviour("button-press", "goal-biased", 0.1)
    env = make_env("button-press", seed=3)
    goals, offsets = [], []
    for i in range(6):
        obs, _ = env.reset()
        pol.begin_episode(np.random.default_rng(i))
        d = pol.displacement(obs)
        assert np.all(np.abs(d) <= 0.1 + 1e-12)
        assert np.allclose(d, 0.1 * np.sin(pol.field_w @ obs[-3:] + pol.field_c))
        first = pol.mean(obs)
        pol.begin_episode(np.random.default_rng(99))
        assert np.array_equal(first, pol.mean(obs))
        goals.append(obs[-3:].copy())
        offsets.append(d)
    assert len({tuple(np.round(g, 6)) for g in goals}) == 6
    assert np.ptp(np.array(offsets), axis=0).max() > 0.02


def test_per_episode_displacement_is_bounded_and_redrawn():
    pol = make_behaviour("button-press", "biased", 0.1)
    rng = np.random.default_rng(0)
    offsets = []
    for _ in range(50):
        pol.begin_episode(rng)
        offsets.append(pol._offset.copy())
    norms = np.linalg.norm(offsets, axis=1)
    assert norms.max() <= 0.2 + 1e-12 and len({tuple(o) for o in offsets}) == 50
    assert 0.07 < norms.mean() < 0.13  # U[0, 2b] has mean b


def test_calibration_searches_each_behaviours_own_range():
    """b is searched in metres (PARAM_BOUNDS), not on the noise scale's [0.05, 4]."""
    from distalign.envs.metaworld import PARAM_BOUNDS, calibrate

    cal = calibrate("button-press", targets=(0.5,), episodes=1, iterations=0,
                    behaviour="goal-biased")
    assert cal[0.5].sigma in PARAM_BOUNDS["goal-biased"]
