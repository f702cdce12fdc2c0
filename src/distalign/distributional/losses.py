"""The quantile Huber loss of QR-DQN (Sec. 3.1.2), naive and fast, with identical values.

Convention (one, everywhere): for a sample with predicted locations theta_i (levels tau_i) and
target atoms T theta_j, j = 1..N',

    loss = sum_i (1/N') sum_j rho^kappa_{tau_i}(T theta_j - theta_i),
    rho^kappa_tau(u) = |tau - 1{u < 0}| L_kappa(u),
    L_kappa(u) = u^2 / 2 if |u| <= kappa else kappa (|u| - kappa / 2),

which is the objective of Sec. 3.1.2 and the output line of Alg. 1/2 ("sum over i, mean over
j"). Note that L_kappa is *not* divided by kappa (Dabney et al. divide; the dissertation does
not; the two agree at the default kappa = 1 of Table A.1). ``kappa = 0`` is defined as the
plain quantile-regression loss rho_tau(u) = u (tau - 1{u < 0}), the kappa -> 0 limit of
L_kappa / kappa. The batch reduction is the mean over samples.

Implementations:

* :func:`quantile_huber_loss_naive` builds the (M, N, N') pairwise tensor: the reference.
* :func:`quantile_huber_loss` computes the same value and the exact gradient in
  O((N + N') log N') per sample. Sort the targets; for each theta_i the targets split into
  four regions (u < -kappa, -kappa <= u < 0, 0 <= u <= kappa, u > kappa) whose counts come
  from a search and whose sums of t and t^2 come from prefix sums (in float64, so the
  expansion of the square loses no precision that matters). Region boundaries only decide
  ties, and the loss and its derivative are continuous across every boundary, so ties are
  exact. Two backends: a numba kernel for CPU tensors and a pure-torch one (sort,
  searchsorted, cumsum) that runs on any device. The gradient w.r.t. the targets is not
  computed: targets come from the target network and are constants (a ``RuntimeError`` is
  raised if a target requires grad).
"""

from __future__ import annotations

import numpy as np
import torch

from distalign.errors import require

try:  # numba is a core dependency; the import guard only keeps CUDA-only installs working
    import numba as _nb
except ImportError:  # pragma: no cover
    _nb = None


def midpoint_taus(n: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """tau_hat_i = (tau_{i-1} + tau_i) / 2 = (2i - 1) / (2N), i = 1..N (Sec. 3.1.2)."""
    require(n >= 2, f"need at least 2 quantiles, got {n}")
    return (torch.arange(n, dtype=dtype, device=device) + 0.5) / n


def _check(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor, kappa: float) -> None:
    require(pred.dim() == 2 and target.dim() == 2, "pred and target must be (M, N) and (M, N')")
    require(pred.shape[0] == target.shape[0], "pred and target need the same batch size")
    require(taus.shape in ((pred.shape[1],), tuple(pred.shape)),
            "taus must have one level per predicted quantile: shape (N,) or, per sample, (M, N)")
    require(kappa >= 0, f"kappa must be >= 0, got {kappa}")
    if target.requires_grad:
        raise RuntimeError("targets must be detached (they come from the target network)")


def quantile_huber_loss_naive(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                              kappa: float = 1.0,
                              sample_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Reference pairwise implementation of the loss above (Sec. 3.1.2): O(N N') memory.

    ``taus`` is (N,) for fixed levels (QR-DQN) or (M, N), one row of levels per sample, for
    levels drawn per sample (IQN, Dabney et al. 2018 Eq. 3)."""
    _check(pred, target, taus, kappa)
    u = target.unsqueeze(1) - pred.unsqueeze(2)  # (M, N, N'): u_ij = T theta_j - theta_i
    if kappa > 0:
        au = u.abs()
        lk = torch.where(au <= kappa, 0.5 * u * u, kappa * (au - 0.5 * kappa))
    else:
        lk = u.abs()
    levels = taus.unsqueeze(0) if taus.dim() == 1 else taus
    w = (levels.unsqueeze(-1).to(pred.dtype) - (u < 0).to(pred.dtype)).abs()
    per_sample = (w * lk).mean(dim=2).sum(dim=1)
    if sample_weights is None:
        return per_sample.mean()
    sw = sample_weights.to(per_sample.dtype)
    return (per_sample * sw).sum() / sw.sum()


# ---------------------------------------------------------------------------------------------
# fast: shared region algebra
# ---------------------------------------------------------------------------------------------


def _regions_torch(pred, ts, c1, c2, taus, kappa):
    """Per-location loss and d loss / d theta from sorted targets and their prefix sums."""
    n_t = ts.shape[1]
    th = pred.double()
    k = float(kappa)
    k_lin = k if k > 0 else 1.0
    lo = torch.searchsorted(ts, (th - k).to(ts.dtype).contiguous(), right=False)
    mid = torch.searchsorted(ts, th.to(ts.dtype).contiguous(), right=False)
    hi = torch.searchsorted(ts, (th + k).to(ts.dtype).contiguous(), right=True)
    c1_lo, c1_mid, c1_hi = c1.gather(1, lo), c1.gather(1, mid), c1.gather(1, hi)
    c2_lo, c2_mid, c2_hi = c2.gather(1, lo), c2.gather(1, mid), c2.gather(1, hi)
    n_a, n_b, n_c, n_d = lo, mid - lo, hi - mid, n_t - hi
    s_b, s_c = c1_mid - c1_lo, c1_hi - c1_mid
    q_b, q_c = c2_mid - c2_lo, c2_hi - c2_mid
    v_a = k_lin * (n_a * (th - 0.5 * k) - c1_lo)
    v_b = 0.5 * (q_b - 2 * th * s_b + n_b * th * th)
    v_c = 0.5 * (q_c - 2 * th * s_c + n_c * th * th)
    v_d = k_lin * (c1[:, -1:] - c1_hi - n_d * (th + 0.5 * k))
    tau = taus.double().view(1, -1)
    val = ((1 - tau) * (v_a + v_b) + tau * (v_c + v_d)).sum(dim=1) / n_t
    grad = ((1 - tau) * (k_lin * n_a - (s_b - n_b * th)) - tau * ((s_c - n_c * th) + k_lin * n_d))
    return val, grad / n_t


def _fast_torch(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor, kappa: float,
                target_sorted: bool = False, pred_order=None):
    ts = target.detach() if target_sorted else torch.sort(target.detach(), dim=1)[0]
    t64 = ts.double()
    zeros = torch.zeros_like(t64[:, :1])
    c1 = torch.cat([zeros, torch.cumsum(t64, dim=1)], dim=1)
    c2 = torch.cat([zeros, torch.cumsum(t64 * t64, dim=1)], dim=1)
    return _regions_torch(pred.detach(), ts, c1, c2, taus, kappa)


if _nb is not None:

    @_nb.njit(cache=True, nogil=True)
    def _qh_kernel(pred, order, ts, taus, kappa, loss, grad):  # pragma: no cover - jitted
        m, n = pred.shape
        n_t = ts.shape[1]
        k_lin = kappa if kappa > 0 else 1.0
        for b in range(m):
            tb = ts[b]
            pb = pred[b]
            ob = order[b]
            c1 = np.empty(n_t + 1)
            c2 = np.empty(n_t + 1)
            s1 = 0.0
            s2 = 0.0
            c1[0] = 0.0
            c2[0] = 0.0
            for j in range(n_t):
                x = np.float64(tb[j])
                s1 += x
                s2 += x * x
                c1[j + 1] = s1
                c2[j + 1] = s2
            tot = 0.0
            if tb[0] == tb[n_t - 1]:
                # A single atom (e.g. the target of a terminal transition): O(1) per location.
                c0 = np.float64(tb[0])
                for i in range(n):
                    th = np.float64(pb[i])
                    tau = np.float64(taus[i])
                    u = c0 - th
                    w = tau if u >= 0 else 1.0 - tau
                    au = abs(u)
                    if kappa > 0 and au <= kappa:
                        tot += w * 0.5 * u * u
                        grad[b, i] = -w * u
                    else:
                        tot += w * k_lin * (au - 0.5 * kappa)
                        grad[b, i] = -w * k_lin * (1.0 if u > 0 else (-1.0 if u < 0 else 0.0))
                loss[b] = tot
                continue
            lo = 0
            mid = 0
            hi = 0
            for r in range(n):  # visit locations in increasing order: pointers only advance
                i = ob[r]
                th = np.float64(pb[i])
                tau = np.float64(taus[i])
                a = th - kappa
                c = th + kappa
                while lo < n_t and tb[lo] < a:
                    lo += 1
                while mid < n_t and tb[mid] < th:
                    mid += 1
                while hi < n_t and tb[hi] <= c:
                    hi += 1
                n_a = lo
                n_b = mid - lo
                n_c = hi - mid
                n_d = n_t - hi
                s_b = c1[mid] - c1[lo]
                s_c = c1[hi] - c1[mid]
                q_b = c2[mid] - c2[lo]
                q_c = c2[hi] - c2[mid]
                v_a = k_lin * (n_a * (th - 0.5 * kappa) - c1[lo])
                v_b = 0.5 * (q_b - 2.0 * th * s_b + n_b * th * th)
                v_c = 0.5 * (q_c - 2.0 * th * s_c + n_c * th * th)
                v_d = k_lin * (c1[n_t] - c1[hi] - n_d * (th + 0.5 * kappa))
                tot += (1.0 - tau) * (v_a + v_b) + tau * (v_c + v_d)
                g = (1.0 - tau) * (k_lin * n_a - (s_b - n_b * th)) - tau * (
                    (s_c - n_c * th) + k_lin * n_d
                )
                grad[b, i] = g / n_t
            loss[b] = tot / n_t


def _fast_numba(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor, kappa: float,
                target_sorted: bool = False, pred_order: torch.Tensor | None = None):
    p = pred.detach().contiguous().numpy()
    t = target.detach().contiguous().numpy()
    ts = t if target_sorted else np.sort(t, axis=1)
    order = np.argsort(p, axis=1) if pred_order is None else pred_order.contiguous().numpy()
    m, n = p.shape
    loss = np.empty(m, dtype=np.float64)
    grad = np.empty((m, n), dtype=np.float64)
    _qh_kernel(p, order, ts, taus.detach().numpy().astype(np.float64), float(kappa), loss, grad)
    return torch.from_numpy(loss), torch.from_numpy(grad)


class _QuantileHuber(torch.autograd.Function):
    """Exact value and d/d pred of the quantile Huber loss without the pairwise tensor."""

    @staticmethod
    def forward(ctx, pred, target, taus, kappa, backend, target_sorted, pred_order, weights):
        fn = _fast_numba if backend == "numba" else _fast_torch
        val, grad = fn(pred, target, taus, kappa, target_sorted, pred_order)
        if weights is None:
            w = torch.full_like(val, 1.0 / pred.shape[0])
        else:
            w = weights.detach().to(val.device, torch.float64)
            w = w / w.sum()
        ctx.save_for_backward((grad * w.unsqueeze(1).to(grad.device)).to(pred.dtype))
        return (val * w.to(val.device)).sum().to(pred.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        (g,) = ctx.saved_tensors
        return g * grad_out, None, None, None, None, None, None, None


BACKENDS = ("auto", "numba", "torch", "naive")


def quantile_huber_loss(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                        kappa: float = 1.0, backend: str = "auto", *,
                        target_sorted: bool = False,
                        pred_order: torch.Tensor | None = None,
                        sample_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Quantile Huber loss of Sec. 3.1.2 / Alg. 1 ("sum over i, mean over j", batch mean).

    ``pred`` (M, N) requires grad; ``target`` (M, N') is a constant; ``taus`` (N,) the
    levels tau_hat_i, or (M, N) levels drawn per sample (IQN; then the pairwise form
    runs). ``backend``: ``auto`` (numba on CPU, torch elsewhere), ``numba``,
    ``torch`` or ``naive`` (the pairwise reference). All give the same value and gradient up
    to floating-point rounding.

    Callers that already know the order may skip the sorts: ``target_sorted=True`` promises
    each target row is ascending; ``pred_order`` (M, N) int64 is an argsort of each ``pred``
    row (numba backend). A learner whose rows come from a small table sorts the table once
    instead of every sample (see ``QuantileAgent``). Wrong promises give wrong values.
    ``sample_weights`` (M,) turn the batch mean into sum_b w_b loss_b / sum_b w_b: a batch in
    which identical samples are merged into one row weighted by their count has exactly the
    loss and gradient of the full batch.
    """
    require(backend in BACKENDS, f"unknown loss backend {backend!r}; choose from {BACKENDS}")
    _check(pred, target, taus, kappa)
    if sample_weights is not None:
        require(sample_weights.shape == (pred.shape[0],), "sample_weights must have shape (M,)")
    if backend == "naive" or taus.dim() == 2:
        # Per-sample levels (IQN): the pairwise form. At IQN's N = N' = 64 its (M, N, N')
        # tensor is small, and the sorted-prefix algebra would need a sort per row anyway.
        return quantile_huber_loss_naive(pred, target, taus, kappa, sample_weights)
    if backend == "auto":
        backend = "numba" if (pred.device.type == "cpu" and _nb is not None) else "torch"
    if backend == "numba":
        require(_nb is not None, "the numba backend needs numba: pip install numba")
        require(pred.device.type == "cpu", "the numba backend runs on CPU tensors only")
    return _QuantileHuber.apply(pred, target, taus, float(kappa), backend, target_sorted,
                                pred_order, sample_weights)
