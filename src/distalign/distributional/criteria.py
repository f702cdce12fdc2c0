"""Action-selection criteria and their schedules, as pure functions on tensors (chapter 3).

Conventions shared by every function here:

* ``quantiles`` has shape ``(..., A, N)``: N quantile locations theta_i per action, in the
  order of the quantile levels tau_i = i/N (index 0 is the lowest level). Nothing assumes the
  locations are sorted; criteria use them by level, as the dissertation does.
* ``t`` is the agent step counter: the number of environment interactions made by this run
  so far, starting at 1 for the first action (so log t / t is defined). Schedules are
  evaluated at the step whose action (and whose update's target action) they choose.
* Every random draw takes an explicit ``torch.Generator``: no hidden global state.
"""

from __future__ import annotations

import torch

from distalign.errors import require

# ---------------------------------------------------------------------------------------------
# schedules
# ---------------------------------------------------------------------------------------------


def linear_epsilon(t: torch.Tensor | float, start: float, end: float, decay_steps: int):
    """Linear annealing of epsilon from ``start`` to ``end`` over ``decay_steps`` (Table A.1).

    ``LinearAnnealer(1 -> 1e-2)``: epsilon_t = start + (end - start) * min(t / decay_steps, 1).
    """
    frac = torch.clamp(torch.as_tensor(t, dtype=torch.float64) / decay_steps, max=1.0)
    return start + (end - start) * frac


def dltv_coefficient(t: torch.Tensor, c: torch.Tensor | float) -> torch.Tensor:
    """DLTV's decaying bonus rate c_t = c * sqrt(log t / t) (Sec. 3.1.2, Mavrin et al.).

    ``t >= 1``; at t = 1 the bonus is exactly zero (log 1 = 0).
    """
    t = torch.as_tensor(t, dtype=torch.float64)
    return torch.as_tensor(c, dtype=torch.float64) * torch.sqrt(torch.log(t) / t)


def pdltv_coefficient(
    t: torch.Tensor, c: torch.Tensor | float, generator: torch.Generator
) -> torch.Tensor:
    """p-DLTV's randomised coefficient c_t ~ c * N(0, ln t / t) (Alg. 2).

    N(0, ln t / t) is a normal with *variance* ln t / t, i.e. sqrt(ln t / t) * N(0, 1): the
    DLTV rate multiplied by a standard normal, as App. A.2 describes p-DLTV. One draw per
    element of ``t`` (one per run and step).
    """
    rate = dltv_coefficient(t, c)
    z = torch.randn(rate.shape, generator=generator, dtype=torch.float64)
    return rate * z


def dltv_clock(kind: str, steps: torch.Tensor | float, updates: torch.Tensor | int,
               batch_size: int) -> torch.Tensor:
    """The t of DLTV's c sqrt(log t / t) and p-DLTV's N(0, ln t / t) under one reading.

    Sec. 3.1.2 writes t without saying what it counts. ``steps`` (our default) is the agent
    step; ``updates`` the number of gradient updates made so far (t - start_steps with one
    update per step); ``samples`` the transitions the learner has consumed, updates x
    batch_size -- a clock 64 times faster on the N-Chain, under which c = 50's bonus falls
    below the 0.81 gap of (s2, left) vs (s2, right) within 2*10^4 steps (see
    docs/results/nchain-design.md). Clamped to >= 1 so that log t / t is defined (0 bonus).
    ``updates`` may be a tensor broadcasting against ``steps``.
    """
    require(kind in ("steps", "updates", "samples"), f"unknown DLTV clock {kind!r}")
    t = torch.as_tensor(steps, dtype=torch.float64)
    u = torch.as_tensor(updates, dtype=torch.float64)
    if kind == "updates":
        t = torch.ones_like(t) * u
    elif kind == "samples":
        t = torch.ones_like(t) * u * batch_size
    return t.clamp_min(1.0)


SCHEDULES = ("power", "constant", "sqrt_log")


def pqr_delta(t: torch.Tensor, delta0: torch.Tensor | float, schedule: str = "power",
              eps: float = 1e-3) -> torch.Tensor:
    """Perturbation bound Delta_t of the ambiguity set.

    * ``power``    -- Delta_t = Delta_0 * t^-(1+eps), the default of Alg. 1, summable so it
      satisfies Assumption 3.2.2 (eps = 0.001 in Sec. 3.2.3);
    * ``constant`` -- Delta_t = Delta_0 (the "1/t^0" ablation: a fixed ambiguity set);
    * ``sqrt_log`` -- Delta_t = Delta_0 * sqrt(log t / t), p-DLTV's schedule (not summable).
    """
    require(schedule in SCHEDULES, f"unknown PQR schedule {schedule!r}; choose from {SCHEDULES}")
    t = torch.as_tensor(t, dtype=torch.float64)
    d0 = torch.as_tensor(delta0, dtype=torch.float64)
    if schedule == "power":
        return d0 * t.pow(-(1.0 + eps))
    if schedule == "constant":
        return d0 * torch.ones_like(t)
    return d0 * torch.sqrt(torch.log(t) / t)


# ---------------------------------------------------------------------------------------------
# statistics of a quantile distribution
# ---------------------------------------------------------------------------------------------


def quantile_mean(quantiles: torch.Tensor) -> torch.Tensor:
    """E[Z] = (1/N) sum_i theta_i for Z = (1/N) sum_i delta_{theta_i} (Sec. 3.1.2)."""
    return quantiles.mean(dim=-1)


def left_truncated_variance(quantiles: torch.Tensor) -> torch.Tensor:
    """sigma_+^2 = 1/(2N) sum_{i=N/2}^{N} (theta_{N/2} - theta_i)^2 (DLTV, Sec. 3.1.2).

    Indices are 1-based in the text: theta_{N/2} is the median location and the sum runs
    over the upper half including the median itself (whose term is zero). For odd N we take
    floor(N/2). 0-based: median index m = N//2 - 1, sum over i = m..N-1.
    """
    n = quantiles.shape[-1]
    require(n >= 2, f"need at least 2 quantiles, got {n}")
    m = n // 2 - 1
    median = quantiles[..., m : m + 1]
    upper = quantiles[..., m:]
    return ((median - upper) ** 2).sum(dim=-1) / (2 * n)


def dltv_spread(quantiles: torch.Tensor, kind: str = "std") -> torch.Tensor:
    """The quantity DLTV's bonus multiplies: sqrt(sigma_+^2) (``std``, the criterion of Sec.
    3.1.2) or sigma_+^2 itself (``var``, a reading without the square root)."""
    require(kind in ("std", "var"), f"unknown DLTV spread {kind!r}")
    var = left_truncated_variance(quantiles)
    return torch.sqrt(var) if kind == "std" else var


def perturbed_mean(quantiles: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """xi-weighted expectation E_xi[Z] = (1/N) sum_i xi_i theta_i (Def. 3.2.1, Alg. 1).

    ``xi`` has shape ``(..., N)`` and broadcasts against ``quantiles`` ``(..., A, N)`` by
    inserting the action axis: one perturbation per decision, shared by all actions.
    """
    return (quantiles * xi.unsqueeze(-2)).mean(dim=-1)


# ---------------------------------------------------------------------------------------------
# PQR perturbations
# ---------------------------------------------------------------------------------------------


def sample_dirichlet(generator: torch.Generator, beta: float, n: int,
                     shape: tuple[int, ...] = ()) -> torch.Tensor:
    """x ~ Dir(beta * 1^n), shape ``(*shape, n)``, float64.

    With beta = 0.05 and n = 200 a plain Gamma(beta) draw underflows to 0 often enough that
    a whole row can be 0/0. We use Gamma(b) = Gamma(b + 1) * U^(1/b) in log space,
    log G = log Gamma(b+1) + log(U)/b, and normalise with a softmax, which is exact and
    never divides by zero.
    """
    require(beta > 0, f"beta must be > 0, got {beta}")
    conc = torch.full((*shape, n), beta + 1.0, dtype=torch.float64)
    g = torch._standard_gamma(conc, generator=generator)
    u = torch.rand((*shape, n), generator=generator, dtype=torch.float64)
    logits = torch.log(g) + torch.log(u.clamp_min(1e-300)) / beta
    return torch.softmax(logits, dim=-1)


def opt_direction(n: int, shape: tuple[int, ...] = ()) -> torch.Tensor:
    """The fixed Dirichlet output [0, ..., 0, 1] of the ``OPT`` ablation (Sec. 3.3.3).

    All mass on the highest quantile level, so the perturbation is purely optimistic.
    """
    x = torch.zeros((*shape, n), dtype=torch.float64)
    x[..., -1] = 1.0
    return x


def pqr_perturbation(x: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """xi = N * xi' / sum(xi') with xi' = max(1 + Delta_t (N x - 1), 0) (Alg. 1, lines 2-4).

    ``x`` ``(..., N)`` lies on the simplex; ``delta`` broadcasts over the leading dims. The
    result satisfies xi_i >= 0 and sum_i xi_i = N, i.e. (1/N) sum xi_i = 1, the quantile form of
    the density condition of Def. 3.2.1. Delta_t = 0 gives xi = 1 (no perturbation).
    """
    n = x.shape[-1]
    d = torch.as_tensor(delta, dtype=x.dtype).unsqueeze(-1)
    raw = torch.clamp(1.0 + d * (n * x - 1.0), min=0.0)
    return n * raw / raw.sum(dim=-1, keepdim=True)


def perturbation_gap_bound(delta: float, n: int, v_max: float) -> float:
    """Scale alpha <= Delta / ((N - 1) V_max) that guarantees d(Z; xi) <= Delta (Sec. 3.2.3).

    Using this alpha in place of Delta_t in :func:`pqr_perturbation` (where no clipping
    occurs since alpha <= 1 keeps every xi_i >= 0) puts xi inside the ambiguity set
    U_Delta(Z) for every Z with E|Z| <= V_max, which is what Thm 3.2.3 assumes. Alg. 1 uses
    Delta_t directly, which does not.
    """
    return delta / ((n - 1) * v_max)


def pqr_unit_step(delta0: float, eps: float = 1e-3) -> float:
    """The agent step t* at which Alg. 1's Delta_t = Delta_0 t^-(1+eps) falls to 1.

    t* = Delta_0^(1/(1+eps)) (about Delta_0). Before it, xi = max(1 + Delta_t (N x - 1), 0)
    clips every level whose Dirichlet weight x_i is below (1 - 1/Delta_t)/N to zero, so the
    perturbed mean weights a few random quantile levels (:func:`pqr_effective_levels`).
    """
    require(delta0 >= 0 and eps > 0, "need delta0 >= 0 and eps > 0")
    return float(delta0) ** (1.0 / (1.0 + eps)) if delta0 > 0 else 0.0


def pqr_effective_levels(delta: float, n: int, beta: float, draws: int,
                         generator: torch.Generator) -> dict[str, float]:
    """How many quantile levels PQR's xi (Alg. 1) weights at perturbation bound ``delta``.

    Over ``draws`` samples x ~ Dir(beta 1^N), xi = pqr_perturbation(x, delta): ``nonzero`` is
    the mean number of levels with xi_i > 0, ``effective`` the mean participation ratio
    (sum xi)^2 / sum xi^2 = N^2 / sum xi^2 (N when xi = 1, 1 when one level holds all the
    weight), ``top`` the mean weight share of the heaviest level. A perturbed mean over
    ``effective`` random levels of a wide return distribution is close to a random score,
    so while this is small PQR acts close to randomly.
    """
    require(delta >= 0, f"delta must be >= 0, got {delta}")
    require(draws >= 1, f"draws must be >= 1, got {draws}")
    x = sample_dirichlet(generator, beta, n, (draws,))
    xi = pqr_perturbation(x, torch.tensor(float(delta), dtype=torch.float64))
    nonzero = (xi > 0).sum(-1).double()
    effective = n * n / (xi * xi).sum(-1)
    top = xi.max(-1).values / n
    return {"nonzero": float(nonzero.mean()), "effective": float(effective.mean()),
            "top": float(top.mean())}


def pqr_schedule_table(delta0: float, n: int, steps: list[int] | tuple[int, ...],
                       beta: float = 0.05, eps: float = 1e-3, draws: int = 2000,
                       seed: int = 0) -> list[dict[str, float]]:
    """One row per agent step t: Delta_t of Alg. 1 and :func:`pqr_effective_levels` there
    (``distalign``'s ``benchmarks/pqr_schedule.py`` prints it for Table A.1's columns)."""
    gen = torch.Generator().manual_seed(int(seed))
    rows = []
    for t in steps:
        delta = float(pqr_delta(torch.tensor(float(t)), delta0, "power", eps))
        rows.append({"t": int(t), "delta": delta,
                     **pqr_effective_levels(delta, n, beta, draws, gen)})
    return rows


def greedy_with_ties(scores: torch.Tensor) -> torch.Tensor:
    """argmax over the last axis; ties go to the lowest index (as torch.argmax does)."""
    return scores.argmax(dim=-1)


__all__ = [
    "SCHEDULES",
    "dltv_clock",
    "dltv_coefficient",
    "dltv_spread",
    "greedy_with_ties",
    "left_truncated_variance",
    "linear_epsilon",
    "opt_direction",
    "pdltv_coefficient",
    "perturbation_gap_bound",
    "perturbed_mean",
    "pqr_delta",
    "pqr_effective_levels",
    "pqr_perturbation",
    "pqr_schedule_table",
    "pqr_unit_step",
    "quantile_mean",
    "sample_dirichlet",
]
