"""The action criteria and schedules of chapter 3 against hand-computed values.

Sources: Sec. 3.1.2 (QR-DQN, DLTV's c_t and sigma_+^2), Alg. 1 (PQR's Delta_t and xi),
Alg. 2 (p-DLTV's c_t ~ c N(0, ln t / t)), Sec. 3.2.3 (the alpha bound on the perturbation gap)
and Table A.1 (epsilon annealed 1 -> 0.01 over 2500 steps).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import special

from distalign.distributional import criteria as C
from distalign.errors import UserError


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


# ---------------------------------------------------------------------------------------------
# schedules
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("t", "expected"),
    [(0, 1.0), (1250, 1.0 - 0.99 / 2), (2500, 0.01), (5000, 0.01), (1, 1.0 - 0.99 / 2500)],
)
def test_linear_epsilon_table_a1(t, expected):
    assert float(C.linear_epsilon(t, 1.0, 0.01, 2500)) == pytest.approx(expected, abs=1e-12)


def test_linear_epsilon_accepts_tensors():
    got = C.linear_epsilon(_t(0, 1250, 2500, 5000), 1.0, 0.01, 2500)
    np.testing.assert_allclose(got.numpy(), [1.0, 0.505, 0.01, 0.01], atol=1e-12)


def test_dltv_coefficient_hand_values():
    c = 50.0
    got = C.dltv_coefficient(_t(1.0, math.e, 100.0), c)
    expected = [0.0, c * math.sqrt(1.0 / math.e), c * math.sqrt(math.log(100.0) / 100.0)]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=0)
    assert float(got[0]) == 0.0  # log 1 = 0: no bonus at the first step, exactly


def test_dltv_coefficient_per_run_c():
    got = C.dltv_coefficient(_t(10.0, 10.0), _t(1.0, 3.0))
    rate = math.sqrt(math.log(10.0) / 10.0)
    np.testing.assert_allclose(got.numpy(), [rate, 3 * rate], rtol=1e-12)


def test_pdltv_coefficient_moments():
    """c_t ~ c N(0, ln t / t): a *variance* of ln t / t, so Var c_t = c^2 ln t / t."""
    n, c, t = 40_000, 2.0, 50.0
    draws = C.pdltv_coefficient(torch.full((n,), t, dtype=torch.float64), c, _gen(3))
    var = c * c * math.log(t) / t
    assert draws.shape == (n,)
    # CLT: the sample mean has sd sqrt(var / n), the sample variance sd var sqrt(2 / n).
    assert abs(float(draws.mean())) < 5 * math.sqrt(var / n)
    assert abs(float(draws.var()) - var) < 5 * var * math.sqrt(2.0 / n)
    # the wrong reading "standard deviation ln t / t" would be far outside that band
    assert abs(float(draws.var()) - (c * math.log(t) / t) ** 2) > 0.1 * var


def test_pdltv_coefficient_is_zero_at_t1_and_reproducible():
    assert torch.all(C.pdltv_coefficient(_t(1.0, 1.0), 50.0, _gen(0)) == 0)
    tt = torch.full((64,), 7.0, dtype=torch.float64)
    a = C.pdltv_coefficient(tt, 5.0, _gen(11))
    b = C.pdltv_coefficient(tt, 5.0, _gen(11))
    d = C.pdltv_coefficient(tt, 5.0, _gen(12))
    assert torch.equal(a, b)
    assert not torch.equal(a, d)
    # the draw is the DLTV rate times a standard normal from the same generator
    z = torch.randn((64,), generator=_gen(11), dtype=torch.float64)
    torch.testing.assert_close(a, C.dltv_coefficient(tt, 5.0) * z)


def test_pqr_delta_power():
    got = C.pqr_delta(_t(1.0, 10.0, 100.0), 500.0, "power", eps=1e-3)
    expected = [500.0, 500.0 * 10.0 ** -1.001, 500.0 * 100.0 ** -1.001]
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)
    assert float(got[1]) == pytest.approx(49.8851, abs=1e-4)
    # eps enters as t^-(1 + eps)
    np.testing.assert_allclose(C.pqr_delta(_t(4.0), 32.0, "power", eps=1.0).numpy(), [2.0])


def test_pqr_delta_constant_and_sqrt_log():
    tt = _t(1.0, math.e, 1000.0)
    np.testing.assert_allclose(C.pqr_delta(tt, 7.0, "constant").numpy(), [7.0, 7.0, 7.0])
    np.testing.assert_allclose(
        C.pqr_delta(tt, 7.0, "sqrt_log").numpy(),
        [0.0, 7.0 / math.sqrt(math.e), 7.0 * math.sqrt(math.log(1000.0) / 1000.0)],
        rtol=1e-12,
    )


def test_pqr_delta_per_run_delta0_and_default_schedule():
    got = C.pqr_delta(_t(2.0, 2.0), _t(1.0, 10.0))
    np.testing.assert_allclose(got.numpy(), [2.0 ** -1.001, 10 * 2.0 ** -1.001], rtol=1e-12)


def test_pqr_delta_unknown_schedule():
    with pytest.raises(UserError, match="schedule"):
        C.pqr_delta(_t(1.0), 1.0, "exponential")


def test_schedules_registry():
    assert set(C.SCHEDULES) == {"power", "constant", "sqrt_log"}


# ---------------------------------------------------------------------------------------------
# statistics of a quantile distribution
# ---------------------------------------------------------------------------------------------


def test_quantile_mean():
    q = torch.tensor([[[0.0, 1.0, 2.0, 5.0], [-1.0, -1.0, 3.0, 3.0]]])
    np.testing.assert_allclose(C.quantile_mean(q).numpy(), [[2.0, 1.0]])


def test_left_truncated_variance_even_n():
    # 1-based theta_{N/2} = theta_2 = 1; sum_{i=2}^{4} (1 - theta_i)^2 = 0 + 1 + 16 = 17; / (2*4)
    q = torch.tensor([0.0, 1.0, 2.0, 5.0], dtype=torch.float64)
    assert float(C.left_truncated_variance(q)) == pytest.approx(17.0 / 8.0)


def test_left_truncated_variance_odd_n_uses_floor():
    # N = 5: floor(5/2) = 2, theta_2 = 1; sum_{i=2}^{5} = 0 + 1 + 4 + 81 = 86; / (2*5)
    q = torch.tensor([0.0, 1.0, 2.0, 3.0, 10.0], dtype=torch.float64)
    assert float(C.left_truncated_variance(q)) == pytest.approx(86.0 / 10.0)


def test_left_truncated_variance_ignores_lower_half_and_batches():
    base = torch.tensor([0.0, 1.0, 2.0, 5.0], dtype=torch.float64)
    lower_changed = torch.tensor([-100.0, 1.0, 2.0, 5.0], dtype=torch.float64)
    q = torch.stack([base, lower_changed, torch.full((4,), 3.0, dtype=torch.float64)])
    got = C.left_truncated_variance(q.view(1, 3, 4))
    np.testing.assert_allclose(got.numpy(), [[17 / 8, 17 / 8, 0.0]])
    # N = 2: theta_1 is the median, the sum covers both levels
    assert float(C.left_truncated_variance(torch.tensor([1.0, 3.0]))) == pytest.approx(1.0)
    with pytest.raises(UserError):
        C.left_truncated_variance(torch.tensor([1.0]))


def test_perturbed_mean():
    q = torch.tensor([[[5.0, 1.0, 2.0, 0.0], [1.0, 2.0, 3.0, 4.0]]], dtype=torch.float64)
    ones = torch.ones(1, 4, dtype=torch.float64)
    np.testing.assert_allclose(C.perturbed_mean(q, ones).numpy(), C.quantile_mean(q).numpy())
    top = torch.tensor([[0.0, 0.0, 0.0, 4.0]], dtype=torch.float64)  # xi = N e_N
    # the top *level*, not the largest location: levels are positions
    np.testing.assert_allclose(C.perturbed_mean(q, top).numpy(), [[0.0, 4.0]])
    xi = torch.tensor([[2.0, 0.0, 1.0, 1.0]], dtype=torch.float64)
    np.testing.assert_allclose(C.perturbed_mean(q, xi).numpy(), [[12 / 4, 9 / 4]])


def test_perturbed_mean_one_xi_per_run():
    q = torch.arange(2 * 3 * 4, dtype=torch.float64).view(2, 3, 4)
    xi = torch.tensor([[4.0, 0, 0, 0], [0, 0, 0, 4.0]], dtype=torch.float64)
    got = C.perturbed_mean(q, xi)
    np.testing.assert_allclose(got.numpy(), [q[0, :, 0].numpy(), q[1, :, 3].numpy()])


def test_greedy_with_ties_lowest_index():
    s = torch.tensor([[1.0, 3.0, 3.0], [2.0, 2.0, 2.0]])
    assert C.greedy_with_ties(s).tolist() == [1, 0]


# ---------------------------------------------------------------------------------------------
# Dirichlet sampling
# ---------------------------------------------------------------------------------------------


def test_sample_dirichlet_simplex_small_beta():
    x = C.sample_dirichlet(_gen(0), 0.05, 200, (2000,))
    assert x.shape == (2000, 200)
    assert x.dtype == torch.float64
    assert torch.isfinite(x).all()
    assert (x >= 0).all()
    torch.testing.assert_close(x.sum(-1), torch.ones(2000, dtype=torch.float64))


def test_sample_dirichlet_moments_small_beta():
    beta, n, draws = 0.05, 200, 4000
    x = C.sample_dirichlet(_gen(1), beta, n, (draws,))
    mean = 1.0 / n
    var = mean * (1 - mean) / (n * beta + 1)
    # per-coordinate means: sd sqrt(var / draws) each; 200 coordinates, 6 sd
    coord_mean = x.mean(0)
    assert float((coord_mean - mean).abs().max()) < 6 * math.sqrt(var / draws)
    # pooled second moment (tolerance from the spread of row sums of squares)
    sq = ((x - mean) ** 2).mean(-1)
    assert abs(float(sq.mean()) - var) < 5 * float(sq.std()) / math.sqrt(draws)
    # E log x_i = psi(beta) - psi(N beta) probes the small-beta tail the log-space trick
    # exists for (a Gamma(beta) sampler that underflows would make this -inf or biased)
    logs = torch.log(x).mean(-1)
    expected = special.digamma(beta) - special.digamma(n * beta)
    assert expected == pytest.approx(-22.7496, abs=1e-3)
    assert abs(float(logs.mean()) - expected) < 5 * float(logs.std()) / math.sqrt(draws)


def test_sample_dirichlet_moments_beta_one():
    beta, n, draws = 1.0, 5, 20_000
    x = C.sample_dirichlet(_gen(2), beta, n, (draws,))
    mean = 1.0 / n
    var = mean * (1 - mean) / (n * beta + 1)
    np.testing.assert_allclose(x.mean(0).numpy(), mean, atol=6 * math.sqrt(var / draws))
    # Var of a sample variance ~ (m4 - var^2) / draws; Beta(1, 4) has m4 < 4 var^2 here
    np.testing.assert_allclose(x.var(0).numpy(), var, atol=6 * 2 * var / math.sqrt(draws))
    # Dir(1) is uniform on the simplex: P(x_1 > 1/2) = (1/2)^(n-1)
    frac = float((x[:, 0] > 0.5).double().mean())
    assert abs(frac - 0.5 ** (n - 1)) < 6 * math.sqrt(0.0625 / draws)


def test_sample_dirichlet_deterministic_and_shapes():
    a = C.sample_dirichlet(_gen(5), 0.05, 8, (3, 2))
    b = C.sample_dirichlet(_gen(5), 0.05, 8, (3, 2))
    c = C.sample_dirichlet(_gen(6), 0.05, 8, (3, 2))
    assert a.shape == (3, 2, 8)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert C.sample_dirichlet(_gen(0), 0.5, 4).shape == (4,)
    with pytest.raises(UserError, match="beta"):
        C.sample_dirichlet(_gen(0), 0.0, 4)


def test_opt_direction():
    x = C.opt_direction(5)
    assert x.tolist() == [0.0, 0.0, 0.0, 0.0, 1.0]
    xs = C.opt_direction(3, (2, 4))
    assert xs.shape == (2, 4, 3)
    assert torch.equal(xs, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(2, 4, 3))


# ---------------------------------------------------------------------------------------------
# PQR perturbation (Alg. 1 lines 2-4)
# ---------------------------------------------------------------------------------------------


def test_pqr_perturbation_zero_delta_is_identity_weight():
    x = C.sample_dirichlet(_gen(0), 0.05, 16, (10,))
    xi = C.pqr_perturbation(x, torch.zeros(10, dtype=torch.float64))
    torch.testing.assert_close(xi, torch.ones_like(xi))


def test_pqr_perturbation_hand_example_no_clipping():
    # raw = [1 + 0.5 (2 - 1), 1 + 0.5 (0 - 1)] = [1.5, 0.5], already summing to N = 2
    x = torch.tensor([1.0, 0.0], dtype=torch.float64)
    xi = C.pqr_perturbation(x, torch.tensor(0.5, dtype=torch.float64))
    np.testing.assert_allclose(xi.numpy(), [1.5, 0.5], rtol=1e-12)


def test_pqr_perturbation_hand_example_with_clipping():
    # N = 4, Delta = 2: raw = 1 + 2 (4x - 1) = [4.6, 1.4, -1, -1] -> [4.6, 1.4, 0, 0], sum 6
    x = torch.tensor([0.7, 0.3, 0.0, 0.0], dtype=torch.float64)
    xi = C.pqr_perturbation(x, torch.tensor(2.0, dtype=torch.float64))
    np.testing.assert_allclose(xi.numpy(), [4 * 4.6 / 6, 4 * 1.4 / 6, 0.0, 0.0], rtol=1e-12)


def test_pqr_perturbation_opt_with_large_delta_is_top_level():
    xi = C.pqr_perturbation(C.opt_direction(6), torch.tensor(1e6, dtype=torch.float64))
    np.testing.assert_allclose(xi.numpy(), [0, 0, 0, 0, 0, 6.0], atol=1e-12)
    # Delta = 1 is the boundary: raw = N x exactly
    xi1 = C.pqr_perturbation(C.opt_direction(6), torch.tensor(1.0, dtype=torch.float64))
    np.testing.assert_allclose(xi1.numpy(), [0, 0, 0, 0, 0, 6.0], atol=1e-12)


def test_pqr_perturbation_invariants_and_per_run_delta():
    n = 50
    x = C.sample_dirichlet(_gen(4), 0.05, n, (300,))
    delta = torch.logspace(-3, 3, 300, dtype=torch.float64)
    xi = C.pqr_perturbation(x, delta)
    assert (xi >= 0).all()
    torch.testing.assert_close(xi.sum(-1), torch.full((300,), float(n), dtype=torch.float64))
    # each row used its own delta
    for i in (0, 150, 299):
        torch.testing.assert_close(xi[i], C.pqr_perturbation(x[i], delta[i]))
    # for delta <= 1 nothing is clipped and xi is exactly 1 + delta (N x - 1)
    small = delta <= 1
    raw = 1 + delta[small, None] * (n * x[small] - 1)
    torch.testing.assert_close(xi[small], raw)


def test_perturbation_gap_bound_sec_3_2_3():
    """With alpha = Delta / ((N-1) V_max), |E Z - E_xi Z| <= alpha (N-1) max|theta| <= Delta."""
    n, v_max, delta = 20, 136.0, 3.0
    alpha = C.perturbation_gap_bound(delta, n, v_max)
    assert alpha == pytest.approx(delta / ((n - 1) * v_max))
    g = _gen(9)
    x = C.sample_dirichlet(g, 0.05, n, (500,))
    xi = C.pqr_perturbation(x, torch.tensor(alpha, dtype=torch.float64))
    # 1 - alpha <= xi_i <= 1 + alpha (N - 1), so |1 - xi_i| <= alpha (N - 1)
    assert float((xi - 1).abs().max()) <= alpha * (n - 1) + 1e-12
    theta = (torch.rand((500, 3, n), generator=g, dtype=torch.float64) * 2 - 1) * v_max
    gap = (C.quantile_mean(theta) - C.perturbed_mean(theta, xi)).abs()
    bound = alpha * (n - 1) * theta.abs().amax(-1)
    assert (gap <= bound + 1e-9).all()
    assert float(gap.max()) <= delta
    # Alg. 1 as written (Delta_t in place of alpha) does not keep the gap below Delta:
    # N = 4, Delta = 0.5, x = e_4, theta = [0, 0, 0, 10]: xi = [.5, .5, .5, 2.5], gap 3.75
    th = torch.tensor([[0.0, 0.0, 0.0, 10.0]], dtype=torch.float64)
    xi4 = C.pqr_perturbation(C.opt_direction(4), torch.tensor(0.5, dtype=torch.float64))
    np.testing.assert_allclose(xi4.numpy(), [0.5, 0.5, 0.5, 2.5])
    gap4 = float((C.quantile_mean(th) - C.perturbed_mean(th, xi4.view(1, 4))).abs())
    assert gap4 == pytest.approx(3.75)
