"""``reproduce moment-tracking``: do SF-LSVI's moments converge where quantiles do not?

Chapter 4's claim (Thm 4.3.6, Sec. 4.4): moments are the sketch that is both Bellman closed and
Bellman unbiased, so a moment regression on sampled transitions converges to the true moments,
while a quantile or categorical sketch, updated through its projection, keeps a bias however
much data arrive. The dissertation states it without an experiment; this study measures it.

Protocol. SF-LSVI (N = 4, tabular features) plays K episodes. At log-spaced episodes k, for the
greedy policy pi^k of that episode, we compare with the exact moments of pi^k's return at s_1
(``envs.finite.return_moments``), as errors of the unit moments E[(Z/H)^n] (each in [0, 1]):

* ``sf-lsvi (pi^k eval)``: SF-LSVI's regressions with no bonus, following pi^k;
* ``sf-lsvi (own, optimistic)``: the psi_{1:N}(eta-bar_1^k(s_1)) the algorithm itself carries
  (Alg. 3 line 12), bonus included — n = 1 is V^k, optimistic by design;
* ablations of the own estimate on the same data: no feasibility projection (line 11's
  clipping only), no H^(n-1) normalization (raw moments, clipped at H as line 11 says, no
  projection: with the projection on, clipping is repaired and normalization changes nothing,
  since ridge regression is equivariant to rescaling a target), and no bonus in the cross
  terms of the higher-moment targets;
* ``quantile DP (n_q)`` and ``categorical DP (n_c)``: distributional DP for pi^k on the
  empirical model of the *same* transitions, projected each step onto n_q quantiles (midpoint
  levels (2i-1)/(2 n_q), W1 projection) or onto the C51 grid of n_c atoms on [0, H].

Unvisited (h, s, a) get the return law delta_0 in the DP baselines, as ridge regression's
shrinkage gives moments 0 there; the ridge lambda is 0.1 (not 1) so that its shrinkage bias,
n / (n + lambda), does not dominate the comparison at small counts.

At the end, the return law of pi^K at s_1 is reconstructed from N moments (maximum entropy on
[0, H] and a Gauss quadrature law, ``sketches.density``), from exact and from estimated
moments, and compared in W1 with the exact law.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distalign.envs.finite import EpisodicMDP, make_mdp, return_distribution, return_moments
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import band_legend_entry, kilo_ticks, mean_band, n_seeds, pyplot
from distalign.io import save_figure, write_config, write_csv, write_json, write_text
from distalign.lsvi.config import LSVIConfig
from distalign.lsvi.sflsvi import SFLSVI
from distalign.sketches.distribution import DiscreteDist, dirac, mixture
from distalign.sketches.functionals import CategoricalSketch, QuantileSketch

PRESETS = {
    "smoke": {"K": 150, "seeds": 1, "checkpoints": 6, "N": 4, "N_density": 6, "bonus": 2.0,
              "lam": 0.1, "n_q": (4, 16), "n_c": (11, 51), "mdps": {
                  "riverswim": {"name": "riverswim", "H": 5,
                                "kwargs": {"S": 4, "rewards": "bernoulli"}},
                  "random": {"name": "random", "H": 4,
                             "kwargs": {"S": 3, "A": 2, "reward_atoms": 3, "reward_grid": 4}}}},
    "quick": {"K": 10000, "seeds": 5, "checkpoints": 16, "N": 4, "N_density": 8, "bonus": 2.0,
              "lam": 0.1, "n_q": (4, 32), "n_c": (11, 51), "mdps": {
                  "riverswim": {"name": "riverswim", "H": 10,
                                "kwargs": {"S": 6, "rewards": "bernoulli"}},
                  "random": {"name": "random", "H": 6,
                             "kwargs": {"S": 6, "A": 2, "reward_atoms": 3, "reward_grid": 4}}}},
    "paper": {"K": 20000, "seeds": 10, "checkpoints": 24, "N": 4, "N_density": 8, "bonus": 2.0,
              "lam": 0.1, "n_q": (4, 32, 128), "n_c": (11, 51, 201), "mdps": {
                  "riverswim": {"name": "riverswim", "H": 20,
                                "kwargs": {"S": 6, "rewards": "bernoulli"}},
                  "random": {"name": "random", "H": 8,
                             "kwargs": {"S": 8, "A": 3, "reward_atoms": 3, "reward_grid": 4}}}},
}
MDP_SEED = 0


def _build(spec: dict) -> EpisodicMDP:
    return make_mdp(spec["name"], spec["H"], np.random.default_rng(MDP_SEED), **spec["kwargs"])


# ------------------------------------------------------------------ DP baselines on the data
class EmpiricalModel:
    """Counts of (r, s') per (h, s, a) from the observed transitions (rewards are matched to the
    MDP's finite reward support, which is what a tabular learner would tabulate)."""

    def __init__(self, mdp: EpisodicMDP):
        self.mdp = mdp
        M = mdp.reward_values.shape[-1]
        self.counts = np.zeros((mdp.H, mdp.S, mdp.A, M, mdp.S))

    def add(self, states, actions, rewards) -> None:
        for h in range(self.mdp.H):
            s, a = states[h], actions[h]
            m = int(np.argmin(np.abs(self.mdp.reward_values[h, s, a] - rewards[h])))
            self.counts[h, s, a, m, states[h + 1]] += 1


def project_quantiles(dist: DiscreteDist, n: int) -> DiscreteDist:
    """W1 projection onto n equally weighted atoms at the midpoint levels (2i - 1)/(2n) (the
    QR-DQN projection, Dabney et al. 2018, Lemma 2): the quantile sketch read as a law."""
    return DiscreteDist(QuantileSketch(n=n)(dist), np.full(n, 1.0 / n))


def project_categorical(dist: DiscreteDist, support: np.ndarray) -> DiscreteDist:
    """C51's projection onto a fixed grid (Bellemare et al. 2017, Eq. 7): the categorical
    sketch's values are the grid probabilities."""
    return DiscreteDist(support, CategoricalSketch(support=support)(dist))


def projected_dp(model: EmpiricalModel, policy: np.ndarray, project) -> list[DiscreteDist]:
    """Distributional DP for ``policy`` on the empirical model with a projection after every
    backup (the 'sketch DP' whose fixed point keeps the projection's bias)."""
    mdp = model.mdp
    laws = [dirac(0.0)] * mdp.S
    for h in reversed(range(mdp.H)):
        new = []
        for s in range(mdp.S):
            c = model.counts[h, s, policy[h, s]]
            n = c.sum()
            if n == 0:
                new.append(dirac(0.0))
                continue
            comps, weights = [], []
            for m, s2 in zip(*np.nonzero(c), strict=True):
                comps.append(laws[s2].shift(float(mdp.reward_values[h, s, policy[h, s], m])))
                weights.append(c[m, s2] / n)
            new.append(project(mixture(comps, np.array(weights))))
        laws = new
    return laws


def unit_moments(dist: DiscreteDist, N: int, H: float) -> np.ndarray:
    return np.array([dist.expect(lambda z, n=n: (z / H) ** n) for n in range(1, N + 1)])


# --------------------------------------------------------------------------------- the job
def tracking_job(mdp_spec: dict, K: int, seed: int, N: int, N_density: int, bonus: float,
                 lam: float, n_q: list[int], n_c: list[int],
                 checkpoints: list[int]) -> dict[str, np.ndarray]:
    mdp = _build(mdp_spec)
    H, S, A = mdp.H, mdp.S, mdp.A
    phi = np.eye(S * A).reshape(S, A, S * A)
    base = LSVIConfig(n_moments=N, bonus=bonus, lam=lam)
    learners = {
        "main": SFLSVI(H, S, A, phi, base),
        "no_projection": SFLSVI(H, S, A, phi, base.replace(project=False)),
        "no_normalization": SFLSVI(H, S, A, phi, base.replace(normalize=False, project=False)),
        "no_cross_bonus": SFLSVI(H, S, A, phi, base.replace(cross_term_bonus=False)),
        "density": SFLSVI(H, S, A, phi, base.replace(n_moments=N_density)),
    }
    model = EmpiricalModel(mdp)
    sampler = mdp.sampler()
    rng_env, rng_agent = np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])
    ablations = {"no_projection": "own, no projection (clip only)",
                 "no_normalization": "own, no H^(n-1) normalization (clip at H, no projection)",
                 "no_cross_bonus": "own, no bonus in cross terms"}
    methods = (["sf-lsvi (pi^k eval)", "sf-lsvi (own, optimistic)", *ablations.values()]
               + [f"quantile DP ({q})" for q in n_q]
               + [f"categorical DP ({c})" for c in n_c])
    err = np.full((len(checkpoints), len(methods), N), np.nan)
    cps = set(checkpoints)
    s1 = int(np.flatnonzero(mdp.init > 0)[0])  # every generator here starts in one state
    row = 0
    policy = None
    for k in range(1, K + 1):
        policy = learners["main"].plan(rng_agent)
        if k in cps:
            _, Vm = return_moments(mdp, policy, N)
            exact = Vm[0, s1, 1:] / H ** np.arange(1, N + 1)
            est = [learners["main"].policy_moments(policy)[s1]]
            learners["main"]._backward(policy=policy, bonus=True)
            est.append(learners["main"].last["psi_v"][0, s1])
            owners = ["main", "main", *ablations]
            for name in ablations:
                learners[name]._backward(policy=policy, bonus=True)
                est.append(learners[name].last["psi_v"][0, s1])
            for i, (e, owner) in enumerate(zip(est, owners, strict=True)):
                raw = e * learners[owner].scale[1:]  # E[Z^n]
                err[row, i] = np.abs(raw / H ** np.arange(1, N + 1) - exact)
            i = len(est)
            for q in n_q:
                law = projected_dp(model, policy, lambda d, q=q: project_quantiles(d, q))[s1]
                err[row, i] = np.abs(unit_moments(law, N, H) - exact)
                i += 1
            for c in n_c:
                support = np.linspace(0.0, H, c)
                law = projected_dp(model, policy,
                                   lambda d, z=support: project_categorical(d, z))[s1]
                err[row, i] = np.abs(unit_moments(law, N, H) - exact)
                i += 1
            row += 1
        states, actions, rewards = sampler.episode(policy, rng_env)
        for learner in learners.values():
            learner.observe(states, actions, rewards)
        model.add(states, actions, rewards)
    # final reconstruction data for pi^K at s_1
    est_density = learners["density"].policy_moments(policy)[s1]
    qlaw = projected_dp(model, policy, lambda d: project_quantiles(d, n_q[-1]))[s1]
    return {"errors": err, "methods": np.array(methods), "final_policy": policy,
            "density_moments": est_density, "quantile_atoms": qlaw.atoms,
            "quantile_probs": qlaw.probs,
            "projected": np.array(learners["main"].n_projected),
            "checked": np.array(learners["main"].n_checked)}


def _checkpoints(K: int, n: int) -> list[int]:
    return sorted(set(np.geomspace(min(10, K), K, n).astype(int).tolist()))


def run_moment_tracking(preset: str, out: Path, quiet: bool = False,
                        workers: int | None = None, overrides: dict | None = None) -> dict:
    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    K, seeds, N = int(p["K"]), list(range(int(p["seeds"]))), int(p["N"])
    cps = _checkpoints(K, int(p["checkpoints"]))
    write_config(out, {"study": "moment-tracking", "preset": preset, **{
        k: v for k, v in p.items()}, "checkpoint_episodes": cps, "mdp_seed": MDP_SEED})
    jobs = [Job(f"{m}__seed{seed}", tracking_job,
                dict(mdp_spec=spec, K=K, seed=seed, N=N, N_density=int(p["N_density"]),
                     bonus=float(p["bonus"]), lam=float(p["lam"]), n_q=list(p["n_q"]),
                     n_c=list(p["n_c"]), checkpoints=cps))
            for m, spec in p["mdps"].items() for seed in seeds]
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "moment-tracking")

    results: dict = {"preset": preset, "K": K, "seeds": seeds, "N": N,
                     "checkpoint_episodes": cps, "metric": "|estimate - exact| of the unit "
                     "moments E[(Z/H)^n] of pi^k's return at s_1", "mdps": {}}
    rows = []
    for m, spec in p["mdps"].items():
        errs = np.stack([res[f"{m}__seed{s}"]["errors"] for s in seeds])  # (seeds, cp, meth, N)
        methods = [str(x) for x in res[f"{m}__seed{seeds[0]}"]["methods"]]
        summary = {}
        for j, meth in enumerate(methods):
            per_n = errs[:, :, j, :].mean(0)  # (cp, N)
            summary[meth] = {"first_checkpoint": per_n[0].tolist(),
                             "final": per_n[-1].tolist(),
                             "final_max_over_n": float(per_n[-1].max()),
                             "final_higher_moments_max": float(per_n[-1, 1:].max())}
            for c, ep in enumerate(cps):
                rows.append({"mdp": m, "method": meth, "episode": ep,
                             **{f"err_m{n + 1}": float(per_n[c, n]) for n in range(N)}})
        projected = sum(int(res[f"{m}__seed{s}"]["projected"]) for s in seeds)
        checked = sum(int(res[f"{m}__seed{s}"]["checked"]) for s in seeds)
        results["mdps"][m] = {"spec": spec, "methods": summary,
                              "projected_fraction": projected / checked if checked else 0.0,
                              "density": _density(spec, res[f"{m}__seed{seeds[0]}"],
                                                  int(p["N_density"]), out, m,
                                                  preset=preset, seeds_total=len(seeds))}
        _error_figure(errs, methods, cps, m, N, out, preset=preset)
    write_csv(out / "metrics.csv", rows)
    results["table_md"] = _table(results)
    write_text(out / "table.md", results["table_md"])
    write_json(out / "results.json", results)
    return results


def _density(spec: dict, job: dict, N_density: int, out: Path, name: str, preset: str = "?",
             seeds_total: int = 1) -> dict:
    """Reconstruct pi^K's return law at s_1 from N moments; W1 to the exact law; a figure.

    The figure is one seed's policy (the first), drawn as CDFs because the exact law is
    discrete; the title says which seed of how many and the preset, so it is not read as an
    average over the seeds the table reports."""
    plt = pyplot()

    from distalign.sketches.density import (
        gauss_quadrature_law,
        maxent_density,
        w1_discrete,
        w1_to_discrete,
    )

    mdp = _build(spec)
    H = mdp.H
    policy = job["final_policy"]
    s1 = int(np.flatnonzero(mdp.init > 0)[0])
    atoms, probs = return_distribution(mdp, policy)[s1]
    _, Vm = return_moments(mdp, policy, N_density)
    exact_psi = Vm[0, s1, 1:] / H ** np.arange(N_density)
    out_d: dict = {"exact_atoms": len(atoms), "w1": {}}
    fig, ax = plt.subplots(figsize=(5.5, 3.6), layout="constrained")
    ax.step(np.r_[0, atoms, H], np.r_[0, np.cumsum(probs), 1], where="post", color="k", lw=2,
            label="exact law")
    for label, psi in (("exact moments", exact_psi), ("SF-LSVI moments", job["density_moments"])):
        for n in sorted({2, 4, N_density}):
            try:
                x, dens = maxent_density(psi[:n], H)[:2]
                w_me = float(w1_to_discrete(x, dens, atoms, probs))
            except Exception as e:  # infeasible / boundary moments: report, do not crash
                w_me, x, dens = None, None, None
                out_d.setdefault("errors", []).append(f"maxent {label} N={n}: {e}")
            try:
                ga, gp = gauss_quadrature_law(psi[:n], H)
                w_g = float(w1_discrete(ga, gp, atoms, probs))
            except Exception as e:
                w_g, ga, gp = None, None, None
                out_d.setdefault("errors", []).append(f"gauss {label} N={n}: {e}")
            out_d["w1"][f"{label}, N={n}"] = {"maxent": w_me, "gauss": w_g}
            if n == N_density and x is not None:
                cdf = np.concatenate([[0.0], np.cumsum((dens[1:] + dens[:-1]) / 2 * np.diff(x))])
                ax.plot(x, cdf / cdf[-1], label=f"maxent from {label} (N={n})")
            if n == N_density and ga is not None and label == "SF-LSVI moments":
                ax.step(np.r_[0, ga, H], np.r_[0, np.cumsum(gp), 1], where="post", ls="--",
                        label=f"Gauss law from {label} (N={n})")
    qa, qp = job["quantile_atoms"], job["quantile_probs"]
    out_d["w1"]["quantile DP law"] = float(w1_discrete(qa, qp, atoms, probs))
    ax.step(np.r_[0, qa, H], np.r_[0, np.cumsum(qp), 1], where="post", ls=":",
            label=f"quantile DP ({len(qa)} atoms)")
    ax.set_xlabel("return")
    ax.set_ylabel("CDF")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{name}: return law of pi^K at s_1, reconstructed; preset {preset}, "
                 f"seed 0 of {seeds_total}", fontsize=9)
    ax.legend(fontsize=6)
    save_figure(fig, out / f"density_{name}.png")
    plt.close(fig)
    return out_d


def _error_figure(errs, methods, cps, name, N, out: Path, preset: str = "?") -> None:
    """moment_tracking_<mdp>.png: |error| of each moment estimate against episodes, log-log.

    Mean over seeds with a bootstrap interval of that mean: an absolute error is >= 0, and
    mean +- std would dip below zero, i.e. off a log axis, exactly where the errors are small
    and the comparison matters. Preset and seeds are in the title."""
    plt = pyplot()
    n_s = errs.shape[0]
    fig, axes = plt.subplots(1, N, figsize=(3.6 * N, 3.2), squeeze=False, layout="constrained")
    for n in range(N):
        ax = axes[0][n]
        for j, meth in enumerate(methods):
            mean_band(ax, cps, errs[:, :, j, n], label=meth, floor=1e-6,
                      ls="-" if meth.startswith("sf") else "--")
        ax.set_xscale("log")
        ax.set_yscale("log")
        kilo_ticks(ax, "x")
        ax.set_xlabel("episode k")
        ax.set_title(f"n = {n + 1}")
    axes[0][0].set_ylabel("|error| of E[(Z/H)^n]")
    if n_s > 1:
        band_legend_entry(axes[0][-1])
    axes[0][-1].legend(fontsize=6)
    fig.suptitle(f"{name}: moment estimates of pi^k at s_1 vs exact; preset {preset}, "
                 f"{n_seeds(n_s)}", fontsize=10)
    save_figure(fig, out / f"moment_tracking_{name}.png")
    plt.close(fig)


def _table(results: dict) -> str:
    N = results["N"]
    lines = [f"# Moment tracking (K = {results['K']}, {len(results['seeds'])} seeds, N = {N})",
             "", results["metric"] + "; mean over seeds at the first and the last checkpoint.",
             ""]
    for m, entry in results["mdps"].items():
        lines += [f"## {m} (moment vectors projected: {entry['projected_fraction']:.3f})", "",
                  "| estimate | first: max_n err | last: max_n err | last: err n=1..N |",
                  "|---|---|---|---|"]
        for meth, s in entry["methods"].items():
            lines.append(f"| {meth} | {max(s['first_checkpoint']):.4f} | "
                         f"{s['final_max_over_n']:.4f} | "
                         + ", ".join(f"{x:.4f}" for x in s["final"]) + " |")
        lines += ["", "W1 of reconstructed return laws of pi^K to the exact law:", "",
                  "| from | maxent | Gauss law |", "|---|---|---|"]
        for key, v in entry["density"]["w1"].items():
            if isinstance(v, dict):
                f = [("-" if x is None else f"{x:.4f}") for x in (v["maxent"], v["gauss"])]
                lines.append(f"| {key} | {f[0]} | {f[1]} |")
            else:
                lines.append(f"| {key} | {v:.4f} | |")
        lines.append("")
    return "\n".join(lines) + "\n"
