"""Moment-space membership and projection (truncated Hausdorff problem on [0, H])."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog, minimize
from scipy.special import beta as beta_fn

from distalign.errors import UserError
from distalign.sketches.moment_space import (
    feasibility_margin,
    from_unit_moments,
    grid_moment_matrix,
    is_feasible,
    project_moments,
    project_moments_sequential,
    to_unit_moments,
)

H = 7.0


def normalized_moments(atoms: np.ndarray, probs: np.ndarray, N: int, H: float = H) -> np.ndarray:
    """psi_n = E[Z^n] / H^(n-1) of a discrete law, n = 1..N."""
    n = np.arange(1, N + 1)
    return (np.asarray(atoms)[None, :] ** n[:, None]) @ np.asarray(probs) / H ** (n - 1)


def beta_unit_moments(a: float, b: float, N: int) -> np.ndarray:
    n = np.arange(1, N + 1)
    return beta_fn(a + n, b) / beta_fn(a, b)


def test_unit_moment_conversion_round_trips_and_matches_definition() -> None:
    rng = np.random.default_rng(0)
    atoms, probs = rng.uniform(0, H, 5), rng.dirichlet(np.ones(5))
    psi = normalized_moments(atoms, probs, 4)
    raw = psi * H ** np.arange(4)
    expected = normalized_moments(atoms / H, probs, 4, H=1.0)
    np.testing.assert_allclose(to_unit_moments(psi, H), expected, rtol=1e-13)
    np.testing.assert_allclose(to_unit_moments(raw, H, normalized=False), expected, rtol=1e-13)
    np.testing.assert_allclose(from_unit_moments(expected, H), psi, rtol=1e-13)
    np.testing.assert_allclose(from_unit_moments(expected, H, normalized=False), raw, rtol=1e-13)


@pytest.mark.parametrize("N", range(1, 7))
def test_moments_of_laws_on_the_interval_are_feasible(N: int) -> None:
    rng = np.random.default_rng(N)
    rows = []
    for k in range(1, 11):  # k-atom laws, many on the boundary of the moment space
        for _ in range(5):
            rows.append(normalized_moments(rng.uniform(0, H, k), rng.dirichlet(np.ones(k)), N))
    rows.append(normalized_moments([0.0], [1.0], N))  # delta_0
    rows.append(normalized_moments([H], [1.0], N))  # delta_H
    rows.append(normalized_moments([0.0, H], [0.3, 0.7], N))  # endpoint atoms
    for a, b in [(1, 1), (2, 5), (0.5, 0.5), (5, 1.2)]:
        rows.append(H * beta_unit_moments(a, b, N))
    psi = np.array(rows)
    feasible = is_feasible(psi, H)
    assert feasible.shape == (len(rows),)
    assert feasible.all()
    raw = psi * H ** np.arange(N)
    assert is_feasible(raw, H, normalized=False).all()


@pytest.mark.parametrize("N", range(1, 7))
def test_known_infeasible_vectors_are_rejected(N: int) -> None:
    rng = np.random.default_rng(10 + N)
    base_atoms, base_probs = rng.uniform(0.2 * H, 0.8 * H, 6), rng.dirichlet(np.ones(6))
    base = normalized_moments(base_atoms, base_probs, N)
    bad = []
    if N >= 2:
        negvar = base.copy()  # E[Z^2] < E[Z]^2
        negvar[1] = base[0] ** 2 / H - 0.02 * H
        bad.append(negvar)
        too_big = base.copy()  # E[Z^2] > H E[Z]
        too_big[1] = 1.05 * base[0]
        bad.append(too_big)
    mean_out = base.copy()  # E[Z] outside [0, H]
    mean_out[0] = -0.01 * H
    bad.append(mean_out)
    # A law with at most N/2 atoms is determined by its moments (among laws on R), so one
    # with an atom outside [0, H] has moments no law on [0, H] has.
    k = max(1, N // 2)
    for outside in (-0.15 * H, 1.15 * H):
        atoms = np.concatenate([[outside], np.linspace(0.3, 0.7, k - 1) * H])
        bad.append(normalized_moments(atoms, np.full(k, 1.0 / k), N))
    bad = np.array(bad)
    assert not is_feasible(bad, H).any()
    assert (feasibility_margin(bad, H) < -1e-6).all()  # clearly, not by rounding


def test_two_moment_case_is_variance_and_support_condition() -> None:
    m1, m2 = np.meshgrid(np.linspace(-0.1, 1.1, 61), np.linspace(-0.1, 1.1, 61))
    mu = np.stack([m1, m2], axis=-1)
    expected = (m2 >= m1**2 - 1e-12) & (m2 <= m1 + 1e-12)
    np.testing.assert_array_equal(is_feasible(mu, 1.0), expected)


@pytest.mark.parametrize("N", range(1, 7))
def test_hausdorff_conditions_agree_with_a_linear_program(N: int) -> None:
    """Independent check: a phase-1 LP over laws on a fine grid (HiGHS).

    min sum(s+ + s-) s.t. A p + s+ - s- = (1, mu), p, s >= 0 is always feasible (so HiGHS
    never has to prove infeasibility), and its optimum is 0 iff a grid law has moments mu.
    """
    rng = np.random.default_rng(100 + N)
    u, A = grid_moment_matrix(N, 1001)
    eye = np.eye(N + 1)
    A_eq = np.hstack([A, eye, -eye])
    cost = np.r_[np.zeros(u.size), np.ones(2 * (N + 1))]
    picked: dict[bool, list[np.ndarray]] = {True: [], False: []}
    while min(len(v) for v in picked.values()) < 12:  # balanced: 12 of each verdict
        k = int(rng.integers(1, 8))
        mu = normalized_moments(rng.uniform(0, 1, k), rng.dirichlet(np.ones(k)), N, H=1.0)
        mu = 0.5 * mu + 0.5 / np.arange(2, N + 2)  # halfway to the uniform law: interior
        mu = mu + rng.normal(0, 1, N) * 10 ** rng.uniform(-8, 0)
        margin = float(feasibility_margin(mu, 1.0))
        if abs(margin) < 1e-6:
            continue  # too close to the boundary for a grid LP to arbitrate
        if len(picked[margin >= 0]) < 12:
            picked[margin >= 0].append(mu)
    for verdict, vectors in picked.items():
        for mu in vectors:
            res = linprog(cost, A_eq=A_eq, b_eq=np.r_[1.0, mu], bounds=(0, None))
            assert res.status == 0
            assert (res.fun < 1e-9) == verdict, (mu, res.fun)

def _noisy_batch(N: int, rows: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    atoms = rng.uniform(0, H, (rows, 5))
    probs = rng.dirichlet(np.ones(5), rows)
    psi = np.stack([normalized_moments(a, p, N) for a, p in zip(atoms, probs, strict=True)])
    noisy = psi + rng.normal(0, 0.05 * H, psi.shape) * (rng.uniform(size=(rows, 1)) < 0.6)
    return noisy


@pytest.mark.parametrize("N", [1, 2, 3, 5, 8])
def test_projection_is_feasible_keeps_feasible_rows_and_the_mean(N: int) -> None:
    psi = _noisy_batch(N, 60, seed=N)
    psi[0, 0] = -0.3  # mean below 0
    psi[1, 0] = 1.2 * H  # mean above H
    before = is_feasible(psi, H)
    assert (~before).sum() >= (2 if N == 1 else 5) and before.sum() >= 5
    projected, changed = project_moments(psi, H)
    np.testing.assert_array_equal(changed, ~before)
    np.testing.assert_array_equal(projected[before], psi[before])  # bit-for-bit
    assert is_feasible(projected, H).all()
    np.testing.assert_array_equal(projected[:, 0], np.clip(psi[:, 0], 0.0, H))  # exactly


def test_projection_of_out_of_range_means_is_the_endpoint_atom() -> None:
    psi = np.array([[-0.5, 0.3, 0.1], [1.3 * H, 1.1 * H, 0.2]])
    projected, changed = project_moments(psi, H)
    assert changed.all()
    np.testing.assert_allclose(projected[0], 0.0, atol=1e-15)  # only delta_0 has mean 0
    np.testing.assert_allclose(projected[1], H, rtol=1e-14)  # only delta_H has mean H


def test_projection_is_the_least_squares_optimum_over_grid_laws() -> None:
    """Against SLSQP on the same (small) grid, with and without the fixed mean."""
    grid, N = 33, 4
    psi = _noisy_batch(N, 30, seed=7)
    infeasible = np.flatnonzero(~is_feasible(psi, H))[:2]
    u, A = grid_moment_matrix(N, grid)
    for fix_first in (True, False):
        projected, _ = project_moments(psi[infeasible], H, fix_first=fix_first, grid=grid)
        for row, proj in zip(psi[infeasible], projected, strict=True):
            mu = row / H
            lo = 2 if fix_first else 1
            constraints = [{"type": "eq", "fun": lambda p: A[0] @ p - 1.0, "jac": lambda p: A[0]}]
            if fix_first:
                c = float(np.clip(mu[0], 0, 1))
                constraints.append(
                    {"type": "eq", "fun": lambda p, c=c: A[1] @ p - c, "jac": lambda p: A[1]}
                )
            M, t = A[lo:], mu[lo - 1 :]
            res = minimize(
                lambda p, M=M, t=t: np.sum((M @ p - t) ** 2),
                np.full(grid, 1.0 / grid),
                jac=lambda p, M=M, t=t: 2.0 * M.T @ (M @ p - t),
                bounds=[(0, None)] * grid,
                constraints=constraints,
                method="SLSQP",
                options={"ftol": 1e-15, "maxiter": 1000},
            )
            assert res.success, res.message
            ours = np.sum((proj[lo - 1 :] / H - mu[lo - 1 :]) ** 2)
            assert ours <= res.fun + 1e-9


def test_projection_without_fixed_mean_and_raw_moments() -> None:
    psi = _noisy_batch(4, 40, seed=3)
    raw = psi * H ** np.arange(4)
    free, changed = project_moments(psi, H, fix_first=False)
    assert is_feasible(free, H).all()
    fixed, _ = project_moments(psi, H, fix_first=True)
    dist_free = np.sum((free - psi) ** 2, axis=-1)
    dist_fixed = np.sum((fixed - psi) ** 2, axis=-1)
    assert (dist_free <= dist_fixed + 1e-9).all()  # a weaker constraint cannot be farther
    proj_raw, changed_raw = project_moments(raw, H, normalized=False)
    # raw / H^n and psi / H round differently (~1e-16), so the two feasibility verdicts agree
    # only because no row's margin comes near the 1e-9 tolerance; check that, then compare
    assert np.abs(feasibility_margin(psi, H)).min() > 1e-7
    np.testing.assert_array_equal(changed_raw, changed)
    np.testing.assert_allclose(proj_raw, fixed * H ** np.arange(4), rtol=1e-9, atol=1e-12)


def test_batch_shapes_are_preserved() -> None:
    psi = _noisy_batch(3, 12, seed=5).reshape(2, 6, 3)
    projected, changed = project_moments(psi, H)
    assert projected.shape == psi.shape and changed.shape == (2, 6)
    assert is_feasible(psi, H).shape == (2, 6)
    assert bool(is_feasible(psi[0, 0], H)) == bool(~changed[0, 0])


@pytest.mark.parametrize(
    "call",
    [
        lambda: is_feasible([0.5], 0.0),
        lambda: is_feasible([0.5], -1.0),
        lambda: is_feasible([0.5], float("nan")),
        lambda: is_feasible(np.zeros((3, 0)), 1.0),
        lambda: is_feasible([0.5, np.nan], 1.0),
        lambda: is_feasible([0.5, np.inf], 1.0),
        lambda: is_feasible(0.5, 1.0),
        lambda: is_feasible([0.5], 1.0, tol=-1.0),
        lambda: to_unit_moments([], 1.0),
        lambda: project_moments([2.0], 1.0, grid=1),
        lambda: project_moments([[0.5, np.nan]], 1.0),
        lambda: grid_moment_matrix(0, 10),
    ],
)
def test_bad_input_raises_user_error(call) -> None:
    with pytest.raises(UserError):
        call()


@pytest.mark.parametrize("N", [1, 2, 3, 4, 6, 8])
def test_sequential_projection_is_feasible_keeps_the_mean_and_feasible_rows(N: int) -> None:
    rng = np.random.default_rng(N)
    psi = rng.uniform(-1, H + 1, size=(400, N))
    out, changed = project_moments_sequential(psi, H)
    assert is_feasible(out, H).all()
    np.testing.assert_array_equal(out[:, 0], np.clip(psi[:, 0], 0, H))
    again, changed2 = project_moments_sequential(out, H)
    assert not changed2.any() and np.array_equal(again, out)
    atoms, w = rng.uniform(0, H, (300, 5)), rng.dirichlet(np.ones(5), 300)
    feas = np.stack([normalized_moments(a, p, N) for a, p in zip(atoms, w, strict=True)])
    same, ch = project_moments_sequential(feas, H)
    assert not ch.any() and np.array_equal(same, feas)


def test_sequential_projection_only_moves_what_is_wrong() -> None:
    """A negative variance (H psi_2 < psi_1^2) is repaired by raising psi_2 to its lower end,
    psi_1^2 / H (a point mass), and the lower moments of a vector whose psi_3 alone is out of
    range are kept."""
    psi = np.array([[3.0, 0.5]])  # E[Z] = 3, E[Z^2] = 3.5 < 9
    out, changed = project_moments_sequential(psi, H)
    assert changed[0] and out[0, 1] == pytest.approx(9.0 / H)
    good = normalized_moments(np.array([1.0, 5.0]), np.array([0.5, 0.5]), 3)
    bad = good.copy()
    bad[2] = 10 * H  # E[Z^3] far above H^2 E[Z]
    out, changed = project_moments_sequential(bad[None], H)
    assert changed[0] and np.allclose(out[0, :2], good[:2])
    assert is_feasible(out, H).all()
