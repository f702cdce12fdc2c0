"""The stochastic N-Chain (Fig. 3.4 / Sec. 3.3.1) and its exact ground truth."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from scipy import integrate, stats

import distalign.envs  # noqa: F401  (registers distalign/NChain-v0)
from distalign.envs.nchain import (
    ENV_ID,
    LEFT,
    NEXT_STATE,
    REWARD_SETTINGS,
    RIGHT,
    GaussianMixture,
    NChainEnv,
    NChainSpec,
    NChainVectorEnv,
    end_reward_law,
    optimal_actions,
    optimal_policy,
    optimal_q,
    register_envs,
    return_law,
    w2_quantiles_to_law,
)
from distalign.errors import UserError

GAMMA = 0.9


def _rollout(env: NChainEnv, actions: list[int]):
    out = []
    for a in actions:
        out.append(env.step(a))
    return out


# ---------------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("state", [1, 2, 3])
@pytest.mark.parametrize("action", range(6))
def test_interior_transitions(state: int, action: int) -> None:
    env = NChainEnv()
    env.reset(seed=0)
    env._state = state  # place the agent directly: each (s, a) is checked in isolation
    obs, reward, terminated, truncated, info = env.step(action)
    expected = state - 1 if action == LEFT else state + 1 if action == RIGHT else state
    assert obs == expected == NEXT_STATE[state, action]
    assert reward == 0.0 and not terminated and not truncated and info == {}


@pytest.mark.parametrize("end", [0, 4])
@pytest.mark.parametrize("action", range(6))
def test_any_action_in_an_end_state_pays_and_terminates(end: int, action: int) -> None:
    env = NChainEnv()
    env.reset(seed=1)
    env._state = end
    obs, reward, terminated, truncated, _ = env.step(action)
    assert terminated and not truncated and obs == end
    assert reward != 0.0
    with pytest.raises(UserError):
        env.step(0)  # the episode is over


def test_optimal_episode_is_left_left_then_reward() -> None:
    env = NChainEnv()
    obs, info = env.reset(seed=3)
    assert obs == 2 and info == {}
    (o1, r1, t1, _, _), (o2, r2, t2, _, _), (o3, r3, t3, _, _) = _rollout(env, [0, 0, 5])
    assert (o1, o2, o3) == (1, 0, 0)
    assert r1 == r2 == 0.0 and not t1 and not t2 and t3
    assert abs(r3 - 10.0) < 1.0


def test_truncation_at_max_steps() -> None:
    env = NChainEnv(max_steps=4)
    env.reset(seed=0)
    results = _rollout(env, [2, 3, 4, 5])
    assert [r[3] for r in results] == [False, False, False, True]
    assert not any(r[2] for r in results) and results[-1][0] == 2
    # termination wins over truncation when both fall on the same step
    env = NChainEnv(max_steps=3)
    env.reset(seed=0)
    *_, last = _rollout(env, [0, 0, 0])
    assert last[2] and not last[3]


def test_bad_actions_and_step_before_reset() -> None:
    env = NChainEnv()
    with pytest.raises(UserError):
        env.step(0)
    env.reset(seed=0)
    for bad in (-1, 6, 1.0, True):
        with pytest.raises(UserError):
            env.step(bad)


# ---------------------------------------------------------------------------------------------
# rewards, Monte Carlo against the exact laws (5 standard errors)
# ---------------------------------------------------------------------------------------------


def _end_rewards(state: int, n: int, spec: NChainSpec, seed: int) -> np.ndarray:
    venv = NChainVectorEnv.from_spec(spec, n, seed=seed)
    venv.reset()
    venv.states[:] = state
    _, rewards, terminated, _, _ = venv.step(np.zeros(n, dtype=np.int64))
    assert terminated.all()
    return rewards


@pytest.mark.parametrize("state", [0, 4])
@pytest.mark.parametrize("modes", [(5.0, 13.0), (1.0, 17.0)])
def test_end_reward_moments_match_the_law(state: int, modes: tuple[float, float]) -> None:
    spec = NChainSpec(right_modes=modes)
    n = 40_000
    r = _end_rewards(state, n, spec, seed=11)
    law = end_reward_law(spec, state)
    se_mean = math.sqrt(law.var() / n)
    assert abs(r.mean() - law.mean()) < 5 * se_mean
    c = r - r.mean()
    se_var = math.sqrt((np.mean(c**4) - np.mean(c**2) ** 2) / n)
    assert abs(r.var() - law.var()) < 5 * se_var
    # the whole law, not only two moments (fixed seed, so this is deterministic)
    assert stats.kstest(r, lambda x: law.cdf(x)).pvalue > 1e-3


def test_right_reward_is_bimodal_half_half() -> None:
    r = _end_rewards(4, 40_000, NChainSpec(), seed=5)
    frac_low = np.mean(r < 9.0)
    assert abs(frac_low - 0.5) < 5 * math.sqrt(0.25 / r.size)
    assert np.all(np.abs(r - 9.0) > 3.0)  # no mass near the mean: 4 sd of 0.1 from each mode


def test_monte_carlo_return_of_always_left_matches_return_law() -> None:
    spec = NChainSpec()
    n = 20_000
    venv = NChainVectorEnv.from_spec(spec, n, seed=2)
    venv.reset()
    g = np.zeros(n)
    for t in range(3):
        _, r, term, trunc, _ = venv.step(np.full(n, LEFT))
        g += GAMMA**t * r
        assert term.all() == (t == 2) and not trunc.any()
    law = return_law(spec, GAMMA, 2, LEFT)
    assert law.mean() == pytest.approx(8.1) and law.std() == pytest.approx(0.081)
    assert abs(g.mean() - law.mean()) < 5 * law.std() / math.sqrt(n)
    assert abs(g.std() - law.std()) < 5 * law.std() / math.sqrt(2 * n)


# ---------------------------------------------------------------------------------------------
# vector env
# ---------------------------------------------------------------------------------------------


def test_vector_env_reproduces_the_single_env_draw_for_draw() -> None:
    spec = NChainSpec(right_modes=(3.0, 15.0), max_steps=7)
    single = NChainEnv(spec)
    venv = NChainVectorEnv([spec], seed=123)
    obs, _ = single.reset(seed=123)
    vobs, _ = venv.reset()
    rng = np.random.default_rng(0)
    ended_count = 0
    for _ in range(400):
        a = int(rng.integers(6))
        o, r, te, tr, _ = single.step(a)
        vo, vr, vte, vtr, vinfo = venv.step(np.array([a]))
        assert (r, te, tr) == (vr[0], vte[0], vtr[0])
        if te or tr:
            ended_count += 1
            assert vinfo["_final_obs"][0] and vinfo["final_obs"][0] == o
            o, _ = single.reset()
            assert vo[0] == o == 2
        else:
            assert vo[0] == o and "final_obs" not in vinfo
    assert ended_count > 10


def test_each_chain_draws_from_its_own_seed_whatever_the_others_do() -> None:
    """Chain r of a vector env seeded [s_0, ..., s_R-1] is NChainEnv reset with s_r, draw for
    draw, while the other chains take other actions (and end their episodes at other times);
    an int seed s means s + r for chain r (gymnasium's vector convention)."""
    spec = NChainSpec(right_modes=(3.0, 15.0), max_steps=7)
    single = NChainEnv(spec)
    single.reset(seed=123)
    venv = NChainVectorEnv([NChainSpec(), spec, NChainSpec(left_mean=2.0)], seed=[5, 123, 9])
    venv.reset()
    same = NChainVectorEnv([spec] * 3, seed=121)  # chain 2 is seed 123
    same.reset()
    rng = np.random.default_rng(1)
    paid = 0
    for _ in range(400):
        a = rng.integers(6, size=3)
        r, te, tr = single.step(int(a[1]))[1:4]
        vr, vte, vtr = venv.step(a)[1:4]
        assert (r, te, tr) == (vr[1], vte[1], vtr[1])
        assert same.step(np.array([a[2], a[0], a[1]]))[1][2] == r
        paid += r != 0.0
        if te or tr:
            single.reset()
    assert paid > 10


def test_vector_env_seed_validation_and_reseeding() -> None:
    with pytest.raises(UserError, match="one per chain"):
        NChainVectorEnv([NChainSpec()] * 2, seed=[1, 2, 3])
    with pytest.raises(UserError, match="one per chain"):
        NChainVectorEnv([NChainSpec()] * 2, seed=[1, True])
    venv = NChainVectorEnv([NChainSpec()] * 2, seed=[4, 4])

    def end_rewards(env: NChainVectorEnv) -> np.ndarray:
        env.states[:] = 4
        return env.step(np.zeros(2, dtype=np.int64))[1]

    first = end_rewards(venv)
    assert first[0] == first[1]  # the same seed: the same stream
    venv.reset(seed=[4, 7])
    again = end_rewards(venv)
    assert again[0] == first[0] and again[1] != first[1]


def test_vector_env_same_step_autoreset_semantics() -> None:
    specs = [NChainSpec(), NChainSpec(right_modes=(8.0, 10.0)), NChainSpec(max_steps=2)]
    venv = NChainVectorEnv(specs, seed=0)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert venv.observation_space.shape == (3,) and venv.action_space.shape == (3,)
    obs, _ = venv.reset()
    assert obs.tolist() == [2, 2, 2]
    obs, r, te, tr, info = venv.step(np.array([1, 1, 2]))
    assert obs.tolist() == [3, 3, 2] and not te.any() and not tr.any() and info == {}
    obs, r, te, tr, info = venv.step(np.array([1, 1, 0]))
    # chains 0, 1 reach s4 (no reward yet); chain 2 hits its cap after moving to s1
    assert te.tolist() == [False, False, False] and tr.tolist() == [False, False, True]
    assert obs.tolist() == [4, 4, 2]
    assert info["_final_obs"].tolist() == [False, False, True]
    assert info["final_obs"].tolist() == [4, 4, 1] and info["final_obs"].dtype.kind == "i"
    assert info["_final_info"].tolist() == [False, False, True]
    obs, r, te, tr, info = venv.step(np.array([3, 0, 0]))
    assert te.tolist() == [True, True, False] and obs.tolist() == [2, 2, 1]
    assert info["final_obs"].tolist() == [4, 4, 1]
    assert abs(r[0] - 5.0) < 1 or abs(r[0] - 13.0) < 1
    assert abs(r[1] - 8.0) < 1 or abs(r[1] - 10.0) < 1
    assert venv.states.tolist() == [2, 2, 1] and venv.steps.tolist() == [0, 0, 1]


def test_vector_env_validation() -> None:
    with pytest.raises(UserError):
        NChainVectorEnv([])
    venv = NChainVectorEnv.from_spec(NChainSpec(), 2, seed=0)
    venv.reset()
    with pytest.raises(UserError):
        venv.step(np.array([0, 6]))
    with pytest.raises(UserError):
        venv.step(np.array([0]))


def test_vector_env_reset_seed_is_reproducible() -> None:
    venv = NChainVectorEnv.from_spec(NChainSpec(), 8, seed=0)

    def run() -> np.ndarray:
        venv.reset(seed=42)
        total = np.zeros(8)
        for _ in range(3):
            total += venv.step(np.zeros(8, dtype=np.int64))[1]
        return total

    assert np.array_equal(run(), run())


# ---------------------------------------------------------------------------------------------
# exact Q*, optimal actions and return laws
# ---------------------------------------------------------------------------------------------


def test_optimal_q_by_hand() -> None:
    q = optimal_q(NChainSpec(), GAMMA)
    assert q[2, LEFT] == pytest.approx(8.1, abs=1e-12)
    assert q[2, RIGHT] == pytest.approx(7.29, abs=1e-12)
    assert q[1, LEFT] == pytest.approx(9.0, abs=1e-12)
    assert q[3, RIGHT] == pytest.approx(8.1, abs=1e-12)  # gamma * 9 > gamma * V*(s2) = 7.29
    assert q[3, LEFT] == pytest.approx(7.29, abs=1e-12)
    assert q[2, 2:] == pytest.approx([7.29] * 4, abs=1e-12)  # no-op: gamma V*(s2)
    assert np.allclose(q[0], 10.0) and np.allclose(q[4], 9.0)
    mask = optimal_actions(NChainSpec(), GAMMA)
    assert mask[0].all() and mask[4].all()
    for s, a in ((1, LEFT), (2, LEFT), (3, RIGHT)):
        assert mask[s].tolist() == [i == a for i in range(6)]
    assert optimal_policy(NChainSpec(), GAMMA).tolist() == [0, 0, 0, 1, 0]


def test_optimal_q_satisfies_the_bellman_optimality_equation() -> None:
    for modes in REWARD_SETTINGS:
        spec = NChainSpec(right_modes=modes)
        for gamma in (0.5, 0.9, 0.99):
            q = optimal_q(spec, gamma)
            v = q.max(axis=1)
            for s in (1, 2, 3):
                for a in range(6):
                    assert q[s, a] == pytest.approx(gamma * v[NEXT_STATE[s, a]], abs=1e-12)
            assert mask_ok(spec, gamma)


def mask_ok(spec: NChainSpec, gamma: float) -> bool:
    # with gamma < 1 and mean 9 < 10, the left end is always preferred from s1, s2
    mask = optimal_actions(spec, gamma)
    return bool(mask[1, LEFT] and mask[2, LEFT])


def test_return_laws_of_fig_3_5() -> None:
    spec = NChainSpec()
    left = return_law(spec, GAMMA, 2, LEFT)
    assert left.weights == (1.0,)
    assert left.means[0] == pytest.approx(8.1) and left.stds[0] == pytest.approx(0.081)
    right = return_law(spec, GAMMA, 2, RIGHT)
    assert right.weights == (0.5, 0.5)
    assert right.means == pytest.approx((0.81 * 5, 0.81 * 13))
    assert right.stds == pytest.approx((0.081, 0.081))
    q = optimal_q(spec, GAMMA)
    for s in range(5):
        for a in range(6):
            assert return_law(spec, GAMMA, s, a).mean() == pytest.approx(q[s, a], abs=1e-12)
    with pytest.raises(UserError):  # both ends negative: staying forever (Z* = 0) is optimal
        return_law(NChainSpec(left_mean=-1.0, right_modes=(-2.0, -1.0)), GAMMA, 2, LEFT)


def test_gaussian_mixture_basics() -> None:
    law = GaussianMixture((0.5, 0.5), (5.0, 13.0), (0.1, 0.1))
    assert law.mean() == pytest.approx(9.0) and law.var() == pytest.approx(16.01)
    u = np.array([1e-6, 0.01, 0.2, 0.4999, 0.5001, 0.8, 0.99, 1 - 1e-6])
    assert np.allclose(law.cdf(law.ppf(u)), u, rtol=0, atol=1e-12)
    assert law.ppf(0.0) == -np.inf and law.ppf(1.0) == np.inf
    assert integrate.quad(law.pdf, -5, 25, points=[5, 13])[0] == pytest.approx(1.0)
    s = law.scaled(-2.0)
    assert s.mean() == pytest.approx(-18.0) and s.var() == pytest.approx(4 * 16.01)
    g = GaussianMixture.normal(1.0, 2.0)
    assert g.ppf(stats.norm.cdf(0.7)) == pytest.approx(1.0 + 2.0 * 0.7)
    assert g.pdf(1.0) == pytest.approx(stats.norm.pdf(0, scale=2.0))
    for bad in (
        dict(weights=(0.5, 0.6), means=(0, 1), stds=(1, 1)),
        dict(weights=(1.0,), means=(0,), stds=(0.0,)),
        dict(weights=(0.5, 0.5), means=(0,), stds=(1, 1)),
    ):
        with pytest.raises(UserError):
            GaussianMixture(**bad)
    with pytest.raises(UserError):
        law.ppf(1.5)
    with pytest.raises(UserError):
        law.scaled(0.0)


# ---------------------------------------------------------------------------------------------
# W2 (Fig. 3.7's metric)
# ---------------------------------------------------------------------------------------------


def _midpoints(n: int) -> np.ndarray:
    return (2 * np.arange(1, n + 1) - 1) / (2 * n)


def test_w2_hand_checkable_cases() -> None:
    law = GaussianMixture.normal(8.1, 0.081)
    # one atom at the mean: W2^2 = Var
    assert w2_quantiles_to_law(np.array([8.1]), law) == pytest.approx(0.081, rel=1e-12)
    # one atom at c: W2^2 = Var + (c - mu)^2
    assert w2_quantiles_to_law(np.array([9.1]), law) == pytest.approx(
        math.sqrt(0.081**2 + 1.0), rel=1e-12
    )
    # the W2-optimal N-atom approximation puts theta_i at the cell means mu_i, and
    # W2^2(shifted by c) = W2^2(cell means) + c^2 (the cross term integrates to 0 per cell)
    n = 50
    edges = 8.1 + 0.081 * stats.norm.ppf(np.arange(n + 1) / n)
    inner_pdf = stats.norm.pdf(stats.norm.ppf(np.arange(1, n) / n))
    pdf_edges = np.concatenate([[0.0], inner_pdf, [0.0]])
    cell_means = 8.1 + 0.081 * n * (pdf_edges[:-1] - pdf_edges[1:])
    assert np.all((cell_means > edges[:-1]) & (cell_means < edges[1:]))
    w_opt = w2_quantiles_to_law(cell_means, law)
    # its square is Var minus the variance of the cell means (law of total variance)
    assert w_opt**2 == pytest.approx(0.081**2 - np.mean((cell_means - 8.1) ** 2), rel=1e-9)
    assert w_opt < 0.081 * 0.1  # small: 50 atoms (the two tail cells dominate)
    # the quantile midpoints F^-1(tau_hat_i) (QR's fixed point) are close to, but no better
    # than, the cell means, which minimise W2 among N-atom quantile distributions
    w_mid = w2_quantiles_to_law(law.ppf(_midpoints(n)), law)
    assert w_opt < w_mid < 0.081 * 0.1
    for c in (0.3, -1.0):
        w_shift = w2_quantiles_to_law(cell_means + c, law)
        assert w_shift**2 == pytest.approx(w_opt**2 + c**2, rel=1e-10)
    # a Dirac distribution is compared by order statistics: unsorted input gives the same
    rng = np.random.default_rng(0)
    theta = rng.normal(8.1, 0.1, 20)
    assert w2_quantiles_to_law(theta, law) == w2_quantiles_to_law(np.sort(theta), law)


@pytest.mark.parametrize("n", [1, 3, 40])
def test_w2_gaussian_closed_form_vs_quadrature(n: int) -> None:
    law = GaussianMixture.normal(8.1, 0.081)
    rng = np.random.default_rng(n)
    theta = np.sort(law.ppf(_midpoints(n)) + rng.normal(0, 0.03, n))
    total = 0.0
    for i in range(n):  # u-space, the definition
        val, _ = integrate.quad(
            lambda u, t=theta[i]: (t - 8.1 - 0.081 * stats.norm.ppf(u)) ** 2,
            i / n, (i + 1) / n, limit=200,
        )
        total += val
    assert w2_quantiles_to_law(theta, law) == pytest.approx(math.sqrt(total), rel=1e-7)


MIDPOINT_POINTS = 200_000


@pytest.fixture(scope="module")
def right_law_quantile_grid() -> tuple[np.ndarray, np.ndarray]:
    """u-space midpoint grid and F^-1 on it for Z*(s2, right), computed once (~1 s)."""
    law = return_law(NChainSpec(), GAMMA, 2, RIGHT)
    u = (np.arange(MIDPOINT_POINTS) + 0.5) / MIDPOINT_POINTS
    return u, law.ppf(u)


@pytest.mark.parametrize("n", [1, 4, 30])
def test_w2_mixture_vs_numerical_integration(n: int, right_law_quantile_grid) -> None:
    law = return_law(NChainSpec(), GAMMA, 2, RIGHT)
    rng = np.random.default_rng(n)
    theta = np.sort(np.atleast_1d(law.ppf(_midpoints(n))) + rng.normal(0, 0.05, n))
    exact = w2_quantiles_to_law(theta, law)
    # (a) x-space quadrature cell by cell: checks the closed-form partial moments
    edges = np.concatenate([[-np.inf], np.atleast_1d(law.ppf(np.arange(1, n) / n)), [np.inf]])
    total = 0.0
    for i in range(n):
        lo, hi = edges[i], edges[i + 1]
        pts = [m for m in law.means if lo < m < hi]
        val, _ = integrate.quad(
            lambda x, t=theta[i]: (t - x) ** 2 * law.pdf(x), lo, hi, limit=200,
            **({"points": pts} if pts and np.isfinite(lo) and np.isfinite(hi) else {}),
        )
        total += val
    assert exact == pytest.approx(math.sqrt(total), rel=1e-6)
    # (b) u-space midpoint rule on 200k points, independent of the breakpoints; its error
    # comes from the log-singular end cells and is ~1e-4 relative at this resolution
    u, q = right_law_quantile_grid
    cell = np.minimum((u * n).astype(int), n - 1)
    midpoint = math.sqrt(np.mean((theta[cell] - q) ** 2))
    assert exact == pytest.approx(midpoint, rel=1e-3)


def test_w2_validation() -> None:
    law = GaussianMixture.normal(0.0, 1.0)
    with pytest.raises(UserError):
        w2_quantiles_to_law(np.array([]), law)
    with pytest.raises(UserError):
        w2_quantiles_to_law(np.array([np.nan]), law)


# ---------------------------------------------------------------------------------------------
# spec validation, registration, gymnasium compliance
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(reward_std=0.0),
        dict(reward_std=-0.1),
        dict(reward_std=float("nan")),
        dict(max_steps=0),
        dict(max_steps=2.5),
        dict(max_steps=True),
        dict(right_modes=(1.0,)),
        dict(right_modes=(1.0, float("inf"))),
        dict(right_modes="ab"),
        dict(left_mean="10"),
    ],
)
def test_bad_spec_values_raise_user_error(kwargs: dict) -> None:
    with pytest.raises(UserError):
        NChainSpec(**kwargs)


def test_spec_normalises_and_overrides() -> None:
    spec = NChainSpec(right_modes=[8, 10])
    assert spec.right_modes == (8.0, 10.0) and spec.right_mean == 9.0
    assert all(sum(m) / 2 == 9.0 for m in REWARD_SETTINGS) and len(REWARD_SETTINGS) == 8
    env = NChainEnv(spec, max_steps=7)
    assert env.chain_spec == NChainSpec(right_modes=(8.0, 10.0), max_steps=7)
    with pytest.raises(UserError):
        NChainEnv(colour="red")
    with pytest.raises(UserError):
        optimal_q(spec, 1.0)


def test_gymnasium_make_and_check_env() -> None:
    register_envs()  # idempotent
    register_envs()
    env = gymnasium.make(ENV_ID, right_modes=(8, 10))
    assert env.unwrapped.chain_spec.right_modes == (8.0, 10.0)
    obs, _ = env.reset(seed=0)
    assert obs == 2
    check_env(env.unwrapped)
    env.close()
    ansi = gymnasium.make(ENV_ID, render_mode="ansi")
    ansi.reset(seed=0)
    assert ansi.render() == "[. . x . .]"
