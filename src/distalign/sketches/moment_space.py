"""The space of moment sketches SF-LSVI can hold, and the way back into it.

SF-LSVI (dissertation Ch. 4, Alg. 3) regresses N normalized moments
psi_n = E[Z^n] / H^(n-1), n = 1..N, of return laws supported on [0, H]. A least-squares fit
is an unconstrained vector in R^N, but only vectors in the moment space -- moments of *some*
probability law on [0, H] -- are sketches of a return distribution. Deciding membership is
the truncated Hausdorff moment problem the chapter points to ("truncated moment problem",
Sec. 4.5); this module answers it exactly (up to a tolerance) and maps infeasible fits back
to the moments of an actual law.

Conventions shared by every function here:

* ``psi`` has shape (..., N), N >= 1; the last axis holds orders n = 1..N and every leading
  axis is a batch axis. The zeroth moment is always 1 and is never passed.
* ``normalized=True`` (the default) means psi[..., n-1] = E[Z^n] / H^(n-1), the chapter's
  normalized moments; ``normalized=False`` means raw moments E[Z^n].
* Internally everything is done on [0, 1] with unit moments mu_n = E[(Z/H)^n]; for normalized
  moments mu_n = psi_n / H, which is why least squares "in normalized moments" and "in unit
  moments" have the same minimiser (they differ by the constant factor H).
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.optimize import nnls

from distalign.errors import require

__all__ = [
    "feasibility_margin",
    "from_unit_moments",
    "grid_moment_matrix",
    "is_feasible",
    "project_moments",
    "project_moments_sequential",
    "to_unit_moments",
]

# Weight on the equality rows (total mass 1, and the mean when it is held fixed) in the
# weighted NNLS of :func:`project_moments`. Large enough that the equalities hold to ~1e-8 of
# the residual before the exact repair step, small enough to keep the stacked matrix
# well conditioned (its other rows are O(1)).
_EQUALITY_WEIGHT = 1e4


def _check_moments(psi: np.ndarray | list | tuple, H: float) -> np.ndarray:
    """Validate shape/finiteness of a moment array and the support bound; return float array."""
    arr = np.asarray(psi, dtype=float)
    require(np.isscalar(H) or np.ndim(H) == 0, f"H must be a scalar, got shape {np.shape(H)}")
    require(bool(np.isfinite(H)) and float(H) > 0, f"H must be a finite number > 0, got {H}")
    require(arr.ndim >= 1, "moments must have a last axis of orders n = 1..N, got a scalar")
    require(arr.shape[-1] >= 1, "need at least one moment (N >= 1), got an empty last axis")
    require(bool(np.all(np.isfinite(arr))), "moments must be finite (no NaN or inf)")
    return arr


def to_unit_moments(
    psi: np.ndarray | list | tuple, H: float, normalized: bool = True
) -> np.ndarray:
    """Rescale moments of a law on [0, H] to mu_n = E[(Z/H)^n], moments of Z/H on [0, 1].

    normalized: psi_n = E[Z^n]/H^(n-1) gives mu_n = psi_n / H; raw m_n = E[Z^n] gives
    mu_n = m_n / H^n. Working on [0, 1] makes every feasible entry lie in [0, 1].
    """
    arr = _check_moments(psi, H)
    if normalized:
        return arr / float(H)
    n = np.arange(1, arr.shape[-1] + 1)
    return arr / float(H) ** n


def from_unit_moments(
    mu: np.ndarray | list | tuple, H: float, normalized: bool = True
) -> np.ndarray:
    """Inverse of :func:`to_unit_moments`: unit moments of Z/H back to moments of Z."""
    arr = _check_moments(mu, H)
    if normalized:
        return arr * float(H)
    n = np.arange(1, arr.shape[-1] + 1)
    return arr * float(H) ** n


def _hausdorff_matrices(mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two Hankel matrices whose joint PSD-ness characterises moments of laws on [0, 1].

    With m = (1, mu_1, ..., mu_N):
      N = 2k:   A = [m_{i+j}]_{i,j=0..k},   B = [m_{i+j+1} - m_{i+j+2}]_{i,j=0..k-1}
      N = 2k+1: A = [m_{i+j+1}]_{i,j=0..k}, B = [m_{i+j} - m_{i+j+1}]_{i,j=0..k}
    A is the Hankel matrix of the measure (times x for odd N), B the localizing matrix of
    x(1 - x) (of 1 - x for odd N); these are the positivity conditions of the Hausdorff
    truncated moment problem (Krein & Nudelman 1977, *The Markov Moment Problem and
    Extremal Problems*, Ch. III; Curto & Fialkow 1991, "Recursiveness, positivity, and
    truncated moment problems", Houston J. Math. 17). N >= 1 keeps both blocks non-empty.
    """
    N = mu.shape[-1]
    m = np.concatenate([np.ones(mu.shape[:-1] + (1,)), mu], axis=-1)
    k = N // 2
    if N % 2 == 0:
        i = np.arange(k + 1)
        a = m[..., i[:, None] + i[None, :]]
        j = np.arange(k)
        idx = j[:, None] + j[None, :]
        b = m[..., idx + 1] - m[..., idx + 2]
    else:
        i = np.arange(k + 1)
        idx = i[:, None] + i[None, :]
        a = m[..., idx + 1]
        b = m[..., idx] - m[..., idx + 1]
    return a, b


def _scaled_min_eig(mat: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue over max(1, spectral radius), batched (a relative PSD test).

    The floor 1 is the zeroth moment: it sets the natural scale of unit moments, so a law
    near delta_0 (all entries tiny) is not judged relative to its own tiny spectrum.
    """
    eig = np.linalg.eigvalsh(mat)
    scale = np.maximum(1.0, np.max(np.abs(eig), axis=-1))
    return eig[..., 0] / scale


def feasibility_margin(
    psi: np.ndarray | list | tuple, H: float, normalized: bool = True
) -> np.ndarray:
    """Smallest scaled eigenvalue of the two Hausdorff matrices; >= 0 iff feasible.

    Why a margin and not just a yes/no: its sign decides membership of the moment space
    (truncated Hausdorff moment problem, see :func:`is_feasible`) and its size says how far
    inside the space the vector is. It is (numerically) 0 exactly on the boundary, i.e. for
    moments of laws with at most ~N/2 atoms, whose representing measure is then unique
    (determinate); strictly positive margins are interior points, which have infinitely
    many representing laws, among them a density (needed by maximum entropy).
    Returns an array of shape psi.shape[:-1].
    """
    mu = to_unit_moments(psi, H, normalized)
    a, b = _hausdorff_matrices(mu)
    return np.minimum(_scaled_min_eig(a), _scaled_min_eig(b))


def is_feasible(
    psi: np.ndarray | list | tuple,
    H: float,
    tol: float = 1e-9,
    normalized: bool = True,
) -> np.ndarray:
    """Whether (1, m_1, ..., m_N) is the moment sequence of a probability law on [0, H].

    Rescales to [0, 1] and applies the truncated Hausdorff moment conditions (Krein &
    Nudelman 1977, Ch. III; Curto & Fialkow 1991): with m_0 = 1,
      N = 2k:   [m_{i+j}]_{0..k} >= 0  and  [m_{i+j+1} - m_{i+j+2}]_{0..k-1} >= 0,
      N = 2k+1: [m_{i+j+1}]_{0..k} >= 0  and  [m_{i+j} - m_{i+j+1}]_{0..k} >= 0,
    (">= 0" = positive semidefinite). On a compact interval these are necessary *and*
    sufficient, with semidefiniteness (not definiteness) allowed, because the moment cone of
    [0, 1] is closed. For N = 1 they reduce to 0 <= m_1 <= 1, for N = 2 to
    m_1^2 <= m_2 <= m_1 (variance >= 0 and E[Z^2] <= H E[Z]).

    Boundary cases: a law with few atoms (at most about N/2, counting an atom at 0 or H as
    half) gives singular matrices, smallest eigenvalue 0 up to rounding; ``tol`` (relative
    to max(1, spectral radius), see :func:`feasibility_margin`) accepts these, so moments
    of delta_0, delta_H or any k-atom law computed in floating point test feasible. The
    price is that vectors infeasible by less than ``tol`` are accepted too. Interior
    points can have small margins as well (uniform law: 2e-6 at N = 8, Beta(2, 5): 5e-7,
    since Hausdorff-Hankel matrices are Hilbert-like), so ``tol`` must stay well below
    those for the boundary/interior distinction (not needed here) to be meaningful.

    Returns a bool array of shape psi.shape[:-1] (a numpy bool scalar for one vector).
    """
    require(bool(np.isfinite(tol)) and tol >= 0, f"tol must be finite and >= 0, got {tol}")
    return feasibility_margin(psi, H, normalized) >= -tol


def grid_moment_matrix(n_moments: int, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Uniform grid u_j on [0, 1] and the matrix A[n, j] = u_j^n, n = 0..N.

    A @ p is the unit-moment vector (1, mu_1..mu_N) of the law sum_j p_j delta_{u_j}.
    """
    require(n_moments >= 1, f"need at least one moment (N >= 1), got {n_moments}")
    require(grid >= 2, f"grid must have at least 2 points, got {grid}")
    u = np.linspace(0.0, 1.0, int(grid))
    return u, u[None, :] ** np.arange(n_moments + 1)[:, None]


def _project_row(
    mu: np.ndarray, u: np.ndarray, A: np.ndarray, fix_first: bool
) -> np.ndarray:
    """Unit moments of the grid law nearest (least squares) to ``mu``; see project_moments."""
    w = _EQUALITY_WEIGHT
    target = np.concatenate([[1.0], mu])
    if fix_first:
        c = float(np.clip(mu[0], 0.0, 1.0))
        target[1] = c
        weights = np.ones(A.shape[0])
        weights[:2] = w
    else:
        c = None
        weights = np.ones(A.shape[0])
        weights[0] = w
    p, _ = nnls(A * weights[:, None], target * weights, maxiter=50 * A.shape[1])
    # Exact repair: the weighting method satisfies the equalities only to O(1/w^2); restore
    # them so that the result is exactly (up to rounding) the moment vector of a law.
    total = p.sum()
    if total <= 0.0:  # cannot happen with w >> 1, but never divide by zero
        p = np.zeros_like(p)
        p[0] = 1.0
        total = 1.0
    p = p / total
    if c is not None:
        mean = float(u @ p)
        if mean > c:  # mix with delta_0: (1 - t) mean = c
            t = (mean - c) / mean
            p = (1.0 - t) * p
            p[0] += t
        elif mean < c:  # mix with delta_1: (1 - t) mean + t = c
            t = (c - mean) / (1.0 - mean)
            p = (1.0 - t) * p
            p[-1] += t
    out = A[1:] @ p
    if c is not None:
        out[0] = c  # equal to u @ p up to rounding; the caller re-imposes it in input units
    return out


def project_moments(
    psi: np.ndarray | list | tuple,
    H: float,
    fix_first: bool = True,
    grid: int = 257,
    normalized: bool = True,
    tol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray]:
    """Map infeasible moment rows to moments of the nearest law on a grid of [0, H].

    Why: SF-LSVI's least-squares moment regression can leave the moment space; downstream
    code (distribution reconstruction, risk measures) needs the moments of an actual law.
    Rows that pass :func:`is_feasible` (with ``tol``) are returned bit-for-bit unchanged;
    each infeasible row is replaced by the moment vector of the probability law
    p on the uniform grid {j H / (grid - 1)} minimising ||psi(p) - psi||_2 in normalized
    moments (a discretised projection onto the truncated Hausdorff moment space). With
    ``fix_first`` the mean is constrained to clip(psi_1, 0, H) and is excluded from the
    objective: in SF-LSVI the first moment (plus bonus) is the Q-value that picks the greedy
    action, so the projection must not move it.

    Solver: the equality-constrained NNLS "weighting method" (Lawson & Hanson 1974,
    *Solving Least Squares Problems*, Ch. 22) with scipy.optimize.nnls -- the sum-to-one row
    (and the mean row) are multiplied by 1e4 and stacked on the moment rows. NNLS is an
    exact active-set method, typically 10-100 us here, and its solutions are sparse
    (<= N + 1 atoms), as the nearest point of a moment space lies on its boundary. SLSQP on
    257 variables is orders of magnitude slower, and lsq_linear takes only bounds, not
    equalities. The small residual violation of the equalities is then repaired exactly
    (renormalise; mix in an atom at 0 or H to put the mean back at its target), so the
    output is by construction the moment vector of a law on [0, H] -- feasible up to
    floating-point rounding of the sums.

    Returns (projected, changed_mask): projected has the shape and normalisation of
    ``psi``; changed_mask (shape psi.shape[:-1]) marks the rows that were replaced.
    """
    require(int(grid) == grid and grid >= 2, f"grid must be an integer >= 2, got {grid}")
    arr = _check_moments(psi, H)
    changed = ~is_feasible(arr, H, tol=tol, normalized=normalized)
    out = arr.copy()
    if not np.any(changed):
        return out, changed
    N = arr.shape[-1]
    u, A = grid_moment_matrix(N, int(grid))
    flat_mu = to_unit_moments(arr, H, normalized).reshape(-1, N)
    flat_out = out.reshape(-1, N)
    for r in np.flatnonzero(changed.reshape(-1)):
        mu_r = _project_row(flat_mu[r], u, A, fix_first)
        flat_out[r] = from_unit_moments(mu_r, H, normalized)
        if fix_first:  # psi_1 = E[Z] in both normalisations; keep it bit-for-bit
            flat_out[r, 0] = min(max(float(arr.reshape(-1, N)[r, 0]), 0.0), float(H))
    return flat_out.reshape(arr.shape), changed


def project_moments_sequential(
    psi: np.ndarray | list | tuple, H: float, normalized: bool = True, tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """Clip mu_1, then each mu_n into its feasible interval given the (clipped) mu_1..mu_{n-1}.

    Given an interior prefix, the moments mu_n of laws on [0, 1] sharing mu_1..mu_{n-1} fill
    an interval [mu_n^-, mu_n^+] (canonical moments; Dette & Studden 1997, *The Theory of
    Canonical Moments*, Ch. 1). Its ends are where the Hausdorff matrix of order n whose
    corner holds mu_n (see :func:`_hausdorff_matrices`) becomes singular; that matrix is
    affine in the corner, so each end is a Schur complement:
      n = 2k:   mu_n >= v^T M^+ v of [m_{i+j}]_{0..k},
                mu_n <= mu_{n-1} - v^T M^+ v of [m_{i+j+1} - m_{i+j+2}]_{0..k-1};
      n = 2k+1: mu_n >= v^T M^+ v of [m_{i+j+1}]_{0..k},
                mu_n <= mu_{n-1} - v^T M^+ v of [m_{i+j} - m_{i+j+1}]_{0..k}.
    The result is feasible, keeps psi_1 (clipped to [0, H]) and keeps every lower moment the
    input already had right; it is the projection in the lexicographic order of the moments
    (lower moments first: they are estimated better and matter more), not the Euclidean one
    of :func:`project_moments` -- and costs a few batched 3x3..7x7 solves instead of an NNLS
    per row, which is what lets SF-LSVI check every greedy moment vector every episode.
    Feasible rows (within ``tol`` of each interval) come back unchanged.

    Returns (projected, changed_mask) like :func:`project_moments`.
    """
    arr = _check_moments(psi, H)
    return _sequential(arr, float(H), normalized, tol)


@numba.njit(cache=True)
def _schur_nb(A: np.ndarray, size: int) -> float:
    """v^T (M + eps I)^-1 v for the leading ``size`` x ``size`` block [[M, v], [v^T, c]] of A:
    given M >= 0, that block is PSD iff c >= this (Schur complement). A relative ridge eps
    stands in for a pseudo-inverse when M is (near) singular, i.e. when the prefix lies on the
    boundary of the moment space; it loosens the bound by O(1e-13). Gaussian elimination with
    partial pivoting (a 2x2 closed form loses too much precision near the boundary)."""
    d = size - 1
    if d <= 0:
        return 0.0
    M = np.empty((d, d))
    x = np.empty(d)
    tr = 0.0
    for i in range(d):
        for j in range(d):
            M[i, j] = A[i, j]
        x[i] = A[i, d]
        tr += A[i, i]
    eps = 1e-13 * max(tr, 1e-3)
    for i in range(d):
        M[i, i] += eps
    v = x.copy()
    for c in range(d):
        p = c
        for i in range(c + 1, d):
            if abs(M[i, c]) > abs(M[p, c]):
                p = i
        if p != c:
            for j in range(d):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            x[c], x[p] = x[p], x[c]
        piv = M[c, c] if M[c, c] != 0.0 else 1e-300
        for i in range(c + 1, d):
            f = M[i, c] / piv
            for j in range(c, d):
                M[i, j] -= f * M[c, j]
            x[i] -= f * x[c]
    for i in range(d - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, d):
            acc -= M[i, j] * x[j]
        x[i] = acc / (M[i, i] if M[i, i] != 0.0 else 1e-300)
    out = 0.0
    for i in range(d):
        out += v[i] * x[i]
    return out


@numba.njit(cache=True)
def _sequential_rows(m: np.ndarray, tol: float, changed: np.ndarray) -> None:
    """In place on unit moments m[r, 0..N] (m[r, 0] = 1): the clipping loop of
    :func:`project_moments_sequential`, row by row."""
    R, N1 = m.shape
    A = np.empty((N1, N1))
    for r in range(R):
        for n in range(1, N1):
            k = n // 2
            if n % 2 == 0:
                for i in range(k + 1):
                    for j in range(k + 1):
                        A[i, j] = m[r, i + j]
                lo = _schur_nb(A, k + 1)
                for i in range(k):
                    for j in range(k):
                        A[i, j] = m[r, i + j + 1] - m[r, i + j + 2]
                hi = m[r, n - 1] - _schur_nb(A, k)
            else:
                for i in range(k + 1):
                    for j in range(k + 1):
                        A[i, j] = m[r, i + j + 1]
                lo = _schur_nb(A, k + 1)
                for i in range(k + 1):
                    for j in range(k + 1):
                        A[i, j] = m[r, i + j] - m[r, i + j + 1]
                hi = m[r, n - 1] - _schur_nb(A, k + 1)
            if hi < lo:
                hi = lo
            if m[r, n] < lo - tol:
                m[r, n] = lo
                changed[r] = True
            elif m[r, n] > hi + tol:
                m[r, n] = hi
                changed[r] = True


@numba.njit(cache=True)
def _psd_nb(A: np.ndarray, size: int, tol: float) -> bool:
    """Whether the leading block is PSD up to tol * max(1, trace): a Cholesky of the shifted
    block (trace >= spectral radius for a PSD block, so this is at least as lenient as
    :func:`is_feasible`'s relative test)."""
    if size == 0:
        return True
    tr = 0.0
    for i in range(size):
        tr += A[i, i]
    shift = tol * max(1.0, abs(tr))
    L = np.zeros((size, size))
    for j in range(size):
        acc = A[j, j] + shift
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if acc < 0.0:
            return False
        L[j, j] = np.sqrt(acc)
        for i in range(j + 1, size):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j] if L[j, j] > 0.0 else 0.0
    return True


@numba.njit(cache=True)
def _feasible_rows(m: np.ndarray, tol: float, rows: np.ndarray) -> np.ndarray:
    """Hausdorff conditions (see :func:`_hausdorff_matrices`) for unit moments m[r, 0..N]."""
    N = m.shape[1] - 1
    k = N // 2
    A = np.empty((k + 1, k + 1))
    ok = np.ones(rows.size, dtype=np.bool_)
    for t in range(rows.size):
        r = rows[t]
        if N % 2 == 0:
            for i in range(k + 1):
                for j in range(k + 1):
                    A[i, j] = m[r, i + j]
            good = _psd_nb(A, k + 1, tol)
            for i in range(k):
                for j in range(k):
                    A[i, j] = m[r, i + j + 1] - m[r, i + j + 2]
            good = good and _psd_nb(A, k, tol)
        else:
            for i in range(k + 1):
                for j in range(k + 1):
                    A[i, j] = m[r, i + j + 1]
            good = _psd_nb(A, k + 1, tol)
            for i in range(k + 1):
                for j in range(k + 1):
                    A[i, j] = m[r, i + j] - m[r, i + j + 1]
            good = good and _psd_nb(A, k + 1, tol)
        ok[t] = good
    return ok


def _sequential(arr: np.ndarray, H: float, normalized: bool, tol: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_moments_sequential` on validated input (the learner's inner loop)."""
    N = arr.shape[-1]
    scale = np.full(N, H) if normalized else H ** (np.arange(N) + 1.0)
    flat = arr.reshape(-1, N)
    m = np.empty((flat.shape[0], N + 1))
    m[:, 0] = 1.0
    m[:, 1:] = flat / scale
    changed = np.zeros(flat.shape[0], dtype=np.bool_)
    _sequential_rows(m, tol, changed)
    out = flat.copy()
    if changed.any():
        out[changed] = m[changed, 1:] * scale
        out[changed, 0] = np.clip(flat[changed, 0], 0.0, H)
        if N >= 4:
            # For n >= 4 the bounds need a (ridged) elimination; once a moment sits on an end
            # of its interval the law is determined (few atoms) and later bounds are 0/0 in
            # floating point. Rows left infeasible (a few percent of random vectors at N = 8,
            # none seen at N = 4) go to the grid projection. For N <= 3 the bounds are closed
            # forms (1x1 blocks) that stay exact on the boundary.
            m[:, 1:] = out / scale
            rows = np.flatnonzero(changed)
            still = np.zeros_like(changed)
            still[rows] = ~_feasible_rows(m, 1e-9, rows)
            if still.any():
                out[still] = project_moments(flat[still], H, fix_first=True,
                                             normalized=normalized)[0]
    return out.reshape(arr.shape), changed.reshape(arr.shape[:-1])
