"""Numerical decisions of Bellman closedness (Def. 4.3.2) and Bellman unbiasedness
(Def. 4.3.4) for any :class:`~distalign.sketches.functionals.Sketch`.

Both decisions have a *refuting* half that does not trust the sketch's own operator or
estimator, and a *confirming* half that checks what the sketch supplies:

Closedness. By Lemma B.3.3, if psi is closed then psi(T eta) with
T eta = (B_{r,gamma})# sum_i nu_i eta_i is a function of (r, nu, psi(eta_1), ..., psi(eta_m)).
So two collections with psi(eta_i) = psi(eta'_i) for every i but psi(T eta) != psi(T eta')
refute closedness (App. B.3.3, Example 2). The partner eta'_1 is generated without asking
the sketch (:func:`find_partner`); the other components are shared. A supplied operator is
checked against exact psi(T eta) on random instances.

Unbiasedness. With finitely many next states whose sampled sketches v_s = psi(zeta_s),
zeta_s = (B_r)# eta(s), are fixed, any estimator from k i.i.d. samples may be symmetrised
(the samples are exchangeable), so it is a vector phi(alpha) indexed by multisets alpha of
size k over the *distinct sketch values* (the estimator sees values, not states), and
E_P[phi] = sum_alpha k!/prod(alpha!) prod_g P_g^{alpha_g} phi(alpha), a polynomial in P.
Unbiasedness on a set of transition vectors P is the linear system A phi = target; its least
squares residual is the distance to the nearest estimator. A residual above tolerance for
one instance is a certificate that no unbiased estimator from k samples exists, hence none
from fewer (an estimator may ignore samples). As zeta_s ranges over every law when eta does,
r = 0 loses nothing here. Instances deliberately include next states with *equal* sketch
values but different laws (again :func:`find_partner`): that is what separates e.g. the
variance alone (same variance, different means: the mixture variance varies with P while phi
cannot) from mean-variance. Supplied estimators are also checked by Monte Carlo with
Bonferroni-corrected confidence intervals and by exact enumeration over k-tuples.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from itertools import combinations_with_replacement
from math import comb

import numpy as np
from scipy.stats import norm

from distalign.errors import require
from distalign.sketches.distribution import DiscreteDist, mixture, random_discrete, w1
from distalign.sketches.functionals import Sketch, exact_expectation, multinomial


def rel_gap(a, b) -> float:
    """max |a - b| / (1 + max |b|): the scale-aware sketch distance used throughout."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


def _dist_dict(d: DiscreteDist) -> dict:
    return {"atoms": d.atoms.tolist(), "probs": d.probs.tolist()}


# ---------------------------------------------------------------------------------------
# same-sketch partners
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Partner:
    dist: DiscreteDist
    residual: float  # rel_gap(psi(partner), psi(dist))
    method: str  # "perturb" | "lsq-support" | "lsq-joint"


def _softmax(theta: np.ndarray) -> np.ndarray:
    e = np.exp(theta - theta.max())
    return e / e.sum()


def gauss_newton(f, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_iter: int = 40,
                 ftol: float = 1e-15) -> np.ndarray:
    """Minimum-norm Gauss-Newton for an (under-determined) system f(x) = 0 inside a box.

    Steps dx = -J^+ f with a forward-difference Jacobian and step halving; the minimum-norm
    step converges quadratically on smooth under-determined systems and in one step on
    piecewise-linear ones (max, quantile atoms), where scipy's trust region needed ~100
    iterations to reach 1e-12.
    """
    x = np.clip(np.asarray(x0, dtype=np.float64), lo, hi)
    fx = f(x)
    nf = float(np.linalg.norm(fx))
    for _ in range(max_iter):
        if nf <= ftol:
            break
        h = 1e-7 * np.maximum(1.0, np.abs(x))
        jac = np.empty((fx.size, x.size))
        for j in range(x.size):
            xj = x.copy()
            xj[j] += h[j]
            jac[:, j] = (f(xj) - fx) / h[j]
        dx = -np.linalg.lstsq(jac, fx, rcond=None)[0]
        step, improved = 1.0, False
        while step > 1e-4:
            xn = np.clip(x + step * dx, lo, hi)
            fn = f(xn)
            nn = float(np.linalg.norm(fn))
            if nn < nf:
                x, fx, nf, improved = xn, fn, nn, True
                break
            step *= 0.5
        if not improved:
            break
    return x


def find_partner(sketch: Sketch, dist: DiscreteDist, rng: np.random.Generator,
                 low: float = 0.0, high: float = 4.0, tol: float = 1e-10, starts: int = 2,
                 max_iter: int = 40) -> Partner | None:
    """A law eta' != eta with psi(eta') = psi(eta) (to ``tol``), found from psi alone.

    1. Perturb the probabilities on the same support (p' = (1 - t) p + t q, q ~ Dirichlet):
       keeps piecewise-constant sketches (quantiles, median, max, min) exactly.
    2. Least squares (:func:`gauss_newton`) over the simplex (softmax parametrisation) on the
       support augmented by fresh atoms, so the solution set has positive dimension.
    3. Least squares over atoms and probabilities jointly (the support itself moves, which
       max/min and moments need), from random starts.
    Only residual <= ``tol`` with W1(eta', eta) > 1e-6 is accepted.
    """
    target = sketch(dist)

    def resid(d: DiscreteDist) -> float:
        return rel_gap(sketch(d), target)

    def accept(d: DiscreteDist, method: str) -> Partner | None:
        res = resid(d)
        if res <= tol and w1(d, dist) > 1e-6:
            return Partner(d, res, method)
        return None

    n = len(dist)
    if n >= 2:
        for t in (0.5, 0.2, 0.05):
            q = rng.dirichlet(np.ones(n))
            got = accept(DiscreteDist(dist.atoms, (1 - t) * dist.probs + t * q), "perturb")
            if got is not None:
                return got
    scale = 1.0 + float(np.max(np.abs(target)))
    n_extra = max(2, sketch.dim + 2 - n)
    for _ in range(starts):
        atoms = np.concatenate([dist.atoms, rng.uniform(low, high, n_extra)])

        def f_probs(theta, atoms=atoms):
            d = DiscreteDist(atoms, _softmax(theta), drop_zeros=False)
            return (sketch(d) - target) / scale

        theta = gauss_newton(f_probs, np.log(rng.dirichlet(np.ones(atoms.size))),
                             np.full(atoms.size, -30.0), np.full(atoms.size, 30.0),
                             max_iter=max_iter)
        got = accept(DiscreteDist(atoms, _softmax(theta)), "lsq-support")
        if got is not None:
            return got
    for _ in range(starts):
        m = sketch.dim + 2 + int(rng.integers(0, 3))

        def f_joint(x, m=m):
            d = DiscreteDist(x[:m], _softmax(x[m:]), drop_zeros=False)
            return (sketch(d) - target) / scale

        lo = np.concatenate([np.full(m, low), np.full(m, -30.0)])
        hi = np.concatenate([np.full(m, high), np.full(m, 30.0)])
        x0 = np.concatenate([np.sort(rng.uniform(low, high, m)),
                             np.log(rng.dirichlet(np.ones(m)))])
        x = gauss_newton(f_joint, x0, lo, hi, max_iter=max_iter)
        got = accept(DiscreteDist(x[:m], _softmax(x[m:])), "lsq-joint")
        if got is not None:
            return got
    return None


# ---------------------------------------------------------------------------------------
# Bellman closedness
# ---------------------------------------------------------------------------------------
@dataclass
class ClosednessResult:
    sketch: str
    gamma: float
    verdict: bool | None  # True closed, False refuted, None undecided
    reason: str
    operator_max_error: float | None  # rel. error of the supplied T_psi (None: none supplied)
    operator_instances: int
    partners_found: int
    partner_attempts: int
    max_partner_residual: float | None
    counterexample: dict | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def _random_dist(rng, low, high, max_atoms, min_atoms=1) -> DiscreteDist:
    return random_discrete(rng, int(rng.integers(min_atoms, max_atoms + 1)), low, high)


def check_closedness(sketch: Sketch, rng: np.random.Generator, trials: int = 12,
                     gamma: float = 1.0, configs: int = 4, n_verify: int = 30,
                     low: float = 0.0, high: float = 4.0, max_atoms: int = 5,
                     tol: float = 1e-10, gap_tol: float = 1e-6,
                     op_tol: float = 1e-8) -> ClosednessResult:
    """Decide Def. 4.3.2 for ``sketch`` under B_{r,gamma}, r ~ U[0, 1].

    (a) Refute: for ``trials`` random eta_1 find a partner eta'_1 (:func:`find_partner`) and,
    for ``configs`` random (m, eta_2..eta_m, nu, r), compare psi(T eta) with psi(T eta')
    (Lemma B.3.3): a relative gap > ``gap_tol`` (10^4 x the partner tolerance) is a
    counterexample; the largest gap over the configurations of the first partner that has one
    is reported. (b) Confirm: the supplied ``sketch.bellman`` against exact psi(T eta)
    on ``n_verify`` random instances. Verdict: counterexample -> False; operator verified and
    no counterexample -> True; otherwise None.
    """
    require(trials >= 0 and configs >= 1 and n_verify >= 0, "trials/configs/n_verify invalid")
    require(np.isfinite(gamma), f"gamma must be finite, got {gamma}")
    op_err: float | None = 0.0 if n_verify > 0 else None
    n_op = 0
    for _ in range(n_verify):
        m = int(rng.integers(1, 4))
        ds = [_random_dist(rng, low, high, max_atoms) for _ in range(m)]
        w = rng.dirichlet(np.ones(m))
        r = float(rng.uniform(0.0, 1.0))
        got = sketch.bellman(r, w, np.array([sketch(d) for d in ds]), gamma)
        if got is None:
            op_err = None
            break
        op_err = max(op_err, rel_gap(got, sketch(mixture(ds, w).affine(r, gamma))))
        n_op += 1

    found = attempts = 0
    max_res: float | None = None
    counter = None
    for _ in range(trials):
        if counter is not None:
            break
        base = _random_dist(rng, low, high, max_atoms, min_atoms=2)
        attempts += 1
        partner = find_partner(sketch, base, rng, low, high, tol=tol)
        if partner is None:
            continue
        found += 1
        max_res = partner.residual if max_res is None else max(max_res, partner.residual)
        for _ in range(configs):
            m = int(rng.integers(1, 4))
            others = [_random_dist(rng, low, high, max_atoms) for _ in range(m - 1)]
            w = rng.dirichlet(np.ones(m))
            r = float(rng.uniform(0.0, 1.0))
            t1 = sketch(mixture([base, *others], w).affine(r, gamma))
            t2 = sketch(mixture([partner.dist, *others], w).affine(r, gamma))
            gap = rel_gap(t2, t1)
            if gap > gap_tol and (counter is None or gap > counter["gap"]):
                counter = {
                    "eta_1": _dist_dict(base), "eta_1_partner": _dist_dict(partner.dist),
                    "others": [_dist_dict(d) for d in others], "weights": w.tolist(),
                    "r": r, "gamma": float(gamma), "psi_eta_1": sketch(base).tolist(),
                    "psi_partner": sketch(partner.dist).tolist(),
                    "partner_residual": partner.residual, "partner_method": partner.method,
                    "psi_T_eta": t1.tolist(), "psi_T_partner": t2.tolist(), "gap": gap,
                }

    op_ok = op_err is not None and op_err <= op_tol
    if counter is not None:
        verdict = False
        reason = (f"counterexample (Lemma B.3.3): equal sketches (residual "
                  f"{counter['partner_residual']:.1e}) but psi(T eta) differs by "
                  f"{counter['gap']:.2e}")
        if op_ok:
            reason += "; WARNING: the supplied operator also verified (inconsistent)"
    elif op_ok:
        verdict = True
        reason = (f"operator exact to {op_err:.1e} on {n_op} instances; no counterexample "
                  f"from {found} same-sketch partners")
    elif op_err is not None:
        verdict = None
        reason = f"supplied operator is wrong (error {op_err:.2e}) and no counterexample found"
    else:
        verdict = None
        reason = f"no operator supplied and no counterexample from {found} partners"
    return ClosednessResult(sketch.name, float(gamma), verdict, reason, op_err, n_op, found,
                            attempts, max_res, counter)


# ---------------------------------------------------------------------------------------
# Bellman unbiasedness
# ---------------------------------------------------------------------------------------
@dataclass
class UnbiasednessResult:
    sketch: str
    verdict: bool | None  # True BU; False not BU for k <= k_max (``refuted_for`` says which)
    reason: str
    existence: dict  # least-squares residuals per k (the estimator-free decision)
    estimator_mc: dict | None  # Monte Carlo / exact test of the supplied estimator
    plugin_bias: dict | None = None  # exact bias of the natural plug-in, per k
    notes: list[str] = field(default_factory=list)
    k_max: int = 0  # the largest sample size the existence decision examined
    # with verdict False: "any k" when the certificate covers every sample size (a polynomial
    # sketch refuted at k = its degree, or a target that moves while every sampled sketch
    # keeps its law), else "k <= k_max"; None otherwise
    refuted_for: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def transition_grid(m: int, n_interior: int, rng: np.random.Generator) -> np.ndarray:
    """Transition vectors P on the m-simplex: vertices, points on every edge, and Dirichlet
    interior points. The boundary matters: a next state with P_s = 0 is unreachable, and a
    sketch such as max jumps there while E_P[phi] is a polynomial."""
    pts = [np.eye(m)]
    for i in range(m):
        for j in range(i + 1, m):
            for t in (0.2, 0.5, 0.8, float(rng.uniform(0.05, 0.95))):
                p = np.zeros(m)
                p[i], p[j] = t, 1.0 - t
                pts.append(p[None])
    pts.append(rng.dirichlet(np.ones(m), size=n_interior))
    return np.concatenate(pts)


def _group_values(values: np.ndarray, tol: float) -> np.ndarray:
    """Group index per state: states whose sketch values agree (rel. ``tol``) look the same
    to any estimator."""
    groups = np.full(values.shape[0], -1)
    reps: list[np.ndarray] = []
    for s, v in enumerate(values):
        for g, rep in enumerate(reps):
            if rel_gap(v, rep) <= tol:
                groups[s] = g
                break
        else:
            groups[s] = len(reps)
            reps.append(v)
    return groups


def existence_residuals(sketch: Sketch, dists: list[DiscreteDist], ks, grid: np.ndarray,
                        group_tol: float = 1e-8) -> dict[int, float]:
    """For each k, the smallest relative RMS residual of A phi = target over all symmetric
    estimators phi of k sampled sketches, on the transition vectors ``grid`` (rows).

    target[p] = psi(sum_s P_s zeta_s); A[p, alpha] = k!/prod(alpha!) prod_g P_g^{alpha_g} with
    P_g the total probability of the states in sketch-value group g. Each component of phi
    is an independent unknown vector, so each component is solved separately; the reported
    residual is the worst component. ~0: an unbiased estimator exists on this instance
    (and grid); > tol: none exists (certificate).
    """
    values = np.array([sketch(d) for d in dists])
    groups = _group_values(values, group_tol)
    n_g = int(groups.max()) + 1
    onehot = np.zeros((len(dists), n_g))
    onehot[np.arange(len(dists)), groups] = 1.0
    pg = grid @ onehot
    target = np.array([sketch(mixture(dists, p)) for p in grid])
    scale = max(float(np.max(np.abs(target))), 1e-12)
    out = {}
    for k in ks:
        cols = []
        for ms in combinations_with_replacement(range(n_g), int(k)):
            counts = np.bincount(np.array(ms, dtype=int), minlength=n_g)
            cols.append(multinomial(counts) * np.prod(pg ** counts[None, :], axis=1))
        a = np.stack(cols, axis=1)
        require(a.shape[0] > a.shape[1],
                f"grid of {a.shape[0]} points cannot decide {a.shape[1]} unknowns")
        sol, *_ = np.linalg.lstsq(a, target, rcond=None)
        res = a @ sol - target
        out[int(k)] = float(np.max(np.sqrt(np.mean(res ** 2, axis=0))) / scale)
    return out


def default_k_max(sketch: Sketch, fallback: int = 4) -> int:
    """The sample size at which the existence decision is complete, where one is known.

    If psi(sum_s P_s zeta_s) is a polynomial of degree D in P (``sketch.polynomial_degree``)
    and some estimator from k samples is unbiased, one from D samples is: the target is then
    a function of the group totals P_g alone (E_P[phi] is, for every k), hence a polynomial of
    degree <= D in them, and the expectations of estimators from D samples span every
    homogeneous degree-D polynomial in P_g, which on the simplex is every polynomial of degree
    <= D. So k_max = D decides for every k; otherwise ``fallback``, and a refutation holds
    only for k <= fallback."""
    deg = sketch.polynomial_degree
    return int(deg) if deg is not None else int(fallback)


def _split_gap(sketch: Sketch, dists: list[DiscreteDist], grid: np.ndarray) -> float:
    """How far the target moves when mass moves between states 0 and 1, which have the same
    sketch value (so every estimator's law stays put): max rel. gap over the grid between
    psi(mixture at P) and psi(mixture at P with P_0, P_1 swapped). Positive: no estimator from
    any number of samples is unbiased."""
    swapped = grid.copy()
    swapped[:, [0, 1]] = grid[:, [1, 0]]
    return max(rel_gap(sketch(mixture(dists, q)), sketch(mixture(dists, p)))
               for p, q in zip(grid, swapped, strict=True))


def check_unbiasedness(sketch: Sketch, rng: np.random.Generator, ks=(1, 2, 3, 5),
                       n_mc: int = 4000, instances: int = 4, k_max: int | None = None,
                       n_states: int = 3, alpha: float = 0.01, tol: float = 1e-8,
                       low: float = 0.0, high: float = 4.0, max_atoms: int = 4,
                       split_tol: float = 1e-6) -> UnbiasednessResult:
    """Decide Def. 4.3.4 for ``sketch``.

    (b) existence, estimator-free: :func:`existence_residuals` for k = 1..``k_max`` on
    ``instances`` instances of ``n_states`` next states (every other instance has two states
    with equal sketches, from :func:`find_partner`, and on those the target is also compared
    with mass moved between the two: :func:`_split_gap`). ``k_max=None`` takes
    :func:`default_k_max`. (a) the supplied estimator: Monte Carlo bias over ``n_mc`` draws of
    k next states for each k in ``ks`` with k >= its minimum (the minimum itself if no k in
    ``ks`` reaches it), a two-sided (1 - ``alpha``) interval Bonferroni-corrected over
    instances x k x components, plus the exact bias by enumerating all k-tuples. The plug-in's
    exact bias is reported for illustration.

    Verdict: certificate of non-existence at k_max -> False, "not BU up to k = k_max"
    (``refuted_for`` = "k <= k_max"), widened to "any k" when ``k_max`` is at least the
    sketch's polynomial degree or the split gap exceeds ``split_tol``; estimator passes and no
    certificate -> True; otherwise None.
    """
    require(len(ks) >= 1 and all(int(k) == k and k >= 1 for k in ks),
            f"ks must be positive integers, got {ks}")
    if k_max is None:
        k_max = default_k_max(sketch)
    require(int(k_max) == k_max and k_max >= 1, f"k_max must be >= 1, got {k_max}")
    require(n_mc >= 2 and instances >= 1 and n_states >= 2, "n_mc/instances/n_states invalid")
    require(0 < alpha < 1, f"alpha must lie in (0, 1), got {alpha}")
    notes: list[str] = []

    # (b) existence of any unbiased estimator ---------------------------------------------
    k_range = list(range(1, int(k_max) + 1))
    n_unknown = comb(n_states + k_max - 1, k_max)
    worst = dict.fromkeys(k_range, 0.0)
    collisions = 0
    split = 0.0
    for i in range(instances):
        dists = [_random_dist(rng, low, high, max_atoms, min_atoms=2) for _ in range(n_states)]
        partner = find_partner(sketch, dists[0], rng, low, high) if i % 2 == 1 else None
        if partner is not None:
            dists[1] = partner.dist
            collisions += 1
        grid = transition_grid(n_states, 2 * n_unknown + 10, rng)
        for k, v in existence_residuals(sketch, dists, k_range, grid).items():
            worst[k] = max(worst[k], v)
        if partner is not None:
            split = max(split, _split_gap(sketch, dists, grid))
    k_min = next((k for k in k_range if worst[k] <= tol), None)
    degree = sketch.polynomial_degree
    existence = {"k": k_range, "max_rel_residual": [worst[k] for k in k_range], "tol": tol,
                 "k_min_unbiased": k_min, "instances": instances,
                 "instances_with_equal_sketches": collisions, "n_states": n_states,
                 "split_gap": split if collisions else None, "polynomial_degree": degree,
                 "complete": degree is not None and k_max >= degree}
    certificate = worst[k_range[-1]] > tol
    refuted_for = None
    if certificate:
        every_k = existence["complete"] or split > split_tol
        refuted_for = "any k" if every_k else f"k <= {k_range[-1]}"

    # (a) the supplied estimator, and (c) the plug-in --------------------------------------
    mc = None
    plugin_bias = None
    inst = []
    for _ in range(instances):
        etas = [_random_dist(rng, low, high, max_atoms) for _ in range(n_states)]
        r = float(rng.uniform(0.0, 1.0))
        p = rng.dirichlet(np.ones(n_states))
        vals = np.array([sketch(e.shift(r)) for e in etas])
        inst.append((vals, p, sketch(mixture(etas, p).shift(r))))
    min_k = sketch.estimator_min_k
    if min_k is not None:
        valid = [int(k) for k in ks if k >= min_k] or [int(min_k)]
        n_tests = max(1, len(valid) * instances * sketch.dim)
        z_crit = float(norm.ppf(1.0 - alpha / (2.0 * n_tests)))
        per_k = {}
        max_z = 0.0
        max_exact = 0.0
        for k in valid:
            zs, biases, exacts = [], [], []
            for vals, p, target in inst:
                idx = rng.choice(n_states, size=(n_mc, k), p=p)
                est = sketch.estimator(vals[idx])
                diff = est - target
                bias = diff.mean(axis=0)
                se = diff.std(axis=0, ddof=1) / np.sqrt(n_mc)
                z = np.where(se > 0, np.abs(bias) / np.where(se > 0, se, 1.0),
                             np.where(np.abs(bias) > 1e-12, np.inf, 0.0))
                zs.append(float(z.max()))
                biases.append(float(np.abs(bias).max()))
                if n_states ** k <= 20_000:
                    ex = exact_expectation(sketch.estimator, vals, p, k)
                    exacts.append(rel_gap(ex, target))
            per_k[k] = {"max_abs_z": max(zs), "max_abs_bias": max(biases),
                        "exact_rel_bias": max(exacts) if exacts else None}
            max_z = max(max_z, max(zs))
            if exacts:
                max_exact = max(max_exact, max(exacts))
        # the exact enumeration decides where it ran for every k; the Monte Carlo intervals
        # (which reject an unbiased estimator with probability <= alpha) decide otherwise
        exact_all = all(v["exact_rel_bias"] is not None for v in per_k.values())
        mc_ok = max_z <= z_crit
        passed = bool(valid) and max_exact <= 1e-9 and (mc_ok or exact_all)
        mc = {"ks": valid, "n_mc": n_mc, "alpha": alpha, "z_crit": z_crit,
              "max_abs_z": max_z, "all_ci_contain_0": mc_ok, "max_exact_rel_bias": max_exact,
              "exact_for_all_k": exact_all, "passed": passed, "per_k": per_k}
        if not any(k >= min_k for k in ks):
            notes.append(f"no k in {tuple(ks)} reaches the estimator's minimum; tested at "
                         f"k = {min_k}")
    else:
        plugin_bias = {}
        for k in ks:
            if sketch.plugin(inst[0][0][:1].repeat(int(k), axis=0)) is None:
                plugin_bias = None
                break
            if n_states ** int(k) > 20_000:
                continue
            plugin_bias[int(k)] = max(
                float(np.max(np.abs(exact_expectation(sketch.plugin, vals, p, int(k)) - t)))
                for vals, p, t in inst)

    # an estimator that passes with more samples than k_max examined is no contradiction
    beyond = mc is not None and mc["passed"] and min(mc["ks"]) > k_range[-1]
    if certificate and not beyond:
        verdict = False
        reason = (f"not BU up to k = {k_range[-1]}: no unbiased estimator from k <= "
                  f"{k_range[-1]} samples exists (least-squares residual "
                  f"{worst[k_range[-1]]:.2e} > {tol:.0e})")
        if existence["complete"]:
            reason += (f"; a polynomial of degree {degree} in the law, so none from any k "
                       f"either")
        elif split > split_tol:
            reason += (f"; the target moves by {split:.1e} while every sampled sketch keeps "
                       f"its law, so none from any k either")
        if mc is not None and mc["passed"]:
            reason += "; WARNING: the supplied estimator passed (inconsistent)"
    elif mc is not None and mc["passed"]:
        verdict = True
        cmp = "<=" if mc["all_ci_contain_0"] else "> (MC false alarm; exact decides)"
        reason = (f"estimator unbiased (max |z| {mc['max_abs_z']:.2f} {cmp} "
                  f"{mc['z_crit']:.2f}, exact bias {mc['max_exact_rel_bias']:.1e}) from "
                  f"k = {min(mc['ks'])}; ")
        reason += (f"linear system solvable from k = {k_min}" if k_min is not None else
                   f"none exists from k <= {k_range[-1]} (residual {worst[k_range[-1]]:.1e})")
        refuted_for = None
    elif mc is not None:
        verdict = None
        reason = (f"supplied estimator is biased (max |z| {mc['max_abs_z']:.1f}, exact bias "
                  f"{mc['max_exact_rel_bias']:.2e}); an unbiased one exists on the tested "
                  f"instances from k = {k_min}")
    else:
        verdict = None
        reason = (f"no estimator supplied and no certificate up to k = {k_range[-1]} "
                  f"(residual {worst[k_range[-1]]:.1e})")
    return UnbiasednessResult(sketch.name, verdict, reason, existence, mc, plugin_bias, notes,
                              int(k_range[-1]), refuted_for)
