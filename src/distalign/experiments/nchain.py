"""The N-Chain study of Sec. 3.3.1: Table 3.1, Fig. 3.5, Fig. 3.6 and (sensitivity) Fig. 3.7.

Protocol (Table A.1, N-Chain column, unless a preset says otherwise): N = 200 quantiles, batch
64, Adam lr 5e-5 (eps 0.01/32), gamma = 0.9, kappa = 1, target copy every 25 steps, one update
per step after 500 uniform-random start steps, QR-DQN's epsilon 1 -> 0.01 over 2,500 steps;
c = 50 (DLTV, p-DLTV), Delta_0 = 500, beta = 0.05, eps = 0.001 (PQR).

Where the text is silent (our choices, stated):

* the network: an MLP [256, 256] on the one-hot state, PyTorch's default initialisation
  (``AgentConfig.hidden`` / ``init``). With Adam the step of every weight is about lr
  whatever its gradient's scale, so the head's fan-in decides how fast the mean of the
  quantiles moves; an MLP [64, 64] at lr 5e-5 has not learned Q* after 2*10^4 steps and its
  runs split into "settled on LEFT" and "still on the right" at random, which is most of
  Table 3.1's spread (``reproduce nchain-design`` measures width x lr x init);
* the training length: 2 * 10^4 agent steps per run, which is what Table 3.1's counts suggest.

Counts ("total count of performing the true optimal action", Table 3.1, Fig. 3.6). The text
counts "the same index a_1", i.e. LEFT, at every step. In s0 and s4 all six actions are
equivalent (each pays the end reward and ends the episode), so that count also scores the
tie-breaking of a learned Q in the end states: a run stuck on the right scores thousands of
"LEFT" actions in s4. We report four counts side by side:

* ``left_interior`` (primary): LEFT taken in s1-s3, the states where the action matters.
  It is the text's a_1 count without the end-state artefact; an agent that performs the
  optimal policy from the first step scores 2 per 3-step episode (13,334 in 2*10^4 steps).
* ``s0_episodes``: episodes that end in s0, i.e. the optimal reward collected (6,666 at most).
* ``left_all``: LEFT at any step, the text's count (oracle: every step). The dissertation's
  p-DLTV and PQR counts (up to 15.5k) exceed the ``left_interior`` oracle, so the text must
  count end-state actions too; this is the column to set beside its table.
* ``left_or_end``: the text's count if every end-state step counts as a_1, which is what a
  greedy tie-break to the lowest index does when the six actions of an end state have equal
  values. A run that never leaves the right end then scores a third of its steps (6,667).

Replicates. By default every (algorithm, reward setting, replicate) run draws its network,
its random start-step actions and its rewards from its own seed (:func:`run_seed`), so runs
are independent across columns and algorithms; ``overrides={"replicates": "paired"}`` gives
every algorithm and setting the same seed per replicate instead (a paired design). The seed
each run used is kept in ``results.json``. Table 3.1's caption says "4 different seeds"
(our ``quick`` preset), Table A.1 says 10 (``paper``).

End of run, per run: the learned mean Q at every state, the check Q(s0, .) ~ 10 and
Q(s2, left) ~ 8.1 (within 5 %), and whether the greedy policy settled on LEFT (argmax of
the mean is LEFT in s1 and s2).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from distalign.distributional.config import AgentConfig
from distalign.envs.nchain import (
    LEFT,
    N_STATES,
    REWARD_SETTINGS,
    START_STATE,
    NChainSpec,
    optimal_actions,
    optimal_q,
    return_law,
    w2_quantiles_to_law,
)
from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import (
    BAND_LABEL,
    band_legend_entry,
    bootstrap_mean_ci,
    kilo_ticks,
    pyplot,
)
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

MAIN_ALGOS = ("qrdqn", "dltv", "pdltv", "pqr")
LABELS = {"qrdqn": "QR-DQN", "dltv": "DLTV", "pdltv": "p-DLTV", "pqr": "PQR"}
MAIN_SETTING = (5.0, 13.0)
CURVE_EVERY = 100
GAMMA = 0.9

#: The three counts of optimal behaviour, primary first (see the module docstring).
COUNTS = {
    "left_interior": "LEFT in s1-s3",
    "s0_episodes": "episodes ending in s0",
    "left_all": "LEFT at any step (the text's count)",
    "left_or_end": "LEFT in s1-s3 or any step in s0/s4 (the text's count, end-state ties to a_1)",
}
PRIMARY = "left_interior"
REPLICATES = ("independent", "paired")
Q_CHECK_TOL = 0.05  # relative tolerance of the end-of-run Q* check

# smoke: a small, fast learner (seconds per run) on which the chapter's mechanism shows
_SMOKE_AGENT = dict(n_quantiles=32, hidden=[64, 64], start_steps=100, eps_decay_steps=500,
                    lr=1e-3)

PRESETS = {
    "smoke": dict(steps=1500, seeds=2, settings=[(5.0, 13.0), (1.0, 17.0)],
                  agent=_SMOKE_AGENT),
    "quick": dict(steps=20_000, seeds=4, settings=list(REWARD_SETTINGS), agent={}),
    "paper": dict(steps=20_000, seeds=10, settings=list(REWARD_SETTINGS), agent={}),
}

SENS_GRID = (1.0, 5.0, 10.0, 50.0, 100.0, 500.0, 1000.0, 5000.0)
SENS_PRESETS = {
    "smoke": dict(steps=1500, seeds=2, grid=[1.0, 500.0], agent=_SMOKE_AGENT),
    "quick": dict(steps=20_000, seeds=3, grid=list(SENS_GRID), agent={}),
    "paper": dict(steps=20_000, seeds=5, grid=list(SENS_GRID), agent={}),
}

STUDY_PRESETS = {"nchain": PRESETS, "nchain-sensitivity": SENS_PRESETS}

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


def _file_key(setting) -> str:
    a, b = setting
    return f"{a:g}_{b:g}".replace(".", "p").replace("-", "m")


def run_seed(replicate: int, algo: str, setting, cell: str = "",
             replicates: str = "independent") -> int:
    """The seed of one run: its replicate index when ``paired``; otherwise a seed derived
    from (replicate, algorithm, setting, cell) with ``numpy.random.SeedSequence``, so that no
    two runs of a study share a network, start-step actions or reward draws."""
    require(replicates in REPLICATES,
            f"replicates must be one of {REPLICATES}, got {replicates!r}")
    if replicates == "paired":
        return int(replicate)
    label = zlib.crc32(f"nchain|{algo}|{setting_key(setting)}|{cell}".encode())
    return int(np.random.SeedSequence([int(replicate), label]).generate_state(1)[0])


def oracle_counts(steps: int) -> dict[str, int]:
    """Each count of an agent performing LEFT, LEFT, LEFT (s2 -> s1 -> s0, 3-step episodes)
    from the first step to the last."""
    return {"left_interior": 2 * (steps // 3) + min(steps % 3, 2), "s0_episodes": steps // 3,
            "left_all": steps, "left_or_end": steps}


def split_overrides(overrides: dict | None) -> tuple[dict, str]:
    """(AgentConfig overrides, replicate design) from a study's ``overrides``."""
    agent = dict(overrides or {})
    replicates = agent.pop("replicates", "independent")
    require(replicates in REPLICATES,
            f"replicates must be one of {REPLICATES}, got {replicates!r}")
    return agent, replicates


def train_nchain_batch(algo: str, agent: dict, steps: int, seeds: list[int],
                       settings: list[list[float]], per_run: dict | None = None,
                       gamma: float = GAMMA) -> dict[str, np.ndarray]:
    """Train one batch (run r: ``seeds[r]`` on reward setting ``settings[r]``); summarise it.

    Top-level and JSON-argumented so it can run in a worker process and be resumed. Returns
    the three counts of :data:`COUNTS` per run, their cumulative curves every
    ``CURVE_EVERY`` steps, the Q*-optimal count, the learned mean Q (R, S, A) and the
    quantiles at (s2, left/right) at the end.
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
    interior = (states > 0) & (states < N_STATES - 1)
    per_step = {"left_all": left, "left_interior": left & interior,
                # acting in s0 always ends the episode there: one step in s0 = one episode
                "s0_episodes": states == 0,
                # every end-state step scored as a_1, as a tie-break to the lowest index of
                # six equal values would
                "left_or_end": (left & interior) | ~interior}
    qopt = np.zeros_like(left)
    for r, s in enumerate(settings):
        mask = optimal_actions(NChainSpec(right_modes=tuple(s)), gamma)
        qopt[:, r] = mask[states[:, r], acts[:, r]]
    out = {"qopt_counts": qopt.sum(0), "episodes": np.array([len(e) for e in log.episodes]),
           "seconds": np.array(log.seconds), "seeds": np.array(seeds, dtype=np.int64)}
    for name, hits in per_step.items():
        out[name] = hits.sum(0)
        out[f"cum_{name}"] = np.cumsum(hits, axis=0)[CURVE_EVERY - 1 :: CURVE_EVERY].T
    quant = np.stack([ag.quantiles_at(np.full(len(seeds), s)) for s in range(N_STATES)], 1)
    out["q_means"] = quant.mean(-1)  # (R, S, A)
    out["quantiles_s2"] = quant[:, START_STATE, :2, :]
    return out


def end_of_run(q_means: np.ndarray, setting, gamma: float = GAMMA) -> dict:
    """Per-run end-of-run check of learned mean Q (R, S, A) against the exact Q*: Q(s0, .)
    (Q* = 10 for every action), Q(s2, left) (Q* = 8.1), and whether the greedy policy (argmax
    of the mean, ties to the lowest index) settled on LEFT in s1 and s2."""
    qstar = optimal_q(NChainSpec(right_modes=tuple(setting)), gamma)
    s0, s2l = q_means[:, 0, :], q_means[:, START_STATE, LEFT]
    ok0 = (np.abs(s0 - qstar[0]) <= Q_CHECK_TOL * np.abs(qstar[0])).all(1)
    ok2 = np.abs(s2l - qstar[START_STATE, LEFT]) <= Q_CHECK_TOL * abs(qstar[START_STATE, LEFT])
    greedy = q_means.argmax(-1)  # (R, S)
    settled = (greedy[:, 1] == LEFT) & (greedy[:, START_STATE] == LEFT)
    return {"q_s0_mean": s0.mean(1).tolist(), "q_s0_max_error": np.abs(s0 - qstar[0]).max(1)
            .tolist(), "q_s2_left": s2l.tolist(), "q_s2_right": q_means[:, START_STATE, 1]
            .tolist(), "q_star_s0": float(qstar[0, 0]),
            "q_star_s2_left": float(qstar[START_STATE, LEFT]),
            "q_check": (ok0 & ok2).tolist(), "q_check_passed": int((ok0 & ok2).sum()),
            "settled_left": settled.tolist(), "settled_left_fraction": float(settled.mean())}


def count_summary(values: np.ndarray) -> dict:
    values = np.asarray(values, dtype=np.float64)
    n = len(values)
    lo, hi = bootstrap_mean_ci(values)
    return {"per_run": values.astype(int).tolist(), "mean": float(values.mean()),
            "std": float(values.std(ddof=1)) if n > 1 else 0.0, "ci95": [lo, hi]}


def fmt_count(summary: dict) -> str:
    """``mean ± std`` of a :func:`count_summary` (the mean alone for one run)."""
    if len(summary["per_run"]) < 2:
        return f"{summary['mean']:.0f}"
    return f"{summary['mean']:.0f} ± {summary['std']:.0f}"


# ----------------------------------------------------------------------------------- Table 3.1
def run_nchain(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
               algos: tuple[str, ...] = MAIN_ALGOS, overrides: dict | None = None) -> dict:
    """``distalign reproduce nchain``: Table 3.1, Fig. 3.5 and Fig. 3.6.

    ``overrides``: AgentConfig fields for every run, ``replicates`` (``independent``, the
    default, or ``paired``) and ``settings`` (a subset of the reward settings; a run's seed
    does not depend on which others are trained, so these runs are those of the full
    table)."""
    p = check_preset(preset, PRESETS)
    agent_over, replicates = split_overrides(overrides)
    if "settings" in agent_over:  # a subset of the columns, e.g. [(5, 13)]
        p["settings"] = agent_over.pop("settings")
        require(len(p["settings"]) >= 1 and all(len(s) == 2 for s in p["settings"]),
                f"settings must be a non-empty list of pairs (a, b), got {p['settings']!r}")
    p["agent"] = {**p["agent"], **agent_over}
    out = Path(out)
    settings = [tuple(float(x) for x in s) for s in p["settings"]]
    reps = list(range(p["seeds"]))
    cfg = AgentConfig(**p["agent"])
    seeds = {(a, s): [run_seed(r, a, s, replicates=replicates) for r in reps]
             for a in algos for s in settings}
    write_config(out, {"study": "nchain", "preset": preset, "steps": p["steps"],
                       "replicates": replicates, "n_replicates": len(reps),
                       "settings": settings, "algos": list(algos), "gamma": GAMMA,
                       "run_seeds": {f"{a} {setting_key(s)}": v for (a, s), v in seeds.items()},
                       "agent": cfg.to_dict()})
    # setting by setting, (5, 13) first: an interrupted study has whole columns to show
    order = sorted(settings, key=lambda s: s != MAIN_SETTING)
    jobs = [Job(f"{algo}-{_file_key(s)}", train_nchain_batch,
                dict(algo=algo, agent=p["agent"], steps=p["steps"], seeds=seeds[algo, s],
                     settings=[list(s)] * len(reps)))
            for s in order for algo in algos]
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "nchain")
    cells = {(a, s): res[f"{a}-{_file_key(s)}"] for a in algos for s in settings}

    results = {"preset": preset, "steps": p["steps"], "replicates": replicates,
               "n_replicates": len(reps), "network": {"hidden": list(cfg.hidden),
                                                      "init": cfg.init, "lr": cfg.lr},
               "oracle": oracle_counts(p["steps"]), "primary_count": PRIMARY,
               "count_definitions": COUNTS, "settings": [setting_key(s) for s in settings],
               "algorithms": {}}
    for algo in algos:
        per = {}
        for s in settings:
            d = cells[algo, s]
            per[setting_key(s)] = {
                "seeds": d["seeds"].tolist(),
                "counts": {k: count_summary(d[k]) for k in COUNTS},
                "qopt_counts": d["qopt_counts"].tolist(),
                "end_of_run": end_of_run(d["q_means"], s)}
        results["algorithms"][algo] = {
            "settings": per, "seconds": float(sum(cells[algo, s]["seconds"] for s in settings))}
    cols = [setting_key(s) for s in settings]
    results["comparisons"] = {k: compare(results, algos, cols, k) for k in (PRIMARY, "left_all")}
    results["fig_3_5"] = _densities(cells, algos, settings, out, preset, len(reps))
    results["table_md"] = _table(results, algos, settings, cfg)
    write_text(out / "table.md", results["table_md"])
    _curves(cells, algos, settings, p["steps"], out, preset, len(reps))
    write_json(out / "results.json", results)
    return results


def _count_table(results: dict, algos, cols: list[str], key: str, oracle: int) -> list[str]:
    lines = ["| Reward setting | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for algo in algos:
        per = results["algorithms"][algo]["settings"]
        cells = [fmt_count(per[c]["counts"][key]) for c in cols]
        lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    lines.append("| Oracle | " + " | ".join(f"{oracle}" for _ in cols) + " |")
    return lines


#: The ordering Table 3.1 shows (PQR ≈ p-DLTV > QR-DQN > DLTV; §3.3.1) as pairwise differences.
CLAIMED = (("pqr", "qrdqn"), ("pdltv", "qrdqn"), ("qrdqn", "dltv"), ("pqr", "pdltv"))


def compare(results: dict, algos, cols: list[str], key: str) -> dict:
    """The claimed pairwise differences of count ``key`` per setting: mean difference and its
    95 % Welch interval over the two algorithms' replicates (independent runs by default;
    under ``paired`` replicates this is conservative), and the verdict: ``>`` or ``<`` where
    the interval excludes 0, ``≈`` where it does not."""
    from distalign.experiments.stats import welch_difference

    out = {}
    for a, b in CLAIMED:
        if a not in algos or b not in algos:
            continue
        row = {}
        for c in cols:
            runs = [np.asarray(results["algorithms"][x]["settings"][c]["counts"][key]
                               ["per_run"], dtype=np.float64) for x in (a, b)]
            d, lo, hi = welch_difference(*runs)
            row[c] = {"difference": d, "low": lo, "high": hi,
                      "verdict": ">" if lo > 0 else "<" if hi < 0 else "≈"}
        out[f"{a}-{b}"] = row
    return out


def _compare_table(comparisons: dict, cols: list[str]) -> list[str]:
    lines = ["| difference | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for pair, row in comparisons.items():
        a, b = pair.split("-")
        cells = [f"{v['difference']:+.0f} [{v['low']:+.0f}, {v['high']:+.0f}] {v['verdict']}"
                 for v in (row[c] for c in cols)]
        lines.append(f"| {LABELS.get(a, a)} − {LABELS.get(b, b)} | " + " | ".join(cells) + " |")
    return lines


def _table(results: dict, algos, settings, cfg: AgentConfig) -> str:
    cols = [setting_key(s) for s in settings]
    n = results["n_replicates"]
    steps = results["steps"]
    head = (f"N-Chain, preset {results['preset']}: {n} {results['replicates']} replicates per "
            f"algorithm and setting, {steps:,} agent steps each; MLP "
            f"{list(cfg.hidden)}, init {cfg.init}, lr {cfg.lr:g}. Mean ± std over replicates.")
    lines = [head, ""]
    for i, (key, label) in enumerate(COUNTS.items()):
        tag = " (primary)" if key == PRIMARY else ""
        lines += [f"**{chr(ord('A') + i)}. {label}{tag}**", ""]
        lines += _count_table(results, algos, cols, key, results["oracle"][key]) + [""]
    if n > 1 and any(results["comparisons"].values()):
        for key in (PRIMARY, "left_all"):
            tag = chr(ord("A") + list(COUNTS).index(key))
            lines += [f"The chapter's ordering on count {tag}: mean difference [95 % Welch "
                      "interval, per cell, not corrected for the number of cells]; > or < "
                      "where the interval excludes 0, ≈ where it does not (the text claims "
                      "PQR ≈ p-DLTV > QR-DQN > DLTV):", ""]
            lines += _compare_table(results["comparisons"][key], cols) + [""]
    reported = [REPORTED_TABLE_3_1.get(a) for a in algos]
    if all(r is not None for r in reported) and len(settings) == 8:
        lines += ["Reported in the dissertation (Table 3.1; its count is C's), for comparison:",
                  "", "| Reward setting | " + " | ".join(cols) + " |",
                  "|---" * (len(cols) + 1) + "|"]
        for algo, rep in zip(algos, reported, strict=True):
            lines.append(f"| {LABELS[algo]} | " + " | ".join(str(v) for v in rep) + " |")
        lines.append("")
    lines += [f"End of run: runs whose greedy policy settled on LEFT / runs whose learned Q "
              f"passes Q(s0, .) ≈ 10 and Q(s2, left) ≈ 8.1 (within {Q_CHECK_TOL:.0%}), of {n}:",
              "", "| Reward setting | " + " | ".join(cols) + " |",
              "|---" * (len(cols) + 1) + "|"]
    for algo in algos:
        per = results["algorithms"][algo]["settings"]
        cells = []
        for c in cols:
            e = per[c]["end_of_run"]
            cells.append(f"{sum(e['settled_left'])} / {e['q_check_passed']}")
        lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    main = setting_key(MAIN_SETTING if MAIN_SETTING in settings else settings[0])
    lines += ["", f"Per run, setting {main}: learned mean Q(s0, .) / Q(s2, left) at the end "
              "(exact 10 / 8.1); * = settled on LEFT", "", "| algorithm | runs |", "|---|---|"]
    for algo in algos:
        e = results["algorithms"][algo]["settings"][main]["end_of_run"]
        runs = [f"{a:.2f} / {b:.2f}{'*' if ok else ''}" for a, b, ok in
                zip(e["q_s0_mean"], e["q_s2_left"], e["settled_left"], strict=True)]
        lines.append(f"| {LABELS.get(algo, algo)} | " + ", ".join(runs) + " |")
    return "\n".join(lines) + "\n"


def _densities(cells, algos, settings, out: Path, preset: str, n_reps: int) -> dict:
    """Fig. 3.5: the learned return distributions at (s2, left/right) against the exact laws.

    Drawn as the step CDF of the N learned quantiles themselves (every replicate, thin),
    beside the ground-truth CDF (dashed): a kernel density of 200 atoms would smear the two
    narrow modes into what it assumes, not what was learned."""
    plt = pyplot()
    main = MAIN_SETTING if MAIN_SETTING in settings else settings[0]
    spec = NChainSpec(right_modes=main)
    laws = {LEFT: return_law(spec, GAMMA, START_STATE, 0),
            1: return_law(spec, GAMMA, START_STATE, 1)}
    summary = {"setting": setting_key(main), "truth": {}, "algorithms": {}}
    for a, name in ((0, "left"), (1, "right")):
        summary["truth"][name] = {"mean": laws[a].mean(), "std": laws[a].std()}
    fig, axes = plt.subplots(1, len(algos), figsize=(3.3 * len(algos), 3.3), squeeze=False,
                             sharey=True, layout="constrained")
    xs = np.linspace(2, 13, 1200)
    for ax, algo in zip(axes[0], algos, strict=True):
        q = cells[algo, main]["quantiles_s2"]  # (R, 2, N)
        stats = {}
        for a, name, color in ((0, "left", "tab:blue"), (1, "right", "tab:red")):
            w2 = [w2_quantiles_to_law(q[r, a], laws[a]) for r in range(q.shape[0])]
            stats[name] = {"mean": float(q[:, a].mean()), "std": float(q[:, a].std(axis=1).mean()),
                           "w2_per_seed": w2, "w2_mean": float(np.mean(w2))}
            ax.plot(xs, laws[a].cdf(xs), color=color, ls="--", lw=1.2)
            n = q.shape[-1]
            for r in range(q.shape[0]):
                theta = np.sort(q[r, a])
                ax.step(np.concatenate([[xs[0]], theta, [xs[-1]]]),
                        np.concatenate([[0.0], np.arange(1, n + 1) / n, [1.0]]), where="post",
                        color=color, lw=0.9, alpha=0.55,
                        label=f"(s2, {name})" if r == 0 else None)
        summary["algorithms"][algo] = stats
        ax.set_title(LABELS.get(algo, algo), fontsize=10)
        ax.set_xlabel("return")
        ax.set_xlim(xs[0], xs[-1])
    axes[0][0].set_ylabel("CDF")
    axes[0][0].legend(fontsize=7, loc="upper left", title="learned (step)\ndashed: truth",
                      title_fontsize=7)
    fig.suptitle(f"Fig. 3.5: learned return distributions at s2, setting {setting_key(main)}; "
                 f"preset {preset}, {n_reps} replicates each", fontsize=10)
    save_figure(fig, out / "fig3_5_densities.png")
    plt.close(fig)
    return summary


def _curves(cells, algos, settings, steps, out: Path, preset: str, n_reps: int) -> None:
    """Fig. 3.6: cumulative primary count vs agent steps, mean and a 95 % bootstrap interval
    of the mean (+ every count's mean curve in metrics.csv)."""
    plt = pyplot()
    rows = []
    grid = np.arange(CURVE_EVERY, steps + 1, CURVE_EVERY)
    for algo in algos:
        for s in settings:
            d = cells[algo, s]
            means = {k: d[f"cum_{k}"].mean(0) for k in COUNTS}
            for j, step in enumerate(grid):
                rows.append({"step": int(step), "algo": algo, "setting": setting_key(s),
                             **{f"cum_{k}_mean": float(means[k][j]) for k in COUNTS}})
    write_csv(out / "metrics.csv", rows)
    main = MAIN_SETTING if MAIN_SETTING in settings else settings[0]
    fig, ax = plt.subplots(figsize=(5.2, 3.8), layout="constrained")
    for algo in algos:
        c = cells[algo, main][f"cum_{PRIMARY}"].astype(np.float64)  # (R, T/CURVE_EVERY)
        line, = ax.plot(grid, c.mean(0), label=LABELS.get(algo, algo))
        lo, hi = bootstrap_mean_ci(c)
        ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.18, lw=0)
    oracle = np.array([oracle_counts(int(t))[PRIMARY] for t in grid])
    ax.plot(grid, oracle, "k--", lw=1, label="oracle")
    band_legend_entry(ax)
    ax.set_xlabel("agent steps")
    ax.set_ylabel(f"cumulative {COUNTS[PRIMARY]}")
    ax.set_ylim(bottom=0)
    kilo_ticks(ax, "x")
    kilo_ticks(ax, "y")
    ax.set_title(f"Fig. 3.6, setting {setting_key(main)}: preset {preset}, {n_reps} replicates "
                 "each", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    save_figure(fig, out / "fig3_6_optimal_counts.png")
    plt.close(fig)


# ----------------------------------------------------------------------------------- Fig. 3.7
SENS_ALGOS = {"dltv": "c", "pdltv": "c", "pqr": "delta0"}


def run_sensitivity(preset: str, out: Path, quiet: bool = False,
                    workers: int | None = None, overrides: dict | None = None) -> dict:
    """``distalign reproduce nchain-sensitivity``: Fig. 3.7, W2 to N(8.1, 0.081^2) vs c/Delta_0.

    W2 is the exact 2-Wasserstein distance between the learned quantile distribution of
    (s2, left) at the end of training and its ground truth gamma^2 N(10, 0.1^2); QR-DQN (no
    such hyperparameter) is the reference line. Reward setting (5, 13). The primary count
    (LEFT in s1-s3) of every grid value is reported too: it is how DLTV's count moves over
    Table A.1's c grid. Replicates are independent per (algorithm, grid value) as in
    :func:`run_nchain`.
    """
    p = check_preset(preset, SENS_PRESETS)
    agent_over, replicates = split_overrides(overrides)
    p["agent"] = {**p["agent"], **agent_over}
    require(len(p["grid"]) >= 1, "empty grid")
    out = Path(out)
    reps = list(range(p["seeds"]))
    grid = [float(g) for g in p["grid"]]
    settings = [list(MAIN_SETTING)] * (len(grid) * len(reps))
    write_config(out, {"study": "nchain-sensitivity", "preset": preset, "steps": p["steps"],
                       "replicates": replicates, "n_replicates": len(reps), "grid": grid,
                       "setting": list(MAIN_SETTING),
                       "agent": AgentConfig(**p["agent"]).to_dict()})
    jobs = [Job(algo, train_nchain_batch,
                dict(algo=algo, agent=p["agent"], steps=p["steps"],
                     seeds=[run_seed(r, algo, MAIN_SETTING, f"{field}={g:g}", replicates)
                            for g in grid for r in reps],
                     settings=settings, per_run={field: [g for g in grid for _ in reps]}))
            for algo, field in SENS_ALGOS.items()]
    jobs.append(Job("qrdqn", train_nchain_batch,
                    dict(algo="qrdqn", agent=p["agent"], steps=p["steps"],
                         seeds=[run_seed(r, "qrdqn", MAIN_SETTING, replicates=replicates)
                                for r in reps],
                         settings=[list(MAIN_SETTING)] * len(reps))))
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "nchain-sensitivity")
    law = return_law(NChainSpec(right_modes=MAIN_SETTING), GAMMA, START_STATE, LEFT)
    n = len(reps)

    def w2s(q):
        return [w2_quantiles_to_law(q[r, 0], law) for r in range(q.shape[0])]

    results = {"preset": preset, "steps": p["steps"], "grid": grid, "replicates": replicates,
               "truth": {"mean": law.mean(), "std": law.std()}, "algorithms": {}}
    rows = []
    for algo, field in SENS_ALGOS.items():
        w = np.array(w2s(res[algo]["quantiles_s2"])).reshape(len(grid), n)
        cnt = np.asarray(res[algo][PRIMARY]).reshape(len(grid), n)
        results["algorithms"][algo] = {"hyperparameter": field, "w2_per_seed": w.tolist(),
                                       "w2_mean": w.mean(1).tolist(),
                                       f"{PRIMARY}_per_seed": cnt.tolist(),
                                       f"{PRIMARY}_mean": cnt.mean(1).tolist()}
        for g, row, crow in zip(grid, w, cnt, strict=True):
            rows.append({"algo": algo, field: g, "w2_mean": float(row.mean()),
                         "w2_std": float(row.std()), f"{PRIMARY}_mean": float(crow.mean())})
    wq = np.array(w2s(res["qrdqn"]["quantiles_s2"]))
    cq = np.asarray(res["qrdqn"][PRIMARY])
    results["algorithms"]["qrdqn"] = {"w2_per_seed": wq.tolist(), "w2_mean": float(wq.mean()),
                                      f"{PRIMARY}_mean": float(cq.mean())}
    write_csv(out / "metrics.csv", rows)
    head = "| algorithm | " + " | ".join(f"{g:g}" for g in grid) + " |"
    sep = "|---" * (len(grid) + 1) + "|"
    lines = ["W2 distance of the learned (s2, left) distribution to N(8.1, 0.081^2) "
             f"after {p['steps']:,} steps, mean over {n} replicates (Fig. 3.7)", "", head, sep]
    for algo in SENS_ALGOS:
        vals = results["algorithms"][algo]["w2_mean"]
        lines.append(f"| {LABELS[algo]} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    lines.append("| QR-DQN (reference) | " + " | ".join(f"{wq.mean():.3f}" for _ in grid) + " |")
    lines += ["", f"{COUNTS[PRIMARY]} (primary count), mean over {n} replicates", "", head, sep]
    for algo in SENS_ALGOS:
        vals = results["algorithms"][algo][f"{PRIMARY}_mean"]
        lines.append(f"| {LABELS[algo]} | " + " | ".join(f"{v:.0f}" for v in vals) + " |")
    lines.append("| QR-DQN (reference) | " + " | ".join(f"{cq.mean():.0f}" for _ in grid) + " |")
    results["table_md"] = "\n".join(lines) + "\n"
    write_text(out / "table.md", results["table_md"])
    _sens_plot(results, grid, out, preset, n)
    write_json(out / "results.json", results)
    return results


def _sens_plot(results, grid, out: Path, preset: str, n_reps: int) -> None:
    """Fig. 3.7: W2 against the bonus scale. The band is a bootstrap interval of the mean
    over replicates, not +- std: W2 is >= 0 and a few diverged replicates would send a
    symmetric band below zero and hide whether the curves really differ."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5), layout="constrained")
    for algo in SENS_ALGOS:
        w = np.asarray(results["algorithms"][algo]["w2_per_seed"], dtype=np.float64)  # (G, R)
        ax.plot(grid, results["algorithms"][algo]["w2_mean"], marker="o", label=LABELS[algo])
        if w.shape[1] > 1:
            lo, hi = bootstrap_mean_ci(w, axis=1)
            ax.fill_between(grid, lo, hi, color=ax.lines[-1].get_color(), alpha=0.18, lw=0)
    ax.axhline(results["algorithms"]["qrdqn"]["w2_mean"], color="k", ls="--", label="QR-DQN")
    if n_reps > 1:
        band_legend_entry(ax, BAND_LABEL)
    ax.set_xscale("log")
    ax.set_ylim(bottom=0)
    ax.set_xlabel("c (DLTV, p-DLTV) or Delta_0 (PQR)")
    ax.set_ylabel("W2 to N(8.1, 0.081^2)")
    ax.set_title(f"Fig. 3.7: hyperparameter sensitivity; preset {preset}, {n_reps} replicates",
                 fontsize=9)
    ax.legend(fontsize=7)
    save_figure(fig, out / "fig3_7_sensitivity.png")
    plt.close(fig)
