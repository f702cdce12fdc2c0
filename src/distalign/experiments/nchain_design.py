"""``distalign reproduce nchain-design``: which unstated choice decides Table 3.1.

The text fixes the N-Chain's learner by Table A.1 but not its network (width, initialisation)
and, for DLTV, not what t counts in c sqrt(log t / t) nor how large sigma_+ is against the
gap it must not outweigh. This study trains all four algorithms of Table 3.1 on the (5, 13)
setting over

* the network: MLP width {64, 256, 512} (two hidden layers) x Adam lr {5e-5 (Table A.1),
  2e-4, 1e-3} x init {torch, dopamine} (``networks.INITS``) -- the full grid at ``paper``,
  one factor at a time around our default (256, 5e-5, torch) at ``quick``;
* DLTV / p-DLTV readings at the default network: c from Table A.1's grid, ``dltv_clock``
  (steps, updates, samples), ``dltv_sigma`` (std, var) and ``target_action`` greedy;

and computes, without training, when each reading's bonus on the *exact* return laws
(quantiles of Z*(s2, .) at the levels (2i-1)/2N) stops outweighing the 0.81 gap between
Q*(s2, left) = 8.1 and Q*(s2, right) = 7.29 (:func:`dltv_preference`): a DLTV count near the
text's ~9k LEFT actions in 2*10^4 steps needs that crossover well inside the run.

Every cell reports the three counts of :mod:`distalign.experiments.nchain` (primary: LEFT in
s1-s3), the share of runs whose greedy policy settled on LEFT and the end-of-run Q* check.
Runs are independent per (algorithm, cell, replicate) (``run_seed``); resumable like every
study (one part per algorithm and cell under ``OUT/parts``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distalign.distributional.config import DLTV_CLOCKS, DLTV_SIGMAS, AgentConfig
from distalign.envs.nchain import START_STATE, NChainSpec, return_law
from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import kilo_ticks, pyplot
from distalign.experiments.nchain import (
    COUNTS,
    GAMMA,
    LABELS,
    MAIN_ALGOS,
    MAIN_SETTING,
    PRIMARY,
    REPORTED_TABLE_3_1,
    count_summary,
    end_of_run,
    fmt_count,
    oracle_counts,
    run_seed,
    setting_key,
    split_overrides,
    train_nchain_batch,
)
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

TEXT_C_GRID = (1.0, 5.0, 10.0, 50.0, 100.0, 500.0, 1000.0, 5000.0)  # Table A.1, "Coefficient c"

#: DLTV / p-DLTV readings: label -> AgentConfig overrides on top of the default network.
READINGS = {
    "c=1": {"c": 1.0}, "c=5": {"c": 5.0}, "c=10": {"c": 10.0}, "c=100": {"c": 100.0},
    "t=updates": {"dltv_clock": "updates"}, "t=samples": {"dltv_clock": "samples"},
    "sigma=var": {"dltv_sigma": "var"}, "target=greedy": {"target_action": "greedy"},
}

_SMOKE_AGENT = dict(n_quantiles=16, start_steps=100, eps_decay_steps=300)

PRESETS = {
    # seconds: tiny widths, one replicate; writes every output
    "smoke": dict(steps=500, seeds=1, design="one_at_a_time", base=(16, 1e-3, "torch"),
                  widths=[16, 32], lrs=[1e-3], inits=["torch", "dopamine"],
                  agent=_SMOKE_AGENT,
                  readings={"dltv": ["c=5", "t=samples"], "pdltv": ["t=samples"]}),
    # one factor at a time around our default (6 cells), 2 replicates; the DLTV readings the
    # crossover table singles out
    "quick": dict(steps=20_000, seeds=2, design="one_at_a_time", base=(256, 5e-5, "torch"),
                  widths=[64, 256, 512], lrs=[5e-5, 2e-4, 1e-3], inits=["torch", "dopamine"],
                  agent={},
                  readings={"dltv": ["c=5", "c=10", "t=samples", "target=greedy"],
                            "pdltv": ["c=5", "t=samples"]}),
    # the full grid (18 cells) and every reading, Table A.1's 10 seeds
    "paper": dict(steps=20_000, seeds=10, design="factorial", base=(256, 5e-5, "torch"),
                  widths=[64, 256, 512], lrs=[5e-5, 2e-4, 1e-3], inits=["torch", "dopamine"],
                  agent={}, readings={"dltv": list(READINGS), "pdltv": list(READINGS)}),
}


DESIGN_KEYS = ("design", "widths", "lrs", "inits", "readings")


def cell_label(width: int, lr: float, init: str) -> str:
    return f"w{int(width)}-lr{lr:g}-{init}"


def design_cells(p: dict) -> list[tuple[int, float, str]]:
    """The (width, lr, init) cells of a preset: the full grid (``factorial``) or the base
    cell and, for each factor, its other values with the rest at the base
    (``one_at_a_time``)."""
    require(p["design"] in ("factorial", "one_at_a_time"), f"unknown design {p['design']!r}")
    if p["design"] == "factorial":
        return [(int(w), float(lr), i) for w in p["widths"] for lr in p["lrs"]
                for i in p["inits"]]
    w0, lr0, i0 = p["base"]
    cells = [(int(w0), float(lr0), i0)]
    cells += [(int(w), float(lr0), i0) for w in p["widths"] if int(w) != int(w0)]
    cells += [(int(w0), float(lr), i0) for lr in p["lrs"] if float(lr) != float(lr0)]
    cells += [(int(w0), float(lr0), i) for i in p["inits"] if i != i0]
    return cells


# ------------------------------------------------------------------- DLTV bonus vs the gap
def exact_quantiles(setting, action: int, n: int = 200) -> np.ndarray:
    """Quantiles of Z*(s2, action) at the midpoint levels (2i - 1)/2N: the locations a
    quantile learner converges to when it has learned the exact law (Sec. 3.1.2)."""
    law = return_law(NChainSpec(right_modes=tuple(setting)), GAMMA, START_STATE, action)
    return np.asarray(law.ppf((2 * np.arange(1, n + 1) - 1) / (2 * n)), dtype=np.float64)


def clock_values(clock: str, steps: np.ndarray, start_steps: int, batch_size: int
                 ) -> np.ndarray:
    """t of the bonus at agent steps ``steps`` (> start_steps) under a ``dltv_clock``
    reading (criteria.dltv_clock), with one update per step after the start steps (Table
    A.1): the action of step t is chosen after t - 1 - start_steps updates."""
    import torch

    from distalign.distributional.criteria import dltv_clock

    updates = torch.as_tensor(np.maximum(steps - 1 - start_steps, 0), dtype=torch.float64)
    return dltv_clock(clock, torch.as_tensor(steps, dtype=torch.float64), updates,
                      batch_size).numpy()


def dltv_preference(setting, c: float, clock: str = "steps", sigma: str = "std",
                    steps: int = 20_000, start_steps: int = 500, batch_size: int = 64,
                    n: int = 200) -> dict:
    """DLTV and p-DLTV at s2 on the exact return laws, under one reading.

    DLTV prefers LEFT at step t iff Q(s2,L) + c_t sL > Q(s2,R) + c_t sR (Sec. 3.1.2), with
    c_t = c sqrt(ln T / T), T the reading's clock and s the reading's spread (sqrt(sigma_+^2)
    or sigma_+^2) of the exact quantiles. p-DLTV's c_t ~ c N(0, ln T / T) (Alg. 2) prefers
    LEFT with probability Phi(gap / (c sqrt(ln T/T) (sR - sL))). Returns the spreads, the
    step from which DLTV prefers LEFT for the rest of the run (None: never within
    ``steps``), and the share of the learning steps (start_steps, steps] at which each
    prefers LEFT, for distributions learned exactly. Learned ones differ: quantile
    regression pulls the two right-end modes inward, which shrinks sigma_+ of (s2, right)
    and moves the crossover earlier, so trained runs can turn LEFT sooner than this.
    """
    import torch
    from scipy.special import ndtr

    from distalign.distributional.criteria import dltv_spread

    ql, qr = exact_quantiles(setting, 0, n), exact_quantiles(setting, 1, n)
    sl, sr = (float(dltv_spread(torch.as_tensor(q), sigma)) for q in (ql, qr))
    gap = float(ql.mean() - qr.mean())
    t = np.arange(start_steps + 1, steps + 1)
    tt = clock_values(clock, t, start_steps, batch_size)
    rate = c * np.sqrt(np.log(tt) / tt)
    left = gap + rate * (sl - sr) > 0
    tail = np.flatnonzero(~left)
    cross = None if left.size == 0 or tail.size == left.size else (
        int(t[0]) if tail.size == 0 else (int(t[tail[-1] + 1]) if tail[-1] + 1 < t.size
                                          else None))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(rate > 0, gap / (rate * max(sr - sl, 1e-300)), np.inf)
    p_left = ndtr(z)
    return {"setting": setting_key(setting), "c": float(c), "clock": clock, "sigma": sigma,
            "gap": gap, "spread_left": sl, "spread_right": sr,
            "bonus_at_end": float(rate[-1] * (sr - sl)) if rate.size else 0.0,
            "dltv_left_from": cross, "dltv_left_share": float(left.mean()),
            "pdltv_left_share": float(p_left.mean())}


def crossover_table(settings, steps: int, start_steps: int, batch_size: int, n: int
                    ) -> list[dict]:
    rows = []
    for s in settings:
        for clock in DLTV_CLOCKS:
            for sigma in DLTV_SIGMAS:
                for c in TEXT_C_GRID:
                    rows.append(dltv_preference(s, c, clock, sigma, steps, start_steps,
                                                batch_size, n))
    return rows


def _crossover_md(rows: list[dict], steps: int, setting=MAIN_SETTING) -> str:
    main = setting_key(setting)
    sub = [r for r in rows if r["setting"] == main]
    r0 = sub[0]
    lines = [f"Bonus vs gap on the exact laws at s2, setting {main}: Q*(s2,L) - Q*(s2,R) = "
             f"{r0['gap']:.3f}; first step from which DLTV prefers LEFT (— : not within "
             f"{steps:,}) / share of steps (start, {steps:,}] at which p-DLTV prefers LEFT",
             "", "| reading (t, spread) | sL | sR | " + " | ".join(
                 f"c={c:g}" for c in TEXT_C_GRID) + " |",
             "|---" * (len(TEXT_C_GRID) + 3) + "|"]
    for clock in DLTV_CLOCKS:
        for sigma in DLTV_SIGMAS:
            cells = [r for r in sub if r["clock"] == clock and r["sigma"] == sigma]
            vals = []
            for r in cells:
                cross = "—" if r["dltv_left_from"] is None else f"{r['dltv_left_from']:,}"
                vals.append(f"{cross} / {r['pdltv_left_share']:.2f}")
            lines.append(f"| {clock}, {sigma} | {cells[0]['spread_left']:.3g} | "
                         f"{cells[0]['spread_right']:.3g} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------- the study
def run_design(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
               overrides: dict | None = None) -> dict:
    """``distalign reproduce nchain-design`` (see the module docstring).

    ``overrides``: AgentConfig fields for every run, ``replicates`` (``independent`` or
    ``paired``) and any of :data:`DESIGN_KEYS` (e.g. ``{"widths": [256], "lrs": [5e-5],
    "inits": ["torch"]}`` for the base cell and the readings alone). A run's seed depends on
    its algorithm, cell and replicate only, so a sub-design trains the full design's runs."""
    p = check_preset(preset, PRESETS)
    agent_over, replicates = split_overrides(overrides)
    for key in DESIGN_KEYS:  # a sub-design: its runs are those of the full one
        if key in agent_over:
            p[key] = agent_over.pop(key)
    agent = {**p["agent"], **agent_over}
    out = Path(out)
    cells = design_cells(p)
    reps = list(range(p["seeds"]))
    setting = MAIN_SETTING
    w0, lr0, i0 = p["base"]
    base_cell = (int(w0), float(lr0), i0)

    def cell_agent(cell, extra=None):
        w, lr, init = cell
        return {**agent, "hidden": [w, w], "lr": lr, "init": init, **(extra or {})}

    def job(algo, label, cfg):
        AgentConfig(algo=algo, **cfg)  # a bad override fails here, before anything trains
        return Job(f"{algo}-{label}".replace("=", "_"), train_nchain_batch,
                   dict(algo=algo, agent=cfg, steps=p["steps"],
                        seeds=[run_seed(r, algo, setting, label, replicates) for r in reps],
                        settings=[list(setting)] * len(reps)))

    # the default network first, then the readings, then the other cells: an interrupted
    # study has finished what the others are compared with
    jobs, where = [], {}
    for cell in cells:
        for algo in MAIN_ALGOS:
            j = job(algo, cell_label(*cell), cell_agent(cell))
            jobs.append(j)
            where["cell", cell, algo] = j.key
    n_base = len(MAIN_ALGOS) if base_cell in cells else 0
    reading_jobs = []
    for algo, names in p["readings"].items():
        for name in names:
            require(name in READINGS, f"unknown reading {name!r}; choose from "
                                      f"{', '.join(READINGS)}")
            j = job(algo, f"{cell_label(*base_cell)}-{name}", cell_agent(base_cell,
                                                                         READINGS[name]))
            reading_jobs.append(j)
            where["reading", name, algo] = j.key
    jobs = jobs[:n_base] + reading_jobs + jobs[n_base:]
    write_config(out, {"study": "nchain-design", "preset": preset, "steps": p["steps"],
                       "replicates": replicates, "n_replicates": len(reps),
                       "setting": list(setting), "design": p["design"],
                       "cells": [list(c) for c in cells], "readings": p["readings"],
                       "agent": AgentConfig(**cell_agent(base_cell)).to_dict()})
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "nchain-design")

    def summary(key):
        d = res[key]
        return {"seeds": d["seeds"].tolist(),
                "counts": {k: count_summary(d[k]) for k in COUNTS},
                "end_of_run": end_of_run(d["q_means"], setting),
                "seconds": float(d["seconds"])}

    base_cfg = AgentConfig(**cell_agent(base_cell))
    results = {"preset": preset, "steps": p["steps"], "setting": setting_key(setting),
               "replicates": replicates, "n_replicates": len(reps), "design": p["design"],
               "oracle": oracle_counts(p["steps"]), "primary_count": PRIMARY,
               "base_cell": list(base_cell), "cells": [], "readings": []}
    for cell in cells:
        results["cells"].append({"width": cell[0], "lr": cell[1], "init": cell[2],
                                 "algorithms": {a: summary(where["cell", cell, a])
                                                for a in MAIN_ALGOS}})
    for algo, names in p["readings"].items():
        results["readings"].append({"algo": algo, "reading": "text (c=50, t=steps, std, "
                                    "criterion target)", **summary(where["cell", base_cell,
                                                                         algo])})
        for name in names:
            results["readings"].append({"algo": algo, "reading": name,
                                        **summary(where["reading", name, algo])})
    results["crossover"] = crossover_table(
        [s for s in ((8.0, 10.0), MAIN_SETTING, (1.0, 17.0))], p["steps"],
        base_cfg.start_steps, base_cfg.batch_size, base_cfg.n_quantiles)
    results["table_md"] = _tables(results)
    write_text(out / "table.md", results["table_md"])
    _metrics(results, out)
    _plot_cells(results, out)
    _plot_readings(results, out)
    write_json(out / "results.json", results)
    return results


def _tables(results: dict) -> str:
    n = results["n_replicates"]
    steps = results["steps"]
    orc = results["oracle"]
    lines = [f"N-Chain design study, setting {results['setting']}, preset {results['preset']}: "
             f"{n} {results['replicates']} replicates per cell and algorithm, {steps:,} agent "
             f"steps. Cell: {COUNTS[PRIMARY]} (primary; oracle {orc[PRIMARY]:,}), mean ± std; "
             "then runs settled on LEFT / runs passing the Q* check, of "
             f"{n}.", "",
             "| width | lr | init | " + " | ".join(LABELS[a] for a in MAIN_ALGOS) + " |",
             "|---" * (len(MAIN_ALGOS) + 3) + "|"]
    for cell in results["cells"]:
        vals = []
        for a in MAIN_ALGOS:
            d = cell["algorithms"][a]
            e = d["end_of_run"]
            vals.append(f"{fmt_count(d['counts'][PRIMARY])} ({sum(e['settled_left'])}/"
                        f"{e['q_check_passed']})")
        lines.append(f"| {cell['width']} | {cell['lr']:g} | {cell['init']} | "
                     + " | ".join(vals) + " |")
    lines += ["", "Learned Q(s2, left) at the end (exact 8.1), mean over replicates:", "",
              "| width | lr | init | " + " | ".join(LABELS[a] for a in MAIN_ALGOS) + " |",
              "|---" * (len(MAIN_ALGOS) + 3) + "|"]
    for cell in results["cells"]:
        vals = [f"{np.mean(cell['algorithms'][a]['end_of_run']['q_s2_left']):.2f}"
                for a in MAIN_ALGOS]
        lines.append(f"| {cell['width']} | {cell['lr']:g} | {cell['init']} | "
                     + " | ".join(vals) + " |")
    text = {a: REPORTED_TABLE_3_1[a][3] for a in ("dltv", "pdltv")}  # the (5,13) column
    lines += ["", f"DLTV / p-DLTV readings at the default network (MLP "
              f"{results['base_cell'][0]}x2, lr {results['base_cell'][1]:g}, "
              f"{results['base_cell'][2]} init). The text's (5,13) counts: DLTV "
              f"{text['dltv']:,}, p-DLTV {text['pdltv']:,} (its count is LEFT at any step).", "",
              "| algorithm | reading | " + " | ".join(COUNTS.values()) + " | settled |",
              "|---" * (len(COUNTS) + 3) + "|"]
    for r in results["readings"]:
        vals = [fmt_count(r["counts"][k]) for k in COUNTS]
        lines.append(f"| {LABELS[r['algo']]} | {r['reading']} | " + " | ".join(vals)
                     + f" | {sum(r['end_of_run']['settled_left'])}/{n} |")
    lines += ["", _crossover_md(results["crossover"], steps)]
    return "\n".join(lines)


def _metrics(results: dict, out: Path) -> None:
    rows = []
    for cell in results["cells"]:
        for a, d in cell["algorithms"].items():
            rows.append({"kind": "cell", "width": cell["width"], "lr": cell["lr"],
                         "init": cell["init"], "algo": a, "reading": "",
                         **{f"{k}_mean": d["counts"][k]["mean"] for k in COUNTS},
                         "settled_left_fraction": d["end_of_run"]["settled_left_fraction"],
                         "q_check_passed": d["end_of_run"]["q_check_passed"]})
    for r in results["readings"]:
        rows.append({"kind": "reading", "width": results["base_cell"][0],
                     "lr": results["base_cell"][1], "init": results["base_cell"][2],
                     "algo": r["algo"], "reading": r["reading"],
                     **{f"{k}_mean": r["counts"][k]["mean"] for k in COUNTS},
                     "settled_left_fraction": r["end_of_run"]["settled_left_fraction"],
                     "q_check_passed": r["end_of_run"]["q_check_passed"]})
    write_csv(out / "metrics.csv", rows)


def _plot_cells(results: dict, out: Path) -> None:
    """design_counts.png: primary count per cell and algorithm, every replicate a dot.

    Dots rather than a band: the counts are bimodal (a run settles LEFT or it does not), and
    with a handful of replicates the dots show that split where any interval would hide it."""
    plt = pyplot()
    cells = results["cells"]
    labels = [f"{c['width']}\n{c['lr']:g}\n{c['init']}" for c in cells]
    fig, axes = plt.subplots(1, len(MAIN_ALGOS), figsize=(max(8, 1.1 * len(cells) * 2.2), 3.6),
                             sharey=True, squeeze=False, layout="constrained")
    x = np.arange(len(cells))
    for ax, a in zip(axes[0], MAIN_ALGOS, strict=True):
        for i, c in enumerate(cells):
            vals = np.array(c["algorithms"][a]["counts"][PRIMARY]["per_run"], dtype=float)
            ax.scatter(np.full(len(vals), i), vals, s=12, color="tab:blue", alpha=0.7)
            ax.plot([i - 0.3, i + 0.3], [vals.mean()] * 2, color="k", lw=1.5)
        ax.axhline(results["oracle"][PRIMARY], color="k", ls="--", lw=0.8)
        ax.set_xticks(x, labels, fontsize=6)
        ax.set_title(LABELS[a], fontsize=10)
        ax.set_ylim(bottom=0)
        kilo_ticks(ax, "y")
    axes[0][0].set_ylabel(f"{COUNTS[PRIMARY]} (dots: runs, bar: mean)")
    fig.suptitle(f"N-Chain {results['setting']}: count by width / lr / init; preset "
                 f"{results['preset']}, {results['n_replicates']} replicates; dashed: oracle",
                 fontsize=10)
    save_figure(fig, out / "design_counts.png")
    plt.close(fig)


def _plot_readings(results: dict, out: Path) -> None:
    """dltv_readings.png: the text's count per DLTV / p-DLTV reading -- LEFT at any step, and
    with every end-state step counted as a_1 -- with the dissertation's (5,13) value as a
    line. Each run is a dot, so the reader can see which reading lands near the text's number
    for every replicate, not only on average."""
    plt = pyplot()
    algos = sorted({r["algo"] for r in results["readings"]}, key=list(LABELS).index)
    if not algos:  # a sub-design without readings
        return
    fig, axes = plt.subplots(1, len(algos), figsize=(4.2 * len(algos), 3.6), squeeze=False,
                             layout="constrained")
    for ax, a in zip(axes[0], algos, strict=True):
        rows = [r for r in results["readings"] if r["algo"] == a]
        for i, r in enumerate(rows):
            vals = np.array(r["counts"]["left_all"]["per_run"], dtype=float)
            ties = np.array(r["counts"]["left_or_end"]["per_run"], dtype=float)
            ax.scatter(np.full(len(vals), i - 0.12), vals, s=12, color="tab:red", alpha=0.7,
                       label="LEFT at any step" if i == 0 else None)
            ax.scatter(np.full(len(ties), i + 0.12), ties, s=14, color="tab:grey", marker="x",
                       label="end-state steps as a_1" if i == 0 else None)
            ax.plot([i - 0.3, i + 0.3], [vals.mean()] * 2, color="k", lw=1.5)
        ax.axhline(REPORTED_TABLE_3_1[a][3], color="tab:green", ls=":",
                   label="dissertation, (5,13)")
        ax.set_xticks(range(len(rows)), [r["reading"].split(" (")[0] for r in rows],
                      rotation=30, ha="right", fontsize=7)
        ax.set_title(LABELS[a], fontsize=10)
        ax.set_ylim(0, results["oracle"]["left_all"])
        kilo_ticks(ax, "y")
        ax.legend(fontsize=7, loc="upper left")
    axes[0][0].set_ylabel("the text's count (bar: mean of red)")
    fig.suptitle(f"DLTV readings, N-Chain {results['setting']}; preset {results['preset']}, "
                 f"{results['n_replicates']} replicates", fontsize=10)
    save_figure(fig, out / "dltv_readings.png")
    plt.close(fig)


__all__ = ["PRESETS", "READINGS", "crossover_table", "design_cells", "dltv_preference",
           "exact_quantiles", "run_design"]
