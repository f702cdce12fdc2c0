"""``reproduce sac-control``: SAC on MetaWorld's task reward, the positive control below every
PEBBLE comparison (issue: "if SAC does not learn where published SAC does, that is a defect
to find before any PEBBLE comparison is reported").

PEBBLE's learner is SAC; B-Pref (Lee et al. 2021, the benchmark whose settings
``preference.pebble`` follows) plots SAC trained on the task's own dense reward as the upper
bound of every preference-based run. Its script ``scripts/button_press/run_sac.sh`` fixes the
protocol: ``train_SAC.py env=metaworld_button-press-v2``, 1M environment steps, actor and
critic lr 3e-4, batch 512, 256 x 3 networks for actor and double-Q critic, 10 seeds.
Those are :class:`~distalign.preference.pebble.PebbleConfig`'s defaults, and
``reward="true"`` runs them without teacher, reward model or unsupervised phase. The
criterion is the issue's: SAC reaches a success rate of at least 0.9, held over its last
:data:`LAST_EVALS` evaluations (the seed mean), on button-press and drawer-open (MetaWorld v3
here, v2 in B-Pref; 250-step episodes as in chapter 5). The table also gives the first
evaluation at which the seed mean reached 0.9, to set beside B-Pref's curves.

``--preset pebble`` (and ``pebble-paper``) is the control one level up: PEBBLE with the
oracle teacher under B-Pref's own script ``scripts/button_press/20000/oracle/run_PEBBLE.sh``
(``train_PEBBLE.py``, 1M steps, 9k unsupervised steps, a feedback session every 5k steps of
``reward_batch=100`` queries up to ``max_feedback=20000``, 10 reward epochs per session,
the SAC settings above), the teacher's labels from the sum of the task's true rewards over
each 50-step segment (B-Pref's oracle). Same criterion, on button-press. The batch size and
budget are taken as the script gives them, not rescaled to the run's length as
``ppl-online`` rescales them.

Each run is a resumable job (``ppl_online.train_job``, method ``sac``): it checkpoints every
``checkpoint_every`` steps into ``OUT/checkpoints/`` and keeps its evaluations beside the
checkpoint, so a run killed after hours resumes where it was. On this 2-core CPU one run
makes about 30-60 SAC updates per second, so 1M steps take most of a day per core: the
``paper`` preset is a background run picked up again across sessions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import band_legend_entry, kilo_ticks, mean_band, n_seeds, pyplot
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

REFERENCE = ("B-Pref (Lee et al. 2021), scripts/button_press/run_sac.sh: SAC on the task "
             "reward, 1M steps, lr 3e-4, batch 512, 256 x 3 networks; criterion: success "
             ">= 0.9 over the last 3 evaluations")
PEBBLE_REFERENCE = ("B-Pref (Lee et al. 2021), scripts/button_press/20000/oracle/"
                    "run_PEBBLE.sh: PEBBLE with the oracle teacher, 1M steps, max_feedback "
                    "20000, reward_batch 100, num_unsup_steps 9000, num_interact 5000, SAC as "
                    "in run_sac.sh; criterion: success >= 0.9 over the last 3 evaluations")
#: What each method's control runs, and the published settings it follows
METHODS = {"sac": ("SAC, task reward", REFERENCE),
           "pebble-bpref": ("PEBBLE, oracle teacher", PEBBLE_REFERENCE)}
BUDGET = 1_000_000
THRESHOLD = 0.9
LAST_EVALS = 3

PRESETS = {
    "smoke": {"tasks": ["button-press"], "seeds": 1, "total_steps": 1000, "eval_every": 500,
              "eval_episodes": 1, "checkpoint_every": 500,
              "pebble": {"hidden": 32, "depth": 2, "batch": 32, "num_seed_steps": 250}},
    # a few hours on one core: both tasks, one seed, the first tenth of the budget (a run's
    # checkpoint carries on into ``paper``, whose settings it shares but for the length)
    "quick": {"tasks": ["button-press", "drawer-open"], "seeds": 1, "total_steps": 100_000,
              "eval_every": 20_000, "eval_episodes": 10, "checkpoint_every": 10_000,
              "pebble": {}},
    "paper": {"tasks": ["button-press", "drawer-open"], "seeds": 3, "total_steps": BUDGET,
              "eval_every": 20_000, "eval_episodes": 10, "checkpoint_every": 10_000,
              "pebble": {}},
    # PEBBLE with the oracle teacher, B-Pref's run_PEBBLE.sh (20000 feedback) settings
    "pebble-smoke": {"method": "pebble-bpref", "tasks": ["button-press"], "seeds": 1,
                     "total_steps": 1500, "eval_every": 750, "eval_episodes": 1,
                     "checkpoint_every": 750,
                     "pebble": {"hidden": 32, "depth": 2, "batch": 32, "num_seed_steps": 250,
                                "num_unsup_steps": 250, "num_interact": 500,
                                "reward_batch": 4, "max_feedback": 8, "reward_hidden": 16,
                                "reward_depth": 1, "query_episodes": 4, "large_batch": 2}},
    "pebble": {"method": "pebble-bpref", "tasks": ["button-press"], "seeds": 1,
               "total_steps": 100_000, "eval_every": 20_000, "eval_episodes": 10,
               "checkpoint_every": 10_000,
               "pebble": {"max_feedback": 20_000, "reward_batch": 100}},
    "pebble-paper": {"method": "pebble-bpref", "tasks": ["button-press"], "seeds": 3,
                     "total_steps": BUDGET, "eval_every": 20_000, "eval_episodes": 10,
                     "checkpoint_every": 10_000,
                     "pebble": {"max_feedback": 20_000, "reward_batch": 100}},
}


def passes(mean_curve) -> bool:
    """The control's criterion: the seed-mean success at least :data:`THRESHOLD` at each of
    the last :data:`LAST_EVALS` evaluations (one lucky evaluation does not pass)."""
    c = np.asarray(mean_curve, dtype=np.float64)
    return (c.size >= LAST_EVALS and bool(np.isfinite(c[-LAST_EVALS:]).all())
            and bool((c[-LAST_EVALS:] >= THRESHOLD).all()))


def first_reached(steps, mean_curve) -> int | None:
    """The first evaluation step at which the seed-mean success reached :data:`THRESHOLD`."""
    hit = [s for s, v in zip(steps, mean_curve, strict=True) if v >= THRESHOLD]
    return int(hit[0]) if hit else None


def run_sac_control(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                    overrides: dict | None = None) -> dict:
    """Train SAC on each task's reward (or, under the ``pebble`` presets, PEBBLE with the
    oracle teacher), ``seeds`` runs each; write results.json, table.md, metrics.csv and
    sac_curves.png."""
    from distalign.envs.metaworld import resolve_task
    from distalign.experiments.ppl_online import _configs, train_job

    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    method = p.get("method", "sac")
    require(method in METHODS, f"unknown control method {method!r}; choose from "
                               f"{', '.join(METHODS)}")
    reference = METHODS[method][1]
    write_config(out, {"study": "sac-control", "preset": preset, **p, "reference": reference})
    pebble = {**p["pebble"], "checkpoint_every": p["checkpoint_every"]}
    run_p = {"total_steps": p["total_steps"], "eval_every": p["eval_every"],
             "eval_episodes": p["eval_episodes"], "scorer": "reward", "pebble": pebble}
    jobs, cells = [], []
    for task in p["tasks"]:
        task = resolve_task(task)
        for seed in range(int(p["seeds"])):
            kw = dict(task=task, method=method, seed=seed, budget=0, lookahead=None, p=run_p)
            kw["resolved"] = dataclasses.asdict(_configs(task, method, run_p, 0, None))
            # the checkpoint is named by everything but the run's length, which a resumed
            # PEBBLE run may change: a quick run's checkpoint carries on into a longer one
            same = json.loads(json.dumps(kw))
            del same["p"]["total_steps"], same["resolved"]["total_steps"]
            digest = hashlib.sha256(json.dumps(same, sort_keys=True).encode()).hexdigest()[:10]
            key = f"{task}__{method}__s{seed}"
            kw["checkpoint"] = str(out / "checkpoints" / f"{key}_{digest}.pt")
            jobs.append(Job(key, train_job, kw, files=("checkpoint",)))
            cells.append((task, seed, key))
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "sac-control")
    results: dict = {"study": "sac-control", "preset": preset, "method": method,
                     "reference": reference, "threshold": THRESHOLD, "budget": BUDGET,
                     "tasks": {}}
    rows = []
    for task in dict.fromkeys(t for t, _, _ in cells):
        runs = [res[k] for t, _, k in cells if t == task]
        succ = np.stack([r["success"] for r in runs])
        steps = runs[0]["steps"].tolist()
        final = float(succ[:, -1].mean())
        results["tasks"][task] = {
            "steps": steps, "per_seed_curves": succ.tolist(), "mean_curve": succ.mean(0).tolist(),
            "final_mean": final, "final_std": float(succ[:, -1].std()),
            "best_of_mean": float(succ.mean(0).max()), "env_steps": int(p["total_steps"]),
            "passes": passes(succ.mean(0)), "first_reached": first_reached(steps, succ.mean(0)),
            "env_steps_per_second": float(np.mean([float(r["env_steps"]) / float(r["seconds"])
                                                 for r in runs]))}
        rows += [{"task": task, "env_step": s, "success_mean": m}
                 for s, m in zip(steps, succ.mean(0).tolist(), strict=True)]
    results["table_md"] = _table(results, p)
    write_csv(out / "metrics.csv", rows)
    write_text(out / "table.md", results["table_md"])
    _curves(results, out, int(p["seeds"]))
    write_json(out / "results.json", results)
    return results


def _table(res: dict, p: dict) -> str:
    lines = [f"# {METHODS[res['method']][0]} on MetaWorld ({n_seeds(int(p['seeds']))}, "
             f"{p['total_steps']:,} env steps; preset {res['preset']})", "",
             f"reference: {res['reference']}", "",
             f"| task | env steps | final success (mean ± std over seeds) | best evaluation "
             f"| first at >= {THRESHOLD:g} | passes |", "|---|---|---|---|---|---|"]
    for task, c in res["tasks"].items():
        first = "-" if c["first_reached"] is None else f"{c['first_reached']:,}"
        lines.append(f"| {task} | {c['env_steps']:,} | {c['final_mean']:.2f} ± "
                     f"{c['final_std']:.2f} | {c['best_of_mean']:.2f} | {first} | "
                     f"{'yes' if c['passes'] else 'no'} |")
    return "\n".join(lines) + "\n"


def _curves(res: dict, out: Path, seeds: int) -> None:
    plt = pyplot()
    tasks = list(res["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3), squeeze=False,
                             layout="constrained")
    for ax, task in zip(axes[0], tasks, strict=True):
        c = res["tasks"][task]
        mean_band(ax, c["steps"], c["per_seed_curves"], label=METHODS[res["method"]][0])
        ax.axhline(THRESHOLD, color="0.5", ls=":", lw=1, label=f"criterion {THRESHOLD:g}")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("environment steps")
        kilo_ticks(ax, "x")
        if seeds > 1:
            band_legend_entry(ax)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("success rate")
    fig.suptitle(f"{METHODS[res['method']][0]}: positive control; preset {res['preset']}, "
                 f"{n_seeds(seeds)}",
                 fontsize=10)
    save_figure(fig, out / "sac_curves.png")
    plt.close(fig)
