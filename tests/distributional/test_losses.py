"""The quantile Huber loss of Sec. 3.1.2 / Alg. 1: hand values, and fast == naive.

Convention checked here (the module docstring's): loss = sum_i mean_j rho^kappa_{tau_i}(u_ij),
u_ij = T theta_j - theta_i, rho^kappa_tau(u) = |tau - 1{u < 0}| L_kappa(u) with L_kappa *not*
divided by kappa, kappa = 0 the plain quantile loss, batch mean over samples.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from distalign.distributional.losses import (
    BACKENDS,
    midpoint_taus,
    quantile_huber_loss,
    quantile_huber_loss_naive,
)
from distalign.errors import UserError

FAST = ("numba", "torch")
KAPPAS = (0.0, 0.5, 1.0, 3.0)


def _value_and_grad(pred, target, taus, kappa, backend, **kw):
    p = pred.detach().clone().requires_grad_(True)
    if backend == "reference":
        loss = quantile_huber_loss_naive(p, target, taus, kappa)
    else:
        loss = quantile_huber_loss(p, target, taus, kappa, backend, **kw)
    loss.backward()
    return loss.detach(), p.grad


def _reference(pred, target, taus, kappa):
    """Naive loss in float64 on the same inputs: the exact value to compare against."""
    v, g = _value_and_grad(pred.double(), target.double(), taus.double(), kappa, "reference")
    return v, g


def _assert_matches(pred, target, taus, kappa, backend, rtol=1e-5, atol=1e-6, **kw):
    v_ref, g_ref = _reference(pred, target, taus, kappa)
    v, g = _value_and_grad(pred, target, taus, kappa, backend, **kw)
    assert v.dtype == pred.dtype and g.dtype == pred.dtype
    np.testing.assert_allclose(v.double().numpy(), v_ref.numpy(), rtol=rtol, atol=atol)
    np.testing.assert_allclose(g.double().numpy(), g_ref.numpy(), rtol=0, atol=atol)


# ---------------------------------------------------------------------------------------------
# hand-computed values
# ---------------------------------------------------------------------------------------------

# pred theta = [0, 1] at taus [1/4, 3/4]; targets [0.5, 3]:
#   u = [[0.5, 3], [-0.5, 2]]; the (0, 1) pair has |u| > 1, the (1, 0) pair has u < 0.
HAND_PRED = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
HAND_TARGET = torch.tensor([[0.5, 3.0]], dtype=torch.float64)
HAND_TAUS = torch.tensor([0.25, 0.75], dtype=torch.float64)


@pytest.mark.parametrize(
    ("kappa", "expected"),
    [
        # kappa = 1: i=0: (.25*.125 + .25*2.5)/2 = .328125; i=1: (.25*.125 + .75*1.5)/2 = .578125
        (1.0, 0.328125 + 0.578125),
        # kappa = 0: i=0: (.25*.5 + .25*3)/2 = .4375; i=1: (.25*.5 + .75*2)/2 = .8125
        (0.0, 0.4375 + 0.8125),
        # kappa = 2 (no division by kappa): i=0: (.25*.125 + .25*2*(3-1))/2 = .515625;
        # i=1: (.25*.125 + .75*.5*4)/2 = .765625
        (2.0, 0.515625 + 0.765625),
    ],
)
def test_naive_hand_value(kappa, expected):
    got = quantile_huber_loss_naive(HAND_PRED, HAND_TARGET, HAND_TAUS, kappa)
    assert float(got) == pytest.approx(expected, abs=1e-12)
    for backend in BACKENDS:
        got_b = quantile_huber_loss(HAND_PRED, HAND_TARGET, HAND_TAUS, kappa, backend)
        assert float(got_b) == pytest.approx(expected, abs=1e-12), backend


def test_naive_hand_gradient_kappa1():
    # d/d theta_i = -mean_j w_ij L'(u_ij): L'(u) = u inside, kappa sign(u) outside
    # i=0: -(.25*.5 + .25*1)/2 = -.1875; i=1: -(.25*(-.5) + .75*1)/2 = -.3125
    for backend in BACKENDS:
        _, g = _value_and_grad(HAND_PRED, HAND_TARGET, HAND_TAUS, 1.0, backend)
        np.testing.assert_allclose(g.numpy(), [[-0.1875, -0.3125]], atol=1e-12, err_msg=backend)


def test_batch_reduction_is_mean_over_samples():
    pred = torch.cat([HAND_PRED, HAND_PRED + 10])
    target = torch.cat([HAND_TARGET, HAND_TARGET + 10])  # same sample, shifted
    second = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    both = torch.cat([HAND_TARGET, second])
    for backend in BACKENDS:
        v = quantile_huber_loss(pred, target, HAND_TAUS, 1.0, backend)
        assert float(v) == pytest.approx(0.90625, abs=1e-12)
        v2 = quantile_huber_loss(torch.cat([HAND_PRED, HAND_PRED]), both, HAND_TAUS, 1.0,
                                 backend)
        # second sample: u = [[0, 0], [-1, -1]] -> i=1: .25 * .5 = .125
        assert float(v2) == pytest.approx((0.90625 + 0.125) / 2, abs=1e-12)


def test_midpoint_taus():
    np.testing.assert_allclose(midpoint_taus(4).numpy(), [1 / 8, 3 / 8, 5 / 8, 7 / 8])
    assert midpoint_taus(3, dtype=torch.float64).dtype == torch.float64
    with pytest.raises(UserError):
        midpoint_taus(1)


# ---------------------------------------------------------------------------------------------
# fast backends == naive
# ---------------------------------------------------------------------------------------------


def _random_case(seed, m, n, n_t, dtype=torch.float64, offset=0.0, scale=2.0):
    g = torch.Generator().manual_seed(seed)
    pred = offset + scale * torch.randn(m, n, generator=g, dtype=torch.float64)
    target = offset + scale * torch.randn(m, n_t, generator=g, dtype=torch.float64)
    return pred.to(dtype), target.to(dtype), midpoint_taus(n, dtype=dtype)


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("kappa", KAPPAS)
@pytest.mark.parametrize(("m", "n", "n_t"), [(1, 2, 2), (5, 8, 3), (7, 3, 11), (16, 32, 32)])
def test_fast_matches_naive_random(backend, kappa, m, n, n_t):
    pred, target, taus = _random_case(m * 100 + n * 10 + n_t, m, n, n_t)
    _assert_matches(pred, target, taus, kappa, backend, rtol=1e-10, atol=1e-12)


def _tie_case(kappa: float):
    """Rows exercising every tie: targets equal to preds, repeated targets, targets at u = +-kappa
    exactly, an atom (a row of identical targets), and repeated predictions."""
    k = kappa
    pred = torch.tensor(
        [
            [0.0, 1.0, 2.0, 3.0, 4.0],
            [1.0, 1.0, 1.0, 2.0, 2.0],
            [0.0, 1.0, 2.0, 3.0, 4.0],
            [2.0, -1.0, 0.5, 7.0, 2.0],
            [0.0, 0.0, 0.0, 0.0, 0.0],
        ],
        dtype=torch.float64,
    )
    target = torch.tensor(
        [
            [0.0, 1.0, 2.0, 3.0, 4.0, 2.0],  # every pred has an exact tie, 2 is repeated
            [1.0, 1.0, 2.0, 2.0, 2.0, 0.0],  # repeated values equal to repeated preds
            [2.0 + k, 2.0 - k, 2.0, 2.0 + k, 0.0 - k, 4.0 + k],  # u = +-kappa exactly
            [3.0, 3.0, 3.0, 3.0, 3.0, 3.0],  # an atom (e.g. a terminal target r)
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # an atom equal to every prediction
        ],
        dtype=torch.float64,
    )
    return pred, target, midpoint_taus(5, dtype=torch.float64)


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("kappa", KAPPAS)
def test_fast_matches_naive_with_ties(backend, kappa):
    pred, target, taus = _tie_case(kappa)
    _assert_matches(pred, target, taus, kappa, backend, rtol=1e-12, atol=1e-12)
    # each row alone as well (a batch of one atom row hits the atom fast path only)
    for i in range(pred.shape[0]):
        _assert_matches(pred[i : i + 1], target[i : i + 1], taus, kappa, backend,
                        rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("kappa", KAPPAS)
def test_fast_matches_naive_integer_grid(backend, kappa):
    """Values on a coarse grid: ties everywhere, random shapes, N != N'."""
    g = torch.Generator().manual_seed(int(kappa * 10) + 1)
    pred = torch.randint(-3, 4, (12, 9), generator=g).double() * 0.5
    target = torch.randint(-3, 4, (12, 6), generator=g).double() * 0.5
    _assert_matches(pred, target, midpoint_taus(9, dtype=torch.float64), kappa, backend,
                    rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("kappa", (0.0, 1.0, 3.0))
def test_fast_large_offset_float64_prefix_sums(backend, kappa):
    """Values around 1e3 with spread ~1: the t^2 prefix-sum expansion must not cancel."""
    pred, target, taus = _random_case(7, 6, 40, 40, torch.float32, offset=1e3, scale=1.0)
    _assert_matches(pred, target, taus, kappa, backend, rtol=1e-5, atol=1e-6)
    # float64 at 1e4: the value keeps ~1e-16 * offset^2 / spread^2 ~ 1e-8 relative (the
    # quadratic expansion cancels); the gradient only uses first sums and stays at ~1e-12
    pred, target, taus = _random_case(8, 6, 40, 40, torch.float64, offset=1e4, scale=1.0)
    _assert_matches(pred, target, taus, kappa, backend, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("kappa", KAPPAS)
def test_fast_float32(backend, kappa):
    pred, target, taus = _random_case(3, 10, 16, 12, torch.float32)
    _assert_matches(pred, target, taus, kappa, backend, rtol=1e-5, atol=1e-6)
    pred, target, taus = _tie_case(kappa)
    _assert_matches(pred.float(), target.float(), taus.float(), kappa, backend,
                    rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradient_scales_with_upstream(backend):
    pred, target, taus = _random_case(4, 3, 5, 4)
    p = pred.clone().requires_grad_(True)
    (3.0 * quantile_huber_loss(p, target, taus, 1.0, backend)).backward()
    _, g = _value_and_grad(pred, target, taus, 1.0, "reference")
    torch.testing.assert_close(p.grad, 3.0 * g)


def test_gradcheck_torch_backend():
    pred, target, taus = _random_case(5, 3, 6, 5)
    p = pred.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x: quantile_huber_loss(x, target, taus, 1.0, "torch"), (p,), eps=1e-6, atol=1e-6
    )
    assert torch.autograd.gradcheck(
        lambda x: quantile_huber_loss(x, target, taus, 0.0, "numba"), (p,), eps=1e-6, atol=1e-6
    )


def test_auto_backend_on_cpu_matches_naive():
    pred, target, taus = _random_case(6, 4, 7, 9)
    _assert_matches(pred, target, taus, 1.0, "auto", rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# fast paths that skip sorting
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("kappa", (0.0, 1.0))
def test_target_sorted_and_pred_order_fast_paths(backend, kappa):
    pred, target, taus = _random_case(9, 8, 10, 7)
    # plus rows with repeated predictions (any argsort of a tie is a valid order) and an atom
    extra = torch.tensor([[0.0] * 10, [1.0] * 5 + [2.0] * 5], dtype=torch.float64)
    pred = torch.cat([pred, extra])
    target = torch.cat([target, torch.full((2, 7), 1.0, dtype=torch.float64)])
    ts = torch.sort(target, dim=1)[0]
    order = torch.argsort(pred, dim=1)
    v0, g0 = _value_and_grad(pred, target, taus, kappa, backend)
    for kw in ({"target_sorted": True}, {"pred_order": order},
               {"target_sorted": True, "pred_order": order}):
        tgt = ts if kw.get("target_sorted") else target
        v, g = _value_and_grad(pred, tgt, taus, kappa, backend, **kw)
        torch.testing.assert_close(v, v0, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(g, g0, rtol=1e-12, atol=1e-12)


def test_sample_weights_equal_duplicated_batch():
    pred, target, taus = _random_case(10, 3, 6, 6)
    counts = torch.tensor([1.0, 3.0, 2.0])
    rep = torch.tensor([0, 1, 1, 1, 2, 2])
    v_full, g_full = _value_and_grad(pred[rep], target[rep], taus, 1.0, "reference")
    # gradient of the merged batch, scattered back, must equal the full batch's per-row sum
    g_full_merged = torch.zeros_like(pred).index_add_(0, rep, g_full)
    for backend in BACKENDS:
        v, g = _value_and_grad(pred, target, taus, 1.0, backend, sample_weights=counts)
        torch.testing.assert_close(v, v_full, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(g, g_full_merged, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_target_requiring_grad_raises(backend):
    pred, target, taus = _random_case(11, 2, 3, 3)
    with pytest.raises(RuntimeError, match="detached"):
        quantile_huber_loss(pred.requires_grad_(True), target.requires_grad_(True), taus, 1.0,
                            backend)
    with pytest.raises(RuntimeError):
        quantile_huber_loss_naive(pred, target, taus, 1.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_inputs_raise_user_error(backend):
    pred, target, taus = _random_case(12, 2, 3, 4)
    with pytest.raises(UserError, match="kappa"):
        quantile_huber_loss(pred, target, taus, -0.1, backend)
    with pytest.raises(UserError):
        quantile_huber_loss(pred[0], target, taus, 1.0, backend)  # 1-D pred
    with pytest.raises(UserError):
        quantile_huber_loss(pred, target[:, :, None], taus, 1.0, backend)  # 3-D target
    with pytest.raises(UserError, match="batch"):
        quantile_huber_loss(pred, target[:1], taus, 1.0, backend)
    with pytest.raises(UserError, match="taus"):
        quantile_huber_loss(pred, target, midpoint_taus(4, dtype=torch.float64), 1.0, backend)
    with pytest.raises(UserError, match="sample_weights"):
        quantile_huber_loss(pred, target, taus, 1.0, backend, sample_weights=torch.ones(3))


def test_unknown_backend_raises():
    pred, target, taus = _random_case(13, 2, 3, 3)
    with pytest.raises(UserError, match="backend"):
        quantile_huber_loss(pred, target, taus, 1.0, "cuda-magic")
