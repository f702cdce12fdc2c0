"""``reproduce sflsvi-regret``: cumulative regret of SF-LSVI and its baselines (chapter 4).

The dissertation proves Reg(K) = O~(d_E H^{3/2} sqrt(K)) for SF-LSVI (Thm 4.5.5) but runs no
experiment. This study measures, on three exact MDPs (episodic RiverSwim, a random tabular
MDP, a random linear MDP with its own features), the regret against the exact V*: each
episode's policy is evaluated exactly (``distalign.lsvi.runner``), so the curves carry no
return noise. Every learner runs over a grid of bonus scales, "theory" being the scale of the
analyses with their constants set to 1 (``lsvi.config.theory_bonus``; UCBVI's published
constants), and the linear learners also over the ridge lambda: Jin et al.'s lambda = 1 acts,
with one-hot (or nearly one-hot) features, as one pseudo-observation of return 0 at every
(s, a), a pessimism the bonus must first overcome, so lambda = 0.01 is swept too.
The "tuned" curve of a learner is its grid point with the least mean final regret, selected
in hindsight on the same seeds (the sweep table shows every point). The log-log slope of the
mean cumulative-regret curve over the last 90% of episodes is reported: sqrt(K) growth has
slope 0.5, linear regret slope 1.

SF-LSVI uses N = 4 normalized moments; since its higher moments never steer (they only feed
their own regressions), its actions equal LSVI-UCB's at the same bonus, which the study
checks and reports (``max_regret_gap_sf_vs_lsvi_ucb``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distalign.envs.finite import features_for, make_mdp, optimal_values
from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.io import save_figure, write_config, write_csv, write_json, write_text
from distalign.lsvi.config import LSVIConfig, theory_bonus
from distalign.lsvi.runner import run_learner

LABELS = {"sf-lsvi": "SF-LSVI (N=4)", "lsvi-ucb": "LSVI-UCB", "ucbvi-hoeffding": "UCBVI-H",
          "ucbvi-bernstein": "UCBVI-B", "lsvi-egreedy": "eps-greedy LSVI", "random": "random"}
LINEAR_GRID = ("theory", 10.0, 3.0, 1.0, 0.3)
LAMS = (1.0, 0.01)  # ridge lambda of the linear learners; "theory" only with Jin et al.'s 1
UCBVI_GRID = (1.0, 0.01, 0.003, 0.001, 0.0003)  # 1.0 = the published constants
GRIDS = {"sf-lsvi": LINEAR_GRID, "lsvi-ucb": LINEAR_GRID, "ucbvi-hoeffding": UCBVI_GRID,
         "ucbvi-bernstein": UCBVI_GRID, "lsvi-egreedy": (0.0,), "random": (0.0,)}

PRESETS = {
    "smoke": {"K": 150, "seeds": 2, "mdps": {
        "riverswim": {"name": "riverswim", "H": 6, "kwargs": {"S": 4}},
        "random": {"name": "random", "H": 4, "kwargs": {"S": 4, "A": 2}},
        "linear": {"name": "linear", "H": 4, "kwargs": {"S": 8, "A": 3, "d": 4}}},
        "grid": ("theory", 3.0), "lams": (1.0, 0.01), "ucbvi_grid": (1.0, 0.01)},
    "quick": {"K": 2000, "seeds": 5, "mdps": {
        "riverswim": {"name": "riverswim", "H": 20, "kwargs": {"S": 6}},
        "random": {"name": "random", "H": 10, "kwargs": {"S": 10, "A": 3}},
        "linear": {"name": "linear", "H": 10, "kwargs": {"S": 20, "A": 4, "d": 8}}},
        "grid": LINEAR_GRID, "lams": LAMS, "ucbvi_grid": UCBVI_GRID},
    "paper": {"K": 20000, "seeds": 10, "mdps": {
        "riverswim": {"name": "riverswim", "H": 20, "kwargs": {"S": 6}},
        "random": {"name": "random", "H": 10, "kwargs": {"S": 10, "A": 3}},
        "linear": {"name": "linear", "H": 10, "kwargs": {"S": 20, "A": 4, "d": 8}}},
        "grid": LINEAR_GRID, "lams": LAMS, "ucbvi_grid": UCBVI_GRID},
}
MDP_SEED = 0  # the random MDPs are one fixed instance; seeds vary the interaction


def build_mdp(spec: dict):
    return make_mdp(spec["name"], spec["H"], np.random.default_rng(MDP_SEED), **spec["kwargs"])


def resolve_bonus(algo: str, value, mdp, K: int, n_moments: int, delta: float) -> float:
    """A grid point: a number, or ``"theory"`` for the analysis' scale."""
    if value != "theory":
        return float(value)
    d = features_for(mdp).shape[-1]
    return theory_bonus(algo, n_moments, mdp.H, d, K, delta)


def regret_job(mdp_spec: dict, cfg: dict, K: int, seeds: list[int]) -> dict[str, np.ndarray]:
    """One (MDP, learner, bonus) cell over all seeds: per-episode exact regret (float64)."""
    mdp = build_mdp(mdp_spec)
    config = LSVIConfig(**cfg)
    regret, seconds, projected, checked = [], 0.0, 0, 0
    for seed in seeds:
        r = run_learner(mdp, config, K, seed)
        regret.append(r["regret"])
        seconds += r["seconds"]
        projected += r.get("moment_vectors_projected", 0)
        checked += r.get("moment_vectors_checked", 0)
    return {"regret": np.array(regret), "seconds": np.array(seconds),
            "projected": np.array(projected), "checked": np.array(checked)}


def loglog_slope(cum: np.ndarray, start_frac: float = 0.1) -> float:
    """Least-squares slope of log Reg(k) against log k over k >= start_frac * K."""
    K = cum.shape[-1]
    k = np.arange(1, K + 1)
    sel = (k >= max(2, int(start_frac * K))) & (cum > 0)
    if sel.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(k[sel]), np.log(cum[sel]), 1)[0])


def _key(mdp: str, algo: str, bonus, lam: float) -> str:
    return f"{mdp}__{algo}__{bonus}__lam{lam:g}".replace(".", "p")


LINEAR = ("sf-lsvi", "lsvi-ucb", "lsvi-egreedy")


def run_sflsvi_regret(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                      overrides: dict | None = None) -> dict:
    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    K, seeds = int(p["K"]), list(range(int(p["seeds"])))
    require(K >= 10, "K must be >= 10")
    grids = {**GRIDS, "sf-lsvi": tuple(p["grid"]), "lsvi-ucb": tuple(p["grid"]),
             "ucbvi-hoeffding": tuple(p["ucbvi_grid"]), "ucbvi-bernstein": tuple(p["ucbvi_grid"])}
    base = LSVIConfig()
    jobs, cells = [], []
    lams = tuple(float(x) for x in p["lams"])
    for mname, spec in p["mdps"].items():
        mdp = build_mdp(spec)
        for algo, grid in grids.items():
            for lam in (lams if algo in LINEAR else (1.0,)):
                for value in grid:
                    if value == "theory" and lam != 1.0:
                        continue
                    bonus = resolve_bonus(algo, value, mdp, K, base.n_moments, base.delta)
                    cfg = LSVIConfig(algo=algo, bonus=bonus, lam=lam).to_dict()
                    key = _key(mname, algo, value, lam)
                    jobs.append(Job(key, regret_job,
                                    dict(mdp_spec=spec, cfg=cfg, K=K, seeds=seeds)))
                    cells.append((mname, algo, value, lam, bonus, key))
    write_config(out, {"study": "sflsvi-regret", "preset": preset, "K": K, "seeds": seeds,
                       "mdps": p["mdps"], "mdp_seed": MDP_SEED, "grids": grids, "lams": lams,
                       "learner_defaults": base.to_dict()})
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "sflsvi-regret")

    results: dict = {"preset": preset, "K": K, "seeds": seeds, "mdps": {}}
    rows = []
    checkpoints = np.unique(np.geomspace(1, K, 40).astype(int))
    for mname, spec in p["mdps"].items():
        mdp = build_mdp(spec)
        entry = {"spec": spec, "v_star": float(optimal_values(mdp)[1][0] @ mdp.init),
                 "sweep": {}, "tuned": {}}
        for m2, algo, value, lam, bonus, key in cells:
            if m2 != mname:
                continue
            cum = np.cumsum(res[key]["regret"], axis=1)
            mean = cum.mean(0)
            cell = {"bonus_point": value, "bonus": bonus, "lam": lam,
                    "linear": algo in LINEAR,
                    "final_regret_mean": float(mean[-1]),
                    "final_regret_std": float(cum[:, -1].std(ddof=1)) if len(seeds) > 1 else 0.0,
                    "final_regret_per_seed": cum[:, -1].tolist(),
                    "loglog_slope": loglog_slope(mean),
                    "last10pct_regret_per_episode": float(
                        res[key]["regret"][:, -max(1, K // 10):].mean()),
                    "seconds": float(res[key]["seconds"]),
                    "episodes_per_second": float(len(seeds) * K / max(res[key]["seconds"], 1e-9))}
            if algo == "sf-lsvi":
                chk = int(res[key]["checked"])
                cell["projected_fraction"] = float(res[key]["projected"]) / chk if chk else 0.0
            entry["sweep"].setdefault(algo, []).append(cell)
            for k in checkpoints:
                rows.append({"mdp": mname, "algo": algo, "bonus_point": value, "lam": lam,
                             "episode": int(k),
                             "cum_regret_mean": float(mean[k - 1]),
                             "cum_regret_std": float(cum[:, k - 1].std())})
        for algo, sweep in entry["sweep"].items():
            entry["tuned"][algo] = min(sweep, key=lambda c: c["final_regret_mean"])
        gaps = [abs(a["final_regret_mean"] - b["final_regret_mean"])
                for a, b in zip(entry["sweep"]["sf-lsvi"], entry["sweep"]["lsvi-ucb"],
                                strict=True)]
        entry["max_regret_gap_sf_vs_lsvi_ucb"] = float(max(gaps))
        results["mdps"][mname] = entry
    write_csv(out / "metrics.csv", rows)
    results["table_md"] = _table(results)
    write_text(out / "table.md", results["table_md"])
    _figures(results, res, cells, p["mdps"], K, out)
    write_json(out / "results.json", results)
    return results


def _fmt_bonus(cell) -> str:
    v = cell["bonus_point"]
    text = f"theory ({cell['bonus']:.3g})" if v == "theory" else f"{cell['bonus']:.3g}"
    return f"{text}, λ={cell['lam']:g}" if cell.get("linear") else text


def _table(results: dict) -> str:
    K = results["K"]
    lines = [f"# SF-LSVI regret study (K = {K}, {len(results['seeds'])} seeds)", "",
             "Tuned = the bonus with the least mean final regret (selected in hindsight).", ""]
    for mname, entry in results["mdps"].items():
        lines += [f"## {mname}  (V*_1 = {entry['v_star']:.3f}; "
                  f"|Reg SF-LSVI - Reg LSVI-UCB| <= {entry['max_regret_gap_sf_vs_lsvi_ucb']:.2g})",
                  "", "| learner | tuned bonus | Reg(K) mean ± sd | log-log slope | "
                  "regret/episode, last 10% | theory-scale Reg(K) |", "|---|---|---|---|---|---|"]
        for algo, cell in entry["tuned"].items():
            theory = next((c["final_regret_mean"] for c in entry["sweep"][algo]
                           if c["bonus_point"] == ("theory" if algo in LINEAR else 1.0)
                           and algo not in ("random", "lsvi-egreedy")), None)
            lines.append(f"| {LABELS[algo]} | {_fmt_bonus(cell)} | {cell['final_regret_mean']:.1f}"
                         f" ± {cell['final_regret_std']:.1f} | {cell['loglog_slope']:.2f} | "
                         f"{cell['last10pct_regret_per_episode']:.3f} | "
                         f"{'-' if theory is None else f'{theory:.1f}'} |")
        lines += ["", "Bonus sweep (SF-LSVI, mean Reg(K); projected = share of greedy moment "
                  "vectors that needed projecting):", "",
                  "| bonus | Reg(K) | slope | projected |", "|---|---|---|---|"]
        for cell in entry["sweep"]["sf-lsvi"]:
            lines.append(f"| {_fmt_bonus(cell)} | {cell['final_regret_mean']:.1f} | "
                         f"{cell['loglog_slope']:.2f} | {cell.get('projected_fraction', 0):.3f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def _figures(results, res, cells, mdps, K, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(mdps)
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.5), squeeze=False)
    k = np.arange(1, K + 1)
    for ax, mname in zip(axes[0], names, strict=True):
        for algo, cell in results["mdps"][mname]["tuned"].items():
            key = _key(mname, algo, cell["bonus_point"], cell["lam"])
            cum = np.cumsum(res[key]["regret"], axis=1)
            m, sd = cum.mean(0), cum.std(0)
            ls = "--" if algo == "lsvi-ucb" else "-"
            ax.plot(k, m, ls, label=f"{LABELS[algo]} ({_fmt_bonus(cell)})")
            ax.fill_between(k, m - sd, m + sd, alpha=0.15)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("episode k")
        ax.set_ylabel("cumulative regret")
        ax.set_title(mname)
        ax.legend(fontsize=6)
    fig.suptitle("Exact cumulative regret, tuned bonus, mean ± sd over seeds")
    save_figure(fig, out / "regret_curves.png")
    plt.close(fig)

    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.2), squeeze=False)
    for ax, mname in zip(axes[0], names, strict=True):
        for algo in ("sf-lsvi", "ucbvi-hoeffding", "ucbvi-bernstein"):
            sweep = results["mdps"][mname]["sweep"][algo]
            for lam in sorted({c["lam"] for c in sweep}, reverse=True):
                pts = sorted((c["bonus"], c["final_regret_mean"]) for c in sweep
                             if c["lam"] == lam)
                label = LABELS[algo] + (f", λ={lam:g}" if algo == "sf-lsvi" else "")
                ax.plot(*zip(*pts, strict=True), "o-", label=label)
        ax.axhline(results["mdps"][mname]["tuned"]["random"]["final_regret_mean"], color="k",
                   ls=":", label="random")
        ax.set_xscale("log")
        ax.set_xlabel("bonus scale (rightmost SF-LSVI λ=1 point: theory)")
        ax.set_ylabel(f"Reg(K={K})")
        ax.set_title(mname)
        ax.legend(fontsize=7)
    save_figure(fig, out / "bonus_sweep.png")
    plt.close(fig)
