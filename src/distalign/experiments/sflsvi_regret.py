"""``reproduce sflsvi-regret``: cumulative regret of SF-LSVI and its baselines (chapter 4).

The dissertation states Reg(K) = O~(d_E H^{3/2} sqrt(K)) for SF-LSVI (Thm 4.5.5; the bound is
refuted in docs/algorithms/chapter4-errata.md) but runs no experiment. This study measures, on
three exact MDPs (episodic RiverSwim, a random tabular MDP, a random linear MDP with its own
features), the regret against the exact V*: each episode's policy is evaluated exactly
(``distalign.lsvi.runner``), so the curves carry no return noise.

Without hindsight. Every learner's bonus scale (and the ridge lambda of the linear learners)
is chosen on the *tuning* seeds; the chosen point is then run on the disjoint *report* seeds,
and only those runs are reported (both seed lists are in results.json). A numeric grid whose
best point is at its edge is extended geometrically (half decades) until the best point is
interior, so that no learner is judged at the edge of its grid; ``interior`` records whether
that was reached within :data:`MAX_EXTENSIONS` steps.

Reference points, also on the report seeds: "theory", the bonus of the analyses with their
constants set to 1 (``lsvi.config.theory_bonus``), for the linear learners (with lambda = 1);
UCBVI's published constants (scale 1) and scale 0 (greedy play on the empirical model, with
Q = H at untried pairs: optimistic initial values and nothing else). Jin et al.'s lambda = 1 acts,
with one-hot (or nearly one-hot) features, as one pseudo-observation of return 0 at every
(s, a), a pessimism the bonus must first overcome, so lambda = 0.01 is swept too.

SF-LSVI is reported with N = 4 normalized moments. Its actions are LSVI-UCB's for any product
function class at the same bonus, whatever N (the errata page proves it). So its regret does
not depend on N, and the tuning sweep runs SF-LSVI (per-step and pooled) with N = 1, which
costs a fraction of N = 4's moment regressions and projections and selects the same point.
LSVI-UCB's own tuning would select the same point too, so it runs there (and at its theory
scale) on the report seeds. The study checks all of this: the per-seed regret of SF-LSVI
(N = 4) against LSVI-UCB on the report seeds (``max_regret_gap_sf_vs_lsvi_ucb``), and the
actions across N in {1, 2, 4, 8}, raw or normalized moments, with or without projection or
the cross-term bonus (``steering``). At the theory scale both
learners' Q is clipped at H at every pair in (nearly) every episode, so they tie everywhere and
play uniformly at random: their equality there says nothing (``capped_fraction``).

Alg. 5 line 5 pools the transitions of every step into each step's regression. The study runs
that literal reading (``sf-lsvi-pooled``) beside the per-step default: pooling multiplies the
data by H and is exact when the MDP is stationary (RiverSwim), and regresses on the wrong
kernels when it is not (the random MDPs are step-dependent).

The log-log slope of the mean cumulative-regret curve over the last 90% of episodes is
reported: sqrt(K) growth has slope 0.5, linear regret slope 1.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from distalign.envs.finite import features_for, make_mdp, optimal_values
from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import band_legend_entry, kilo_ticks, mean_band, n_seeds, pyplot
from distalign.io import save_figure, write_config, write_csv, write_json, write_text
from distalign.lsvi.config import LSVIConfig, theory_bonus
from distalign.lsvi.runner import run_learner

# label -> (algorithm, extra config): SF-LSVI read two ways is two learners here
LEARNERS = {"sf-lsvi": ("sf-lsvi", {}), "sf-lsvi-pooled": ("sf-lsvi", {"pooled": True}),
            "lsvi-ucb": ("lsvi-ucb", {}), "ucbvi-hoeffding": ("ucbvi-hoeffding", {}),
            "ucbvi-bernstein": ("ucbvi-bernstein", {}), "lsvi-egreedy": ("lsvi-egreedy", {}),
            "random": ("random", {})}
LABELS = {"sf-lsvi": "SF-LSVI", "sf-lsvi-pooled": "SF-LSVI pooled (Alg. 5 l.5)",
          "lsvi-ucb": "LSVI-UCB", "ucbvi-hoeffding": "UCBVI-H", "ucbvi-bernstein": "UCBVI-B",
          "lsvi-egreedy": "eps-greedy LSVI", "random": "random"}
LINEAR = ("sf-lsvi", "sf-lsvi-pooled", "lsvi-ucb", "lsvi-egreedy")
UCBVI = ("ucbvi-hoeffding", "ucbvi-bernstein")
LINEAR_GRID = ("theory", 10.0, 3.0, 1.0, 0.3)
LAMS = (1.0, 0.01)  # ridge lambda of the linear learners; "theory" only with Jin et al.'s 1
UCBVI_GRID = (1.0, 0.01, 0.003, 0.001, 0.0003)  # 1.0 = the published constants
MAX_EXTENSIONS = 10  # half-decade steps added at most to a grid whose best point is an edge
STEER_N = (1, 2, 4, 8)
STEER_VARIANTS = {"default": {}, "no projection": {"project": False},
                  "no cross-term bonus": {"cross_term_bonus": False}}

_MDPS = {"riverswim": {"name": "riverswim", "H": 20, "kwargs": {"S": 6}},
         "random": {"name": "random", "H": 10, "kwargs": {"S": 10, "A": 3}},
         "linear": {"name": "linear", "H": 10, "kwargs": {"S": 20, "A": 4, "d": 8}}}
PRESETS = {
    "smoke": {"K": 100, "tune_seeds": 1, "report_seeds": 2, "mdps": {
        "riverswim": {"name": "riverswim", "H": 6, "kwargs": {"S": 4}},
        "random": {"name": "random", "H": 4, "kwargs": {"S": 4, "A": 2}},
        "linear": {"name": "linear", "H": 4, "kwargs": {"S": 8, "A": 3, "d": 4}}},
        "grid": ("theory", 3.0, 1.0), "lams": (1.0,), "ucbvi_grid": (1.0, 0.01, 0.003),
        "max_extensions": 1, "steer_K": 30, "steer_n": (1, 4)},
    "quick": {"K": 1000, "tune_seeds": 3, "report_seeds": 5, "mdps": _MDPS,
              "grid": LINEAR_GRID, "lams": LAMS, "ucbvi_grid": UCBVI_GRID,
              "steer_K": 300, "steer_n": STEER_N},
    "paper": {"K": 20000, "tune_seeds": 5, "report_seeds": 10, "mdps": _MDPS,
              "grid": LINEAR_GRID, "lams": LAMS, "ucbvi_grid": UCBVI_GRID,
              "steer_K": 2000, "steer_n": STEER_N},
}
MDP_SEED = 0  # the random MDPs are one fixed instance; seeds vary the interaction
REPORT_SEED0 = 1000  # report seeds are REPORT_SEED0, REPORT_SEED0 + 1, ...: never tuning seeds


def build_mdp(spec: dict):
    return make_mdp(spec["name"], spec["H"], np.random.default_rng(MDP_SEED), **spec["kwargs"])


def resolve_bonus(algo: str, value, mdp, K: int, n_moments: int, delta: float) -> float:
    """A grid point: a number, or ``"theory"`` for the analysis' scale."""
    if value != "theory":
        return float(value)
    d = features_for(mdp).shape[-1]
    return theory_bonus(algo, n_moments, mdp.H, d, K, delta)


def regret_job(mdp_spec: dict, cfg: dict, K: int, seeds: list[int]) -> dict[str, np.ndarray]:
    """One (MDP, learner, bonus) cell over the given seeds: per-episode exact regret (float64)
    and the learner's counters."""
    mdp = build_mdp(mdp_spec)
    config = LSVIConfig(**cfg)
    regret, seconds = [], 0.0
    counts = dict.fromkeys(("projected", "checked", "decisions", "capped"), 0)
    names = {"projected": "moment_vectors_projected", "checked": "moment_vectors_checked",
             "decisions": "decisions", "capped": "decisions_all_capped"}
    for seed in seeds:
        r = run_learner(mdp, config, K, seed)
        regret.append(r["regret"])
        seconds += r["seconds"]
        for k, name in names.items():
            counts[k] += r.get(name, 0)
    return {"regret": np.array(regret), "seconds": np.array(seconds),
            **{k: np.array(v) for k, v in counts.items()}}


def steering_job(mdp_spec: dict, bonus: float, lam: float, K: int, seed: int,
                 n_list: list[int]) -> dict[str, np.ndarray]:
    """LSVI-UCB's actions and SF-LSVI's for every N in ``n_list``, normalized or raw moments,
    and each of :data:`STEER_VARIANTS`, at one bonus and seed: (1 + runs, K, H) actions."""
    mdp = build_mdp(mdp_spec)
    acts = [run_learner(mdp, LSVIConfig(algo="lsvi-ucb", bonus=bonus, lam=lam), K,
                        seed)["actions"]]
    for n in n_list:
        for normalize in (True, False):
            for extra in STEER_VARIANTS.values():
                cfg = LSVIConfig(algo="sf-lsvi", n_moments=n, normalize=normalize, bonus=bonus,
                                 lam=lam, **extra)
                acts.append(run_learner(mdp, cfg, K, seed)["actions"])
    return {"actions": np.array(acts)}


def loglog_slope(cum: np.ndarray, start_frac: float = 0.1) -> float:
    """Least-squares slope of log Reg(k) against log k over k >= start_frac * K."""
    K = cum.shape[-1]
    k = np.arange(1, K + 1)
    sel = (k >= max(2, int(start_frac * K))) & (cum > 0)
    if sel.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(k[sel]), np.log(cum[sel]), 1)[0])


def _key(phase: str, mdp: str, label: str, bonus, lam: float) -> str:
    text = f"{bonus:g}" if isinstance(bonus, float) else str(bonus)
    return f"{phase}__{mdp}__{label}__{text}__lam{lam:g}".replace(".", "p").replace("+", "")


def half_decade(value: float, up: bool) -> float:
    """The next point of the 1-3-10 ladder above or below ``value`` (0.003 -> 0.001 / 0.01)."""
    e = math.floor(math.log10(value) + 1e-9)
    lead = value / 10**e
    if up:
        return (3.0 if lead < 2 else 10.0) * 10**e
    return (1.0 if lead > 2 else 0.3) * 10**e


def _extension(points: list[tuple[object, float]]) -> float | None:
    """The grid point to add when the best of ``points`` (value, regret) is an edge of the
    numeric part of the grid, else None."""
    numeric = sorted((v, r) for v, r in points if v != "theory" and v > 0)
    if len(numeric) < 2:
        return None
    best = min(points, key=lambda p: p[1])[0]
    if best == numeric[0][0]:
        return half_decade(numeric[0][0], up=False)
    if best == numeric[-1][0]:
        return half_decade(numeric[-1][0], up=True)
    return None


def _cell_stats(regret: np.ndarray, seconds: float) -> dict:
    cum = np.cumsum(regret, axis=1)
    mean = cum.mean(0)
    n, K = regret.shape
    return {"final_regret_mean": float(mean[-1]),
            "final_regret_std": float(cum[:, -1].std(ddof=1)) if n > 1 else 0.0,
            "final_regret_per_seed": cum[:, -1].tolist(),
            "loglog_slope": loglog_slope(mean),
            "last10pct_regret_per_episode": float(regret[:, -max(1, K // 10):].mean()),
            "seconds": float(seconds),
            "episodes_per_second": float(n * K / max(seconds, 1e-9))}


def run_sflsvi_regret(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                      overrides: dict | None = None) -> dict:
    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    K = int(p["K"])
    require(K >= 10, "K must be >= 10")
    tune = list(range(int(p["tune_seeds"])))
    report = list(range(REPORT_SEED0, REPORT_SEED0 + int(p["report_seeds"])))
    require(tune and report and not set(tune) & set(report), "tuning and report seeds must be "
            "non-empty and disjoint")
    workers = workers or default_workers()
    # LSVI-UCB is not tuned on its own: it takes SF-LSVI's actions at every bonus (checked)
    grids = {lab: tuple(p["grid"]) for lab in ("sf-lsvi", "sf-lsvi-pooled")}
    grids.update({lab: tuple(p["ucbvi_grid"]) for lab in UCBVI})
    grids.update({"lsvi-egreedy": (0.0,), "random": (0.0,)})
    lams = tuple(float(x) for x in p["lams"])
    max_ext = int(p.get("max_extensions", MAX_EXTENSIONS))
    base = LSVIConfig()
    mdps = {m: build_mdp(spec) for m, spec in p["mdps"].items()}
    write_config(out, {"study": "sflsvi-regret", "preset": preset, "K": K, "tune_seeds": tune,
                       "report_seeds": report, "mdps": p["mdps"], "mdp_seed": MDP_SEED,
                       "grids": grids, "lams": lams, "max_extensions": max_ext,
                       "steer_K": p["steer_K"], "steer_n": list(p["steer_n"]),
                       "learner_defaults": base.to_dict()})

    def job(phase, mname, label, value, lam, seeds, k=K):
        algo, extra = LEARNERS[label]
        bonus = resolve_bonus(algo, value, mdps[mname], K, base.n_moments, base.delta)
        if phase == "tune" and algo == "sf-lsvi":  # same actions for every N (see above)
            extra = {**extra, "n_moments": 1}
        cfg = LSVIConfig(algo=algo, bonus=bonus, lam=lam, **extra).to_dict()
        return Job(_key(phase, mname, label, value, lam), regret_job,
                   dict(mdp_spec=p["mdps"][mname], cfg=cfg, K=k, seeds=seeds)), bonus

    # ---- tuning: the grid on the tuning seeds, edges extended until the optimum is interior
    groups: dict[tuple, list] = {}  # (mdp, label, lam) -> [(value, bonus, key)]
    for mname in mdps:
        for label, grid in grids.items():
            for lam in (lams if label in LINEAR else (1.0,)):
                groups[(mname, label, lam)] = [v for v in grid
                                               if not (v == "theory" and lam != 1.0)]
    cells: dict[tuple, list] = {g: [] for g in groups}
    res: dict[str, dict] = {}
    todo = [(g, v) for g, vals in groups.items() for v in vals]
    extensions = dict.fromkeys(groups, 0)
    while todo:
        jobs = []
        for g, v in todo:
            jb, bonus = job("tune", *g[:2], v, g[2], tune)
            jobs.append(jb)
            cells[g].append((v, bonus, jb.key))
        res.update(run_jobs(jobs, out, workers, not quiet, "sflsvi-regret tuning"))
        todo = []
        for g, cs in cells.items():
            if len(cs) < 2 or extensions[g] >= max_ext:
                continue
            pts = [(v, float(np.cumsum(res[key]["regret"], 1)[:, -1].mean())) for v, _, key in cs]
            new = _extension(pts)
            if new is not None and new >= 1e-9:
                extensions[g] += 1
                todo.append((g, new))

    # ---- selection on the tuning seeds; the selected and reference points on report seeds
    selected: dict[tuple, tuple] = {}
    for mname in mdps:
        for label in grids:
            cand = [(v, lam, key) for (m, lab, lam), cs in cells.items()
                    if m == mname and lab == label for v, _, key in cs]
            v, lam, _ = min(cand, key=lambda c: res[c[2]]["regret"].sum(1).mean())
            selected[(mname, label)] = (v, lam)
        selected[(mname, "lsvi-ucb")] = selected[(mname, "sf-lsvi")]
    report_jobs, report_cells = [], {}
    for (mname, label), (v, lam) in selected.items():
        points = {"selected": (v, lam)}
        if label in ("sf-lsvi", "lsvi-ucb") and "theory" in p["grid"]:
            points["theory"] = ("theory", 1.0)
        if label in UCBVI:
            points.update({"published": (1.0, 1.0), "greedy": (0.0, 1.0)})
        for name, (pv, plam) in points.items():
            jb, bonus = job("report", mname, label, pv, plam, report)
            if jb.key not in {j.key for j in report_jobs}:
                report_jobs.append(jb)
            report_cells[(mname, label, name)] = (pv, plam, bonus, jb.key)
    # steering check at SF-LSVI's selected point, first report seed
    steer_jobs = []
    for mname in mdps:
        v, lam = selected[(mname, "sf-lsvi")]
        bonus = resolve_bonus("sf-lsvi", v, mdps[mname], K, base.n_moments, base.delta)
        steer_jobs.append(Job(f"steer__{mname}", steering_job,
                              dict(mdp_spec=p["mdps"][mname], bonus=bonus, lam=lam,
                                   K=min(K, int(p["steer_K"])), seed=report[0],
                                   n_list=list(p["steer_n"]))))
    res.update(run_jobs(report_jobs + steer_jobs, out, workers, not quiet,
                        "sflsvi-regret report"))

    # ---- results
    results: dict = {"preset": preset, "K": K, "tune_seeds": tune, "report_seeds": report,
                     "mdps": {}}
    rows = []
    checkpoints = np.unique(np.geomspace(1, K, 40).astype(int))
    for mname, spec in p["mdps"].items():
        mdp = mdps[mname]
        entry = {"spec": spec, "v_star": float(optimal_values(mdp)[1][0] @ mdp.init),
                 "sweep": {}, "selected": {}, "reference": {}}
        for (m, label, lam), cs in cells.items():
            if m != mname:
                continue
            for v, bonus, key in cs:
                r = res[key]
                cell = {"bonus_point": v, "bonus": bonus, "lam": lam, "linear": label in LINEAR,
                        "seeds": "tune", **_cell_stats(r["regret"], float(r["seconds"]))}
                if label.startswith("sf-lsvi"):  # run with N = 1: nothing to project
                    dec = int(r["decisions"])
                    cell["capped_fraction"] = float(r["capped"]) / dec if dec else 0.0
                entry["sweep"].setdefault(label, []).append(cell)
        for sweep in entry["sweep"].values():
            sweep.sort(key=lambda c: (c["lam"], -1.0 if c["bonus_point"] == "theory"
                                      else c["bonus_point"]))
        for (m, label, name), (pv, plam, bonus, key) in report_cells.items():
            if m != mname:
                continue
            r = res[key]
            cell = {"bonus_point": pv, "bonus": bonus, "lam": plam, "linear": label in LINEAR,
                    "seeds": "report", **_cell_stats(r["regret"], float(r["seconds"]))}
            if label.startswith("sf-lsvi"):
                chk, dec = int(r["checked"]), int(r["decisions"])
                cell["projected_fraction"] = float(r["projected"]) / chk if chk else 0.0
                cell["capped_fraction"] = float(r["capped"]) / dec if dec else 0.0
            if name == "selected":
                g = (mname, "sf-lsvi" if label == "lsvi-ucb" else label, plam)
                nums = sorted(v for v, _, _ in cells[g] if v != "theory" and v > 0)
                cell["interior"] = (len(nums) < 2 or pv == "theory"
                                    or nums[0] < pv < nums[-1])
                cell["grid_extensions"] = extensions[g]
                entry["selected"][label] = cell
                cum = np.cumsum(r["regret"], axis=1)
                for k in checkpoints:
                    rows.append({"mdp": mname, "learner": label, "bonus_point": pv,
                                 "lam": plam, "seeds": "report", "episode": int(k),
                                 "cum_regret_mean": float(cum[:, k - 1].mean()),
                                 "cum_regret_std": float(cum[:, k - 1].std())})
            else:
                entry["reference"].setdefault(label, {})[name] = cell
        sf, ucb = entry["selected"]["sf-lsvi"], entry["selected"]["lsvi-ucb"]
        entry["max_regret_gap_sf_vs_lsvi_ucb"] = float(np.max(np.abs(
            np.subtract(sf["final_regret_per_seed"], ucb["final_regret_per_seed"]))))
        if "theory" in entry["reference"].get("sf-lsvi", {}):
            a = entry["reference"]["sf-lsvi"]["theory"]
            b = entry["reference"]["lsvi-ucb"]["theory"]
            entry["theory_point"] = {
                "regret_gap_sf_vs_lsvi_ucb": abs(a["final_regret_mean"] - b["final_regret_mean"]),
                "capped_fraction": a["capped_fraction"],
                "random_regret": entry["selected"]["random"]["final_regret_mean"],
                "note": "Q = min(f + bonus, H) is H at every pair in capped_fraction of the "
                        "decisions: ties broken uniformly, i.e. uniform random play"}
        acts = res[f"steer__{mname}"]["actions"]
        same = [bool(np.array_equal(a, acts[0])) for a in acts[1:]]
        entry["steering"] = {"K": int(acts.shape[1]), "seed": report[0],
                             "runs": len(same), "identical_to_lsvi_ucb": int(sum(same)),
                             "n_moments": list(p["steer_n"]),
                             "variants": ["normalized", "raw"], "options": list(STEER_VARIANTS),
                             "bonus_point": selected[(mname, "sf-lsvi")][0],
                             "lam": selected[(mname, "sf-lsvi")][1]}
        results["mdps"][mname] = entry
    results["steering_total"] = {
        "runs": sum(e["steering"]["runs"] for e in results["mdps"].values()),
        "identical": sum(e["steering"]["identical_to_lsvi_ucb"]
                         for e in results["mdps"].values())}
    write_csv(out / "metrics.csv", rows)
    results["table_md"] = _table(results)
    write_text(out / "table.md", results["table_md"])
    _figures(results, res, report_cells, cells, p["mdps"], K, out)
    write_json(out / "results.json", results)
    return results


def _fmt_point(cell) -> str:
    v = cell["bonus_point"]
    text = f"theory ({cell['bonus']:.3g})" if v == "theory" else f"{cell['bonus']:.3g}"
    return f"{text}, λ={cell['lam']:g}" if cell.get("linear") else text


def _reg(cell) -> str:
    return f"{cell['final_regret_mean']:.1f} ± {cell['final_regret_std']:.1f}"


def _table(results: dict) -> str:
    K = results["K"]
    lines = [f"# SF-LSVI regret study (K = {K}; tuning seeds {results['tune_seeds']}, report "
             f"seeds {results['report_seeds']})", "",
             "Selected = the grid point with the least mean Reg(K) on the tuning seeds; every "
             "Reg(K) below is measured on the report seeds, SF-LSVI with N = 4 normalized "
             "moments. 'interior': the selected point has grid points on both sides (edges "
             "extended by half decades until it has).", ""]
    for mname, entry in results["mdps"].items():
        lines += [f"## {mname}  (V*_1 = {entry['v_star']:.3f})", "",
                  "| learner | selected bonus | interior | Reg(K) mean ± sd | log-log slope | "
                  "regret/episode, last 10% |", "|---|---|---|---|---|---|"]
        for label, cell in entry["selected"].items():
            interior = ("-" if label in ("random", "lsvi-egreedy")
                        else "yes" if cell["interior"] else "**no**")
            lines.append(f"| {LABELS[label]} | {_fmt_point(cell)} | {interior} | {_reg(cell)} | "
                         f"{cell['loglog_slope']:.2f} | "
                         f"{cell['last10pct_regret_per_episode']:.3f} |")
        lines += ["", "Reference points (report seeds):", "",
                  "| learner | point | Reg(K) mean ± sd | slope |", "|---|---|---|---|"]
        names = {"theory": "theory scale", "published": "published constants (scale 1)",
                 "greedy": "scale 0: greedy, Q = H at untried pairs"}
        for label, refs in entry["reference"].items():
            for name, cell in refs.items():
                extra = ""
                if name == "theory" and "capped_fraction" in cell:
                    extra = (f"; Q ≡ H in {100 * cell['capped_fraction']:.0f}% of decisions "
                             f"(uniform random play)")
                lines.append(f"| {LABELS[label]} | {names[name]} ({_fmt_point(cell)}{extra}) | "
                             f"{_reg(cell)} | {cell['loglog_slope']:.2f} |")
        st = entry["steering"]
        lines += ["", f"LSVI-UCB runs at SF-LSVI's selected point (same actions at every "
                      f"bonus, so the same tuning): max per-seed |ΔReg(K)| = "
                      f"{entry['max_regret_gap_sf_vs_lsvi_ucb']:.2g}; identical actions in "
                      f"{st['identical_to_lsvi_ucb']} of {st['runs']} runs (N ∈ "
                      f"{st['n_moments']}, normalized or raw, default / no projection / no "
                      f"cross-term bonus; K = {st['K']}, seed {st['seed']}).", ""]
        sel = entry["selected"]
        lines += [f"Greedy moment vectors that needed projecting at the selected point (report "
                  f"runs, N = 4): per-step {sel['sf-lsvi']['projected_fraction']:.3f}, pooled "
                  f"{sel['sf-lsvi-pooled']['projected_fraction']:.3f}.", "",
                  "Tuning sweep (tuning seeds; SF-LSVI run with N = 1, which takes the same "
                  "actions; Q ≡ H = share of decisions with every action's Q at the cap H):", "",
                  "| learner | bonus | Reg(K) | slope | Q ≡ H |", "|---|---|---|---|---|"]
        for label in ("sf-lsvi", "sf-lsvi-pooled", "ucbvi-hoeffding", "ucbvi-bernstein"):
            for cell in entry["sweep"][label]:
                capped = (f"{cell['capped_fraction']:.2f}" if "capped_fraction" in cell
                          else "-")
                lines.append(f"| {LABELS[label]} | {_fmt_point(cell)} | "
                             f"{cell['final_regret_mean']:.1f} | {cell['loglog_slope']:.2f} | "
                             f"{capped} |")
        lines.append("")
    tot = results["steering_total"]
    lines.append(f"Steering check, all MDPs: SF-LSVI took LSVI-UCB's actions in "
                 f"{tot['identical']} of {tot['runs']} runs.")
    return "\n".join(lines) + "\n"


def _figures(results, res, report_cells, cells, mdps, K, out: Path) -> None:
    """regret_curves.png and bonus_sweep.png.

    Regret curves: mean over the report seeds with a bootstrap interval of that mean. Regret
    is >= 0 and the axes are log-log, so mean +- sd vanished below the axis for the
    high-variance methods, the very ones whose spread matters. Both titles carry the preset
    and how many seeds of which split (report vs tuning) each figure shows."""
    plt = pyplot()
    names = list(mdps)
    preset, n_rep = results["preset"], len(results["report_seeds"])
    n_tune = len(results["tune_seeds"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.5), squeeze=False,
                             layout="constrained")
    k = np.arange(1, K + 1)
    for ax, mname in zip(axes[0], names, strict=True):
        for label, cell in results["mdps"][mname]["selected"].items():
            key = report_cells[(mname, label, "selected")][3]
            cum = np.cumsum(res[key]["regret"], axis=1)
            ls = "--" if label in ("lsvi-ucb", "sf-lsvi-pooled") else "-"
            mean_band(ax, k, cum, label=f"{LABELS[label]} ({_fmt_point(cell)})", ls=ls)
        ax.set_xscale("log")
        ax.set_yscale("log")
        kilo_ticks(ax, "x")
        ax.set_xlabel("episode k")
        ax.set_ylabel("cumulative regret")
        ax.set_title(mname)
        if n_rep > 1:
            band_legend_entry(ax)
        ax.legend(fontsize=6)
    fig.suptitle(f"Exact cumulative regret, preset {preset}: mean over "
                 f"{n_seeds(n_rep, 'report seed')}, bonus selected on "
                 f"{n_seeds(n_tune, 'tuning seed')}", fontsize=10)
    save_figure(fig, out / "regret_curves.png")
    plt.close(fig)

    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.2), squeeze=False,
                             layout="constrained")
    for ax, mname in zip(axes[0], names, strict=True):
        for label in ("sf-lsvi", "sf-lsvi-pooled", "ucbvi-hoeffding", "ucbvi-bernstein"):
            sweep = results["mdps"][mname]["sweep"][label]
            for lam in sorted({c["lam"] for c in sweep}, reverse=True):
                pts = sorted((c["bonus"], c["final_regret_mean"]) for c in sweep
                             if c["lam"] == lam and c["bonus"] > 0)
                text = LABELS[label] + (f", λ={lam:g}" if label in LINEAR else "")
                ax.plot(*zip(*pts, strict=True), "o-", label=text, ms=3)
        ax.axhline(results["mdps"][mname]["selected"]["random"]["final_regret_mean"], color="k",
                   ls=":", label="random")
        ax.set_xscale("log")
        ax.set_xlabel("bonus scale (rightmost SF-LSVI λ=1 point: theory)")
        ax.set_ylabel(f"Reg(K={K}), tuning seeds")
        ax.set_title(mname)
        ax.legend(fontsize=6)
    fig.suptitle(f"Bonus sweep, preset {preset}: Reg(K) mean over "
                 f"{n_seeds(n_tune, 'tuning seed')}", fontsize=10)
    save_figure(fig, out / "bonus_sweep.png")
    plt.close(fig)
