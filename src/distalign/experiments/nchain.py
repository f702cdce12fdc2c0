"""The N-Chain study of Sec. 3.3.1: Table 3.1, Fig. 3.5, Fig. 3.6 and (sensitivity) Fig. 3.7.

Protocol (Table A.1, N-Chain column, unless a preset says otherwise): N = 200 quantiles, batch
64, Adam lr 5e-5 (eps 0.01/32), gamma = 0.9, kappa = 1, target copy every 25 steps, one update
per step after 500 uniform-random start steps, QR-DQN's epsilon 1 -> 0.01 over 2,500 steps;
c = 50 (DLTV, p-DLTV), Delta_0 = 500, beta = 0.05, eps = 0.001 (PQR). The text does not give
the network (we use an MLP [64, 64] on the one-hot state) nor the training length (we use
2 * 10^4 agent steps per run, which is what Table 3.1's counts suggest).

"Total count of performing the true optimal action" (Table 3.1, Fig. 3.6): the optimal
policy from s2 is LEFT, LEFT, act (Fig. 3.4), and the text counts "the same index a_1", so the
primary count is the number of agent steps whose action is LEFT. The oracle that performs the
optimal action "from start to end" scores every step, i.e. the number of steps. We also report
the count of steps whose action is in argmax Q*(s, .) of the exact model (any action is
optimal in an end state, RIGHT is optimal in s3), which rewards reaching the right end more.
Table 3.1's caption says "with 4 different seeds"; we report the mean over seeds and keep every
seed's count in ``results.json``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distalign.distributional.config import AgentConfig
from distalign.envs.nchain import (
    LEFT,
    REWARD_SETTINGS,
    START_STATE,
    NChainSpec,
    optimal_actions,
    return_law,
    w2_quantiles_to_law,
)
from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

MAIN_ALGOS = ("qrdqn", "dltv", "pdltv", "pqr")
LABELS = {"qrdqn": "QR-DQN", "dltv": "DLTV", "pdltv": "p-DLTV", "pqr": "PQR"}
MAIN_SETTING = (5.0, 13.0)
CURVE_EVERY = 100

PRESETS = {
    "smoke": dict(steps=1500, seeds=2, settings=[(5.0, 13.0), (1.0, 17.0)],
                  agent=dict(n_quantiles=32, start_steps=100, eps_decay_steps=500, lr=1e-3)),
    "quick": dict(steps=20_000, seeds=4, settings=list(REWARD_SETTINGS), agent={}),
    "paper": dict(steps=20_000, seeds=10, settings=list(REWARD_SETTINGS), agent={}),
}

SENS_GRID = (1.0, 5.0, 10.0, 50.0, 100.0, 500.0, 1000.0, 5000.0)
SENS_PRESETS = {
    "smoke": dict(steps=1500, seeds=2, grid=[1.0, 500.0],
                  agent=dict(n_quantiles=32, start_steps=100, eps_decay_steps=500, lr=1e-3)),
    "quick": dict(steps=20_000, seeds=3, grid=list(SENS_GRID), agent={}),
    "paper": dict(steps=20_000, seeds=5, grid=list(SENS_GRID), agent={}),
}

# Reported in the dissertation (Table 3.1), shown beside our numbers for comparison only.
REPORTED_TABLE_3_1 = {
    "qrdqn": [12293, 11381, 11827, 12108, 10041, 11419, 9696, 11619],
    "dltv": [9997, 9172, 9646, 9251, 7941, 6964, 7896, 7257],
    "pdltv": [14344, 14497, 13769, 15507, 14469, 14034, 14068, 13404],
    "pqr": [14546, 15018, 14693, 15142, 15361, 13859, 14602, 14354],
}


def setting_key(setting) -> str:
    a, b = setting
    return f"({a:g},{b:g})"


def train_nchain_batch(algo: str, agent: dict, steps: int, seeds: list[int],
                       settings: list[list[float]], per_run: dict | None = None,
                       gamma: float = 0.9) -> dict[str, np.ndarray]:
    """Train one batch (run r: ``seeds[r]`` on reward setting ``settings[r]``); summarise it.

    Top-level and JSON-argumented so it can run in a worker process and be resumed.
    """
    from distalign.distributional.trainer import train

    base = AgentConfig(algo=algo, gamma=gamma, **agent)
    per_run = per_run or {}
    configs = [base.replace(**{k: v[r] for k, v in per_run.items()}) for r in range(len(seeds))]
    specs = [dict(right_modes=tuple(s)) for s in settings]
    ag, log = train(configs, "nchain", seeds, steps, specs, progress=False)
    acts = log.actions.astype(np.int64)
    states = log.states.astype(np.int64)
    left = acts == LEFT
    qopt = np.zeros_like(left)
    for r, s in enumerate(settings):
        mask = optimal_actions(NChainSpec(right_modes=tuple(s)), gamma)
        qopt[:, r] = mask[states[:, r], acts[:, r]]
    cum = np.cumsum(left, axis=0)[CURVE_EVERY - 1 :: CURVE_EVERY]
    quant = ag.quantiles_at(np.full(len(seeds), START_STATE))  # (R, A, N)
    return {"left_counts": left.sum(0), "qopt_counts": qopt.sum(0), "cum_left": cum.T,
            "quantiles_s2": quant[:, :2, :], "episodes": np.array([len(e) for e in log.episodes]),
            "seconds": np.array(log.seconds)}


# ----------------------------------------------------------------------------------- Table 3.1
def run_nchain(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
               algos: tuple[str, ...] = MAIN_ALGOS, overrides: dict | None = None) -> dict:
    """``distalign reproduce nchain``: Table 3.1, Fig. 3.5 and Fig. 3.6."""
    p = check_preset(preset, PRESETS)
    p["agent"] = {**p["agent"], **(overrides or {})}
    out = Path(out)
    settings = [tuple(float(x) for x in s) for s in p["settings"]]
    seeds = list(range(p["seeds"]))
    run_seeds = [seed for _ in settings for seed in seeds]
    run_settings = [list(s) for s in settings for _ in seeds]
    write_config(out, {"study": "nchain", "preset": preset, "steps": p["steps"], "seeds": seeds,
                       "settings": settings, "algos": list(algos), "gamma": 0.9,
                       "agent": AgentConfig(**p["agent"]).to_dict()})
    jobs = [Job(algo, train_nchain_batch,
                dict(algo=algo, agent=p["agent"], steps=p["steps"], seeds=run_seeds,
                     settings=run_settings)) for algo in algos]
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "nchain")

    n_seeds = len(seeds)
    results = {"preset": preset, "steps": p["steps"], "oracle_count": p["steps"],
               "count_definition": "agent steps whose action is LEFT (a_1); oracle = steps",
               "settings": [setting_key(s) for s in settings], "algorithms": {}}
    for algo in algos:
        d = res[algo]
        per = {}
        for k, s in enumerate(settings):
            sl = slice(k * n_seeds, (k + 1) * n_seeds)
            left = d["left_counts"][sl]
            per[setting_key(s)] = {"counts": left.tolist(), "mean": float(left.mean()),
                                   "std": float(left.std(ddof=1)) if n_seeds > 1 else 0.0,
                                   "qopt_counts": d["qopt_counts"][sl].tolist(),
                                   "seeds": seeds}
        results["algorithms"][algo] = {"settings": per, "seconds": float(d["seconds"])}
    results["fig_3_5"] = _densities(res, algos, settings, n_seeds, out)
    results["table_md"] = _table(results, algos, settings)
    write_text(out / "table.md", results["table_md"])
    _curves(res, algos, settings, n_seeds, p["steps"], out)
    write_json(out / "results.json", results)
    return results


def _table(results: dict, algos, settings) -> str:
    cols = [setting_key(s) for s in settings]
    lines = [f"Total count of performing the optimal action (LEFT) over {results['steps']:,} "
             "agent steps, mean ± std over seeds (Table 3.1)", "",
             "| Reward setting | " + " | ".join(cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for algo in algos:
        per = results["algorithms"][algo]["settings"]
        cells = [f"{per[c]['mean']:.0f} ± {per[c]['std']:.0f}" for c in cols]
        lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    lines.append("| Oracle | " + " | ".join(str(results["oracle_count"]) for _ in cols) + " |")
    reported = [REPORTED_TABLE_3_1.get(a) for a in algos]
    if all(r is not None for r in reported) and len(settings) == 8:
        lines += ["", "Reported in the dissertation (Table 3.1), for comparison:", "",
                  "| Reward setting | " + " | ".join(cols) + " |",
                  "|---" * (len(cols) + 1) + "|"]
        for algo, rep in zip(algos, reported, strict=True):
            lines.append(f"| {LABELS[algo]} | " + " | ".join(str(v) for v in rep) + " |")
    lines += ["", "Q*-optimal count (action in argmax Q*(s, .) of the exact model), mean:", "",
              "| Reward setting | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for algo in algos:
        per = results["algorithms"][algo]["settings"]
        cells = [f"{np.mean(per[c]['qopt_counts']):.0f}" for c in cols]
        lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _densities(res, algos, settings, n_seeds, out: Path) -> dict:
    """Fig. 3.5: learned return densities at (s2, left/right) vs the exact laws."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import gaussian_kde

    main = MAIN_SETTING if MAIN_SETTING in settings else settings[0]
    k = settings.index(main)
    spec = NChainSpec(right_modes=main)
    laws = {LEFT: return_law(spec, 0.9, START_STATE, 0), 1: return_law(spec, 0.9, START_STATE, 1)}
    summary = {"setting": setting_key(main), "truth": {}, "algorithms": {}}
    for a, name in ((0, "left"), (1, "right")):
        summary["truth"][name] = {"mean": laws[a].mean(), "std": laws[a].std()}
    fig, axes = plt.subplots(1, len(algos), figsize=(4 * len(algos), 3.2), squeeze=False)
    xs = np.linspace(0, 14, 800)
    for ax, algo in zip(axes[0], algos, strict=True):
        q = res[algo]["quantiles_s2"][k * n_seeds : (k + 1) * n_seeds]  # (seeds, 2, N)
        stats = {}
        for a, name, color in ((0, "left", "tab:blue"), (1, "right", "tab:red")):
            w2 = [w2_quantiles_to_law(q[s, a], laws[a]) for s in range(q.shape[0])]
            stats[name] = {"mean": float(q[:, a].mean()), "std": float(q[:, a].std(axis=1).mean()),
                           "w2_per_seed": w2, "w2_mean": float(np.mean(w2))}
            ax.plot(xs, laws[a].pdf(xs), color=color, ls="--", lw=1)
            theta = q[0, a]
            if np.ptp(theta) > 1e-6:
                ax.plot(xs, gaussian_kde(theta)(xs), color=color, lw=1.5, label=f"(s2,{name})")
        summary["algorithms"][algo] = stats
        ax.set_title(f"{LABELS.get(algo, algo)}  (seed 0)")
        ax.set_xlabel("return")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("density (dashed: ground truth)")
    fig.suptitle(f"Fig. 3.5: learned return densities at s2, setting {setting_key(main)}")
    save_figure(fig, out / "fig3_5_densities.png")
    plt.close(fig)
    return summary


def _curves(res, algos, settings, n_seeds, steps, out: Path) -> None:
    """Fig. 3.6: cumulative optimal-action count vs agent steps (+ metrics.csv)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    grid = np.arange(CURVE_EVERY, steps + 1, CURVE_EVERY)
    for algo in algos:
        cum = res[algo]["cum_left"]  # (R, T/CURVE_EVERY)
        for k, s in enumerate(settings):
            c = cum[k * n_seeds : (k + 1) * n_seeds]
            for j, step in enumerate(grid):
                rows.append({"step": int(step), "algo": algo, "setting": setting_key(s),
                             "cum_optimal_mean": float(c[:, j].mean()),
                             "cum_optimal_std": float(c[:, j].std())})
    write_csv(out / "metrics.csv", rows)
    main = MAIN_SETTING if MAIN_SETTING in settings else settings[0]
    k = settings.index(main)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for algo in algos:
        c = res[algo]["cum_left"][k * n_seeds : (k + 1) * n_seeds]
        m, sd = c.mean(0), c.std(0)
        ax.plot(grid, m, label=LABELS.get(algo, algo))
        ax.fill_between(grid, m - sd, m + sd, alpha=0.2)
    ax.plot(grid, grid, "k--", lw=1, label="oracle")
    ax.set_xlabel("agent steps")
    ax.set_ylabel("cumulative optimal actions")
    ax.set_title(f"Fig. 3.6, setting {setting_key(main)}, {n_seeds} seeds")
    ax.legend(fontsize=8)
    save_figure(fig, out / "fig3_6_optimal_counts.png")
    plt.close(fig)


# ----------------------------------------------------------------------------------- Fig. 3.7
SENS_ALGOS = {"dltv": "c", "pdltv": "c", "pqr": "delta0"}


def run_sensitivity(preset: str, out: Path, quiet: bool = False,
                    workers: int | None = None, overrides: dict | None = None) -> dict:
    """``distalign reproduce nchain-sensitivity``: Fig. 3.7, W2 to N(8.1, 0.081^2) vs c/Delta_0.

    W2 is the exact 2-Wasserstein distance between the learned quantile distribution of
    (s2, left) at the end of training and its ground truth gamma^2 N(10, 0.1^2); QR-DQN (no
    such hyperparameter) is the reference line. Reward setting (5, 13).
    """
    p = check_preset(preset, SENS_PRESETS)
    p["agent"] = {**p["agent"], **(overrides or {})}
    require(len(p["grid"]) >= 1, "empty grid")
    out = Path(out)
    seeds = list(range(p["seeds"]))
    grid = [float(g) for g in p["grid"]]
    run_seeds = [s for _ in grid for s in seeds]
    settings = [list(MAIN_SETTING)] * len(run_seeds)
    write_config(out, {"study": "nchain-sensitivity", "preset": preset, "steps": p["steps"],
                       "seeds": seeds, "grid": grid, "setting": list(MAIN_SETTING),
                       "agent": AgentConfig(**p["agent"]).to_dict()})
    jobs = [Job(algo, train_nchain_batch,
                dict(algo=algo, agent=p["agent"], steps=p["steps"], seeds=run_seeds,
                     settings=settings,
                     per_run={field: [g for g in grid for _ in seeds]}))
            for algo, field in SENS_ALGOS.items()]
    jobs.append(Job("qrdqn", train_nchain_batch,
                    dict(algo="qrdqn", agent=p["agent"], steps=p["steps"], seeds=seeds,
                         settings=[list(MAIN_SETTING)] * len(seeds))))
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "nchain-sensitivity")
    law = return_law(NChainSpec(right_modes=MAIN_SETTING), 0.9, START_STATE, LEFT)
    n = len(seeds)

    def w2s(q):
        return [w2_quantiles_to_law(q[r, 0], law) for r in range(q.shape[0])]

    results = {"preset": preset, "steps": p["steps"], "grid": grid, "truth":
               {"mean": law.mean(), "std": law.std()}, "algorithms": {}}
    rows = []
    for algo, field in SENS_ALGOS.items():
        w = np.array(w2s(res[algo]["quantiles_s2"])).reshape(len(grid), n)
        results["algorithms"][algo] = {"hyperparameter": field, "w2_per_seed": w.tolist(),
                                       "w2_mean": w.mean(1).tolist()}
        for g, row in zip(grid, w, strict=True):
            rows.append({"algo": algo, field: g, "w2_mean": float(row.mean()),
                         "w2_std": float(row.std())})
    wq = np.array(w2s(res["qrdqn"]["quantiles_s2"]))
    results["algorithms"]["qrdqn"] = {"w2_per_seed": wq.tolist(), "w2_mean": float(wq.mean())}
    write_csv(out / "metrics.csv", rows)
    lines = ["W2 distance of the learned (s2, left) distribution to N(8.1, 0.081^2) "
             f"after {p['steps']:,} steps, mean over {n} seeds (Fig. 3.7)", "",
             "| algorithm | " + " | ".join(f"{g:g}" for g in grid) + " |",
             "|---" * (len(grid) + 1) + "|"]
    for algo in SENS_ALGOS:
        vals = results["algorithms"][algo]["w2_mean"]
        lines.append(f"| {LABELS[algo]} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    lines.append("| QR-DQN (reference) | " + " | ".join(f"{wq.mean():.3f}" for _ in grid) + " |")
    results["table_md"] = "\n".join(lines) + "\n"
    write_text(out / "table.md", results["table_md"])
    _sens_plot(results, grid, out)
    write_json(out / "results.json", results)
    return results


def _sens_plot(results, grid, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for algo in SENS_ALGOS:
        ax.plot(grid, results["algorithms"][algo]["w2_mean"], marker="o", label=LABELS[algo])
    ax.axhline(results["algorithms"]["qrdqn"]["w2_mean"], color="k", ls="--", label="QR-DQN")
    ax.set_xscale("log")
    ax.set_xlabel("c (DLTV, p-DLTV) or Delta_0 (PQR)")
    ax.set_ylabel("W2 to N(8.1, 0.081^2)")
    ax.set_title("Fig. 3.7: hyperparameter sensitivity")
    ax.legend(fontsize=8)
    save_figure(fig, out / "fig3_7_sensitivity.png")
    plt.close(fig)
