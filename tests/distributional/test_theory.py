"""Thm 3.2.3 / 3.2.4 on the exact N-Chain: perturbed distributional value iteration.

Numbers behind the thresholds (N = 50, gamma = 0.9, beta = 0.05, V_max = 136):

* power schedule, Alg. 1 as written (unconstrained), Delta_0 = 50, eps = 1e-3: decisions
  flip ~50 times in the first 100 iterations, and the mean is exact (error < 1e-9) from
  iteration 168-212 on (20 seeds). 400 iterations leave a wide margin.
* constant Delta = 50, unconstrained: every seed keeps flipping; over the last 100 of 500
  iterations the max error is 2.195, the mean 0.39-0.53, and 51-61% of the iterations have
  error > 0.1 (10 seeds).
* constrained (alpha_n = Delta_n / ((N - 1) V_max)): the realised gap is ~6e-4 Delta_n, so no
  decision ever flips and the iteration is exact after 3 sweeps, whatever the schedule.
"""

from __future__ import annotations

import numpy as np
import pytest

from distalign.distributional.theory import (
    distributional_value_iteration,
    midpoint_levels,
    perturbed_value_iteration,
    reward_quantiles,
    theorem_3_2_3_bound,
    value_bound,
)
from distalign.envs.nchain import (
    NChainSpec,
    optimal_actions,
    optimal_q,
    return_law,
)
from distalign.errors import UserError

GAMMA = 0.9
N = 50
SPEC = NChainSpec()


def _greedy_is_optimal(result) -> bool:
    mask = optimal_actions(SPEC, GAMMA)
    return bool(mask[np.arange(5), result.greedy_policy].all())


@pytest.mark.parametrize("seed", range(5))
def test_summable_schedule_alg1_converges_to_q_star(seed: int) -> None:
    """Assumption 3.2.2 holds (Delta_n = 50 n^-1.001): E Z^(n) -> Q* (Thm 3.2.3 / 3.2.4)."""
    r = perturbed_value_iteration(
        SPEC, GAMMA, N, 400, delta0=50.0, schedule="power", eps=1e-3, beta=0.05, seed=seed,
        constrain=False,
    )
    assert r.suboptimal[:100].sum() > 20  # the perturbation really did flip decisions early
    assert r.errors[:100].max() > 0.1
    assert r.errors[-100:].max() < 1e-6
    assert r.suboptimal[-100:].sum() == 0
    assert _greedy_is_optimal(r)


def test_fast_summable_schedule_converges_quickly() -> None:
    """eps = 1 (Delta_n = 50 / n^2): exact within ~13 sweeps (10 seeds checked)."""
    for seed in range(3):
        r = perturbed_value_iteration(
            SPEC, GAMMA, N, 60, delta0=50.0, eps=1.0, seed=seed, constrain=False
        )
        assert r.errors[-30:].max() < 1e-6 and _greedy_is_optimal(r)


@pytest.mark.parametrize("seed", range(5))
def test_constant_delta_does_not_converge(seed: int) -> None:
    """A fixed ambiguity set (sum Delta_n = inf) keeps picking suboptimal actions (Sec. 3.2.1)."""
    r = perturbed_value_iteration(
        SPEC, GAMMA, N, 500, delta0=50.0, schedule="constant", beta=0.05, seed=seed,
        constrain=False,
    )
    tail = r.errors[-100:]
    assert tail.max() > 0.1
    assert tail.mean() > 0.1
    assert np.mean(tail > 0.1) > 0.3
    assert r.suboptimal[-100:].sum() > 20
    # xi_n is even inside U_50 here (the gap is bounded by the spread of Z, ~4): it is the
    # non-summable schedule, not the ambiguity set, that breaks convergence
    assert np.all(r.gaps <= r.deltas)


def test_optimistic_direction_with_constant_delta_is_biased() -> None:
    """OPT (all weight on the top quantile, Sec. 3.3.3) is the one-sided tendency on risk:
    a deterministic, wrong fixed point."""
    r = perturbed_value_iteration(
        SPEC, GAMMA, N, 200, delta0=50.0, schedule="constant", sampler="opt", constrain=False
    )
    assert r.errors[-50:].min() > 1.0
    assert np.ptp(r.errors[-50:]) < 1e-12


@pytest.mark.parametrize("schedule", ["power", "constant", "sqrt_log"])
def test_constrained_xi_is_in_the_ambiguity_set(schedule: str) -> None:
    """alpha_n = Delta_n / ((N - 1) V_max) gives gap <= Delta_n at every iteration (Sec. 3.2.3)."""
    r = perturbed_value_iteration(
        SPEC, GAMMA, N, 300, delta0=500.0, schedule=schedule, seed=1, constrain=True
    )
    n = np.arange(1, 301)
    assert np.all(r.gaps <= r.deltas + 1e-12)
    assert np.all(r.gaps[1:] > 0)  # the perturbation is not trivially zero (Z^(0) = 0 is)
    assert np.allclose(r.alphas, r.deltas / ((N - 1) * r.v_max))
    if schedule == "power":
        assert np.allclose(r.deltas, 500.0 * n ** -(1.001))
    assert r.errors[-1] < 1e-12 and _greedy_is_optimal(r)


def test_theorem_3_2_3_bound_holds_and_matches_hand_computation() -> None:
    g, v = 0.5, 3.0
    d = np.array([0.4, 0.2, 0.1])
    t1 = 2 * v + 2 * g * (d[1] + d[0])
    t2 = 2 * g * v + 2 * (g * (d[2] + d[1]) + g**2 * (d[1] + d[0]))
    assert theorem_3_2_3_bound(d, g, v) == pytest.approx([t1 + t2, t2])
    # on a constrained run (the theorem's hypothesis), the bound holds at every iteration;
    # the Delta sequence runs 5x past the run so the truncation leaves out only tiny terms
    iters = 100
    r = perturbed_value_iteration(SPEC, GAMMA, N, iters, 50.0, constrain=True, seed=0)
    n_all = np.arange(1, 5 * iters + 2, dtype=np.float64)
    bound = theorem_3_2_3_bound(50.0 * n_all ** -(1.001), GAMMA, r.v_max)
    assert np.all(r.errors <= bound[:iters])


def test_delta_zero_is_plain_distributional_value_iteration() -> None:
    """xi = 1 recovers the standard operator T (Sec. 3.2.1); its fixed point's mean is Q*."""
    r = perturbed_value_iteration(SPEC, GAMMA, N, 12, delta0=0.0, seed=3)
    z = distributional_value_iteration(SPEC, GAMMA, N, 12)
    assert np.array_equal(r.z, z)
    # the first sweeps act greedily on a Z^(n-1) that has not propagated yet (Z^(0) = 0
    # ties, argmax -> LEFT, suboptimal in s3); afterwards no decision is ever wrong
    assert np.all(r.gaps == 0.0) and np.all(r.suboptimal[3:] == 0)
    assert np.abs(r.mean - optimal_q(SPEC, GAMMA)).max() < 1e-12
    assert r.errors[-1] < 1e-12
    # and Z itself is the quantile (midpoint) projection of the exact law Z*(s, a)
    tau = midpoint_levels(N)
    for s in range(5):
        for a in range(6):
            law = return_law(SPEC, GAMMA, s, a)
            assert np.allclose(z[s, a], law.ppf(tau), rtol=0, atol=1e-10)


@pytest.mark.parametrize("n_quantiles", [2, 3, 51])
def test_projection_keeps_the_mean_for_any_n(n_quantiles: int) -> None:
    """The N-Chain's reward laws are symmetric, so their midpoint quantiles keep the mean;
    for odd N the middle level 1/2 falls in the flat gap of the mixture, where F^-1 = 9."""
    q = reward_quantiles(SPEC, n_quantiles)
    assert q[0].mean() == pytest.approx(10.0, abs=1e-12)
    assert q[1].mean() == pytest.approx(9.0, abs=1e-12)
    z = distributional_value_iteration(SPEC, GAMMA, n_quantiles, 10)
    assert np.abs(z.mean(-1) - optimal_q(SPEC, GAMMA)).max() < 1e-12


def test_value_bound_and_validation() -> None:
    assert value_bound(SPEC, GAMMA, N) == pytest.approx((13.0 + 0.6) / 0.1)
    for kwargs in (
        dict(schedule="linear"),
        dict(sampler="greedy"),
        dict(delta0=-1.0),
        dict(n_quantiles=1),
        dict(n_iters=0),
        dict(gamma=1.0),
    ):
        args = dict(
            spec=SPEC, gamma=GAMMA, n_quantiles=N, n_iters=5, delta0=1.0, schedule="power"
        )
        args.update(kwargs)
        with pytest.raises(UserError):
            perturbed_value_iteration(**args)
    with pytest.raises(UserError):
        perturbed_value_iteration(SPEC, GAMMA, N, 5, 1.0, z0=np.zeros((5, 6, 3)))
