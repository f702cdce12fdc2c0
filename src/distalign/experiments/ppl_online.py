"""``reproduce ppl-online``: online PPL against PEBBLE on MetaWorld (§5.3.4, Fig. 5.6, App. C.7).

Both methods learn from scratch on the same five tasks, with the same scripted teacher
(:mod:`distalign.preference.teacher`, oracle by default, on the oracle optimal-advantage
scores of ``envs.metaworld.record_episode``) and the same feedback budget per run:

* **online PPL** (``preference.online``, Table C.2): Gaussian actor, 1,000-step rollout phases,
  queries of the recent policy against one of the last 25, the PPL loss over all queries;
* **PEBBLE** (``preference.pebble``, B-Pref's MetaWorld settings): SAC with k-NN state-entropy
  pre-training, a reward ensemble trained on the queries (disagreement sampling), the replay
  relabelled after each reward update.

Feedback budgets. App. C.4.5 keeps PEBBLE's per-task totals for 1M steps. PEBBLE (Lee et al.
2021, Fig. 5) published 20,000 for button-press, 10,000 for sweep-into and 4,000 for
door-open, as we read it (it could not be re-checked offline). It has no plate-slide run, and
we could not confirm a drawer-open one: both are set to 4,000, our choice. A run of S steps
gets budget x S / 1M, so the *rate* of feedback matches the paper at every preset. Online PPL
spends it evenly over its phases. PEBBLE spends it evenly over its feedback sessions (every
5,000 steps after pre-training), so each session asks budget / sessions queries.

Reported: success-rate curves (success at any step of an evaluation episode, deterministic
actions) against environment steps, mean and spread over seeds (Fig. 5.6 / C.11); final and
best-evaluation success; parameter counts (the text: PPL at 8.8 % of PEBBLE); the ablations
over the number of queries (Fig. C.12, PPL) and the look-ahead L (Fig. C.13, L in {5, 10,
20}). Each run is a resumable job, and long runs checkpoint into ``OUT/checkpoints/``.

Presets: ``smoke`` (seconds, one task, tiny networks, reward scorer; tests), ``quick``
(button-press and drawer-open, 2 seeds, 30k steps, ablations on button-press; PEBBLE
costs about 20 min per 30k-step run on one core here, so the five tasks would take about
2.5 h on 2 cores), ``paper``
(five tasks, 5 seeds, 1M steps, both ablations on every task; needs a GPU or days of CPU).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np

from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import band_legend_entry, kilo_ticks, mean_band, n_seeds, pyplot
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

TASKS = ("button-press", "door-open", "drawer-open", "plate-slide", "sweep-into")
BUDGETS = {"button-press": 20_000, "sweep-into": 10_000, "door-open": 4_000,
           "drawer-open": 4_000, "plate-slide": 4_000}
"""Preference queries per 1M environment steps (module docstring: three published, two ours)."""
BUDGET_SOURCE = {"button-press": "PEBBLE", "sweep-into": "PEBBLE", "door-open": "PEBBLE",
                 "drawer-open": "chosen", "plate-slide": "chosen"}
METHODS = ("ppl", "pebble")
LABELS = {"ppl": "PPL (online)", "pebble": "PEBBLE"}

PRESETS = {
    "smoke": {"tasks": ["button-press"], "seeds": 1, "total_steps": 1500, "eval_every": 750,
              "eval_episodes": 1, "scorer": "reward", "budget_scale": 1.0,
              "ppl": {"hidden": [32, 32], "segment": 16, "lookahead": 4, "rollout_steps": 250,
                      "epochs": 2, "batch": 16},
              "pebble": {"hidden": 32, "depth": 2, "batch": 32, "num_seed_steps": 250,
                         "num_unsup_steps": 250, "num_interact": 250, "segment": 16,
                         "reward_hidden": 32, "reward_depth": 2, "reset_update": 10},
              "ablation_tasks": ["button-press"], "query_factors": [0.5, 2.0],
              "lookaheads": [2], "smoke_budget": 400},
    "quick": {"tasks": ["button-press", "drawer-open"], "seeds": 2, "total_steps": 30_000,
              "eval_every": 5_000, "eval_episodes": 10, "scorer": "advantage",
              "budget_scale": 1.0, "ppl": {}, "pebble": {},
              "ablation_tasks": ["button-press"], "query_factors": [0.5, 2.0],
              "lookaheads": [5, 20]},
    "paper": {"tasks": list(TASKS), "seeds": 5, "total_steps": 1_000_000, "eval_every": 10_000,
              "eval_episodes": 25, "scorer": "advantage", "budget_scale": 1.0, "ppl": {},
              "pebble": {}, "ablation_tasks": list(TASKS), "query_factors": [0.5, 2.0],
              "lookaheads": [5, 20]},
}


def run_budget(task: str, total_steps: int, p: dict, factor: float = 1.0) -> int:
    """Queries for one run: the task's budget per 1M steps scaled to the run's length."""
    if "smoke_budget" in p:
        return max(1, int(round(p["smoke_budget"] * factor)))
    return max(1, int(round(BUDGETS[task] * total_steps / 1_000_000 * factor
                            * p["budget_scale"])))


def _configs(task: str, method: str, p: dict, budget: int, lookahead: int | None):
    from distalign.preference.online import OnlinePPLConfig

    if method == "ppl":
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in p["ppl"].items()}
        cfg = OnlinePPLConfig(total_steps=p["total_steps"], eval_every=p["eval_every"],
                              scorer=p["scorer"], max_feedback=budget, **kw)
        phases = cfg.total_steps // cfg.rollout_steps
        cfg = cfg.replace(queries=max(1, math.ceil(budget / phases)))
        if lookahead is not None:
            cfg = cfg.replace(lookahead=lookahead)
        return cfg
    from distalign.preference.pebble import PebbleConfig

    if method == "sac":  # SAC on the task reward (``reproduce sac-control``): no teacher
        return PebbleConfig(total_steps=p["total_steps"], eval_every=p["eval_every"],
                            reward="true", **p["pebble"])
    if method == "pebble-bpref":  # B-Pref's script as given (``sac-control --preset pebble``)
        return PebbleConfig(total_steps=p["total_steps"], eval_every=p["eval_every"],
                            scorer=p["scorer"], **p["pebble"])
    cfg = PebbleConfig(total_steps=p["total_steps"], eval_every=p["eval_every"],
                       scorer=p["scorer"], max_feedback=budget, **p["pebble"])
    first = cfg.num_seed_steps + cfg.num_unsup_steps
    # sessions run before the episode that starts at their step: none at total_steps
    sessions = max(1, (cfg.total_steps - first - 1) // cfg.num_interact + 1)
    return cfg.replace(reward_batch=max(1, math.ceil(budget / sessions)))


def train_job(task: str, method: str, seed: int, budget: int, lookahead: int | None, p: dict,
              checkpoint: str, resolved: dict | None = None) -> dict[str, np.ndarray]:
    """One run. ``resolved`` is the full learner config, recorded so that a run's identity
    (its part's digest) changes when a library default does, not only when the preset does."""
    import torch

    from distalign.experiments.ppl_metaworld import evaluate_success
    from distalign.preference.teacher import TeacherConfig

    torch.set_num_threads(1)
    teacher = TeacherConfig(**p.get("teacher", {}))
    cfg = _configs(task, method, p, budget, lookahead)
    # evaluations are persisted as they happen: a run resumed from its checkpoint re-evaluates
    # from there on, and the earlier ones come from this file
    steps, success = read_evals(Path(checkpoint)) if Path(checkpoint).exists() else ([], [])

    def on_eval(step, policy):
        while steps and steps[-1] >= step:
            steps.pop()
            success.pop()
        steps.append(step)
        success.append(evaluate_success(task, policy, p["eval_episodes"], 20_000 + seed))
        write_evals(Path(checkpoint), steps, success)

    if method == "ppl":
        from distalign.preference.online import train_online_ppl

        out = train_online_ppl(task, cfg, teacher, seed, on_eval=on_eval,
                               checkpoint=Path(checkpoint))
        params = {"actor": out["n_parameters"]}
    else:
        from distalign.preference.pebble import train_pebble

        out = train_pebble(task, cfg, teacher, seed, on_eval=on_eval,
                           checkpoint=Path(checkpoint))
        params = {k: int(v) for k, v in out["n_parameters_parts"].items()}
    return {"steps": np.array(steps), "success": np.array(success),
            "feedback": np.asarray(out["feedback"]),
            "heldout_accuracy": np.asarray(out.get("heldout_accuracy", out.get("label_accuracy",
                                                                              []))),
            "n_parameters": np.array(out["n_parameters"]),
            "param_names": np.array(list(params)), "param_counts": np.array(list(params.values())),
            "seconds": np.array(out["seconds"]), "env_steps": np.array(out["env_steps"])}


def evals_path(checkpoint: Path) -> Path:
    """The study's evaluations of a run, kept beside its checkpoint (``CKPT.evals.json``):
    the study scores with its own scorer in the learner's ``on_eval`` callback, so the
    learner's checkpoint does not hold them."""
    return checkpoint.with_name(checkpoint.name + ".evals.json")


def read_evals(checkpoint: Path) -> tuple[list, list]:
    """``(steps, success)`` of :func:`evals_path`; empty lists when there is none yet."""
    from distalign.io import read_json

    path = evals_path(checkpoint)
    if not path.exists():
        return [], []
    d = read_json(path)
    steps, success = d.get("steps"), d.get("success")
    # the evaluations before the checkpoint cannot be recomputed from it: refuse, don't guess
    require(isinstance(steps, list) and isinstance(success, list)
            and len(steps) == len(success)
            and all(isinstance(s, int) and not isinstance(s, bool) for s in steps)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in success),
            f"{path} is corrupt (it must hold equal-length lists 'steps' and 'success'); "
            f"delete it and {checkpoint} to rerun that run from the start")
    return steps, success


def write_evals(checkpoint: Path, steps, success) -> None:
    write_json(evals_path(checkpoint), {"steps": list(map(int, steps)),
                                         "success": list(map(float, success))})


def run_ppl_online(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                   overrides: dict | None = None) -> dict:
    from distalign.envs.metaworld import resolve_task

    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    for t in p["tasks"] + p["ablation_tasks"]:
        resolve_task(t)
        require(t.removesuffix("-v3") in BUDGETS, f"no feedback budget for task {t!r}")
    out = Path(out)
    write_config(out, {"study": "ppl-online", "preset": preset, **p})
    seeds = list(range(int(p["seeds"])))
    jobs, cells = [], []

    def add(group: str, task: str, method: str, factor: float, lookahead: int | None) -> None:
        budget = run_budget(task, p["total_steps"], p, factor)
        for seed in seeds:
            kw = dict(task=task, method=method, seed=seed, budget=budget, lookahead=lookahead,
                      p={k: v for k, v in p.items() if k not in ("tasks", "seeds",
                                                                  "ablation_tasks")})
            kw["resolved"] = dataclasses.asdict(_configs(task, method, kw["p"], budget,
                                                         lookahead))
            digest = hashlib.sha256(json.dumps(kw, sort_keys=True).encode()).hexdigest()[:10]
            key = f"{task}__{method}__q{factor:g}__L{lookahead}__s{seed}"
            kw["checkpoint"] = str(out / "checkpoints" / f"{key}_{digest}.pt")
            jobs.append(Job(key, train_job, kw, files=("checkpoint",)))
            cells.append((group, task, method, factor, lookahead, key))

    for task in p["tasks"]:
        for method in METHODS:
            add("main", task, method, 1.0, None)
    for task in p["ablation_tasks"]:
        for f in p["query_factors"]:
            add("queries", task, "ppl", float(f), None)
        for lk in p["lookaheads"]:
            add("lookahead", task, "ppl", 1.0, int(lk))
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "ppl-online")
    results = _summarise(p, cells, res, seeds, preset)
    write_csv(out / "metrics.csv", results.pop("_rows"))
    write_text(out / "table.md", results["table_md"])
    _curves(results, p, out)
    write_json(out / "results.json", results)
    return results


def _summarise(p: dict, cells: list, res: dict, seeds: list, preset: str) -> dict:
    from distalign.preference.online import OnlinePPLConfig

    grouped: dict = {}
    for group, task, method, factor, lookahead, key in cells:
        grouped.setdefault((group, task, method, factor, lookahead), []).append(res[key])
    out: dict = {"preset": preset, "seeds": seeds, "cells": {}, "parameters": {}}
    rows = []
    for (group, task, method, factor, lookahead), runs in grouped.items():
        succ = np.stack([r["success"] for r in runs])
        mean = succ.mean(0)
        name = f"{group}/{task}/{method}/q{factor:g}/L{lookahead}"
        out["cells"][name] = {
            "steps": runs[0]["steps"].tolist(), "mean_curve": mean.tolist(),
            "std_curve": succ.std(0).tolist(), "per_seed_curves": succ.tolist(),
            "best_of_mean": float(mean.max()),
            "final_mean": float(succ[:, -1].mean()), "final_std": float(succ[:, -1].std()),
            "feedback": int(runs[0]["feedback"][-1]) if runs[0]["feedback"].size else 0,
            "heldout_accuracy_last": _nanmean([_nanmean(r["heldout_accuracy"][-5:])
                                               for r in runs]),
            "seconds_mean": float(np.mean([float(r["seconds"]) for r in runs])),
            "env_steps_per_second": float(np.mean([float(r["env_steps"]) / float(r["seconds"])
                                                   for r in runs])),
        }
        if group == "main":
            out["parameters"][f"{task}/{method}"] = {
                str(n): int(c) for n, c in zip(runs[0]["param_names"], runs[0]["param_counts"],
                                               strict=True)} | {
                "total": int(runs[0]["n_parameters"])}
        for s, m, sd in zip(runs[0]["steps"].tolist(), mean.tolist(), succ.std(0).tolist(),
                            strict=True):
            rows.append({"group": group, "task": task, "method": method,
                         "query_factor": factor, "lookahead": lookahead, "env_step": s,
                         "success_mean": m, "success_std": sd})
    # The dissertation's 8.8 % is 76k / 859k: PEBBLE's actor, critic and reward ensemble,
    # without the target critic (a copy, not trained by gradient), whose count Table C.3 also
    # gives for P-IQL. We report both.
    fr, fr_trained = [], []
    for t in p["tasks"]:
        a, b = out["parameters"][f"{t}/ppl"], out["parameters"][f"{t}/pebble"]
        fr.append(a["total"] / b["total"])
        fr_trained.append(a["total"] / (b["total"] - b.get("critic_target", 0)))
    out["ppl_parameter_fraction"] = float(np.mean(fr)) if fr else float("nan")
    out["ppl_parameter_fraction_without_target"] = (float(np.mean(fr_trained)) if fr_trained
                                                    else float("nan"))
    out["default_lookahead"] = p["ppl"].get("lookahead", OnlinePPLConfig().lookahead)
    out["table_md"] = _table(out, p)
    out["_rows"] = rows
    return out


def _nanmean(x) -> float:
    """Mean of the finite entries; NaN (without a warning) when there are none."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _fmt(c: dict) -> str:
    return f"{c['best_of_mean']:.2f} / {c['final_mean']:.2f} ± {c['final_std']:.2f}"


def _table(res: dict, p: dict) -> str:
    n = len(res["seeds"])
    lines = [f"# Online PPL vs PEBBLE on MetaWorld ({n} seeds, {p['total_steps']} env steps)", "",
             "success rate: best evaluation of the seed mean / final ± std over seeds; "
             "feedback = queries asked", "",
             "| task | budget | " + " | ".join(LABELS[m] for m in METHODS)
             + " | PPL held-out query accuracy |", "|---|---|" + "---|" * (len(METHODS) + 1)]
    for t in p["tasks"]:
        cs = [res["cells"][f"main/{t}/{m}/q1/LNone"] for m in METHODS]
        lines.append(f"| {t} | {cs[0]['feedback']} ({BUDGET_SOURCE[t]}) | "
                     + " | ".join(_fmt(c) for c in cs)
                     + f" | {cs[0]['heldout_accuracy_last']:.2f} |")
    lines += ["", "## Parameters", "", "| task | PPL | PEBBLE | PPL / PEBBLE |",
              "|---|---|---|---|"]
    for t in p["tasks"]:
        a, b = res["parameters"][f"{t}/ppl"], res["parameters"][f"{t}/pebble"]
        parts = ", ".join(f"{k} {v:,}" for k, v in b.items() if k != "total")
        lines.append(f"| {t} | {a['total']:,} | {b['total']:,} ({parts}) | "
                     f"{a['total'] / b['total']:.1%} |")
    lines += ["", "The dissertation reports PPL at 8.8 % of PEBBLE; measured "
              f"{res['ppl_parameter_fraction']:.1%} of everything PEBBLE keeps, "
              f"{res['ppl_parameter_fraction_without_target']:.1%} without its target critic.",
              "", "## Ablations (online PPL)", "",
              "| task | setting | success (best / final ± std) | feedback |", "|---|---|---|---|"]
    for t in p["ablation_tasks"]:
        for name, c in res["cells"].items():
            group, task, _m, q, lk = name.split("/")
            if task != t or group == "main" and _m != "ppl":
                continue
            setting = {"main": f"queries x1, L = {res['default_lookahead']}",
                       "queries": f"queries x{q[1:]}", "lookahead": f"L = {lk[1:]}"}[group]
            lines.append(f"| {t} | {setting} | {_fmt(c)} | {c['feedback']} |")
    return "\n".join(lines) + "\n"


def _curves(res: dict, p: dict, out: Path) -> None:
    """online_curves.png (Fig. 5.6 / C.11) and ablations.png (Figs. C.12 / C.13).

    A success rate lives in [0, 1]; mean +- std over 2-5 seeds ran outside it, so the band
    is a bootstrap interval of the mean over seeds, which stays inside the seeds' range.
    Environment steps are labelled 10k / 20k, and the titles say preset and seeds."""
    plt = pyplot()
    n = len(res["seeds"])
    title = f"preset {res['preset']}, {n_seeds(n)}"

    def panel(ax, c, label, ls="-"):
        mean_band(ax, c["steps"], c["per_seed_curves"], label=label, ls=ls)

    def finish(ax):
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("environment steps")
        kilo_ticks(ax, "x")
        if n > 1:
            band_legend_entry(ax)
        ax.legend(fontsize=6)

    tasks = p["tasks"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3), squeeze=False,
                             layout="constrained")
    for j, t in enumerate(tasks):
        for m in METHODS:
            c = res["cells"][f"main/{t}/{m}/q1/LNone"]
            panel(axes[0][j], c, f"{LABELS[m]} (#Pref {c['feedback']})")
        axes[0][j].set_title(t, fontsize=9)
        finish(axes[0][j])
    axes[0][0].set_ylabel("success rate")
    fig.suptitle(f"Online PPL vs PEBBLE (Fig. 5.6); {title}", fontsize=10)
    save_figure(fig, out / "online_curves.png")
    plt.close(fig)
    abl = p["ablation_tasks"]
    if not abl:
        return
    fig, axes = plt.subplots(2, len(abl), figsize=(4 * len(abl), 6), squeeze=False,
                             layout="constrained")
    for j, t in enumerate(abl):
        for name, c in res["cells"].items():
            group, task, m, q, lk = name.split("/")
            if task != t or m != "ppl":
                continue
            if group in ("main", "queries"):
                panel(axes[0][j], c, f"#Pref {c['feedback']}")
            if group in ("main", "lookahead"):
                L = res["default_lookahead"] if group == "main" else int(lk[1:])
                panel(axes[1][j], c, f"L = {L}")
        axes[0][j].set_title(f"{t}: queries (Fig. C.12)", fontsize=9)
        axes[1][j].set_title(f"{t}: look-ahead (Fig. C.13)", fontsize=9)
        for i in range(2):
            finish(axes[i][j])
    for i in range(2):
        axes[i][0].set_ylabel("success rate")
    fig.suptitle(f"Online PPL ablations; {title}", fontsize=10)
    save_figure(fig, out / "ablations.png")
    plt.close(fig)
