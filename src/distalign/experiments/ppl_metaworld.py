"""``reproduce ppl-metaworld``: Table 5.2's shape and Fig. 5.5 on generated MetaWorld data.

For each task and data kind, the study first generates a dataset with
``experiments.metaworld_data.generate`` into ``OUT/data/``, with exact Gaussian policy labels
and oracle optimal-advantage labels. It then trains each method with each seed as one
resumable job:
- the Gaussian learners of ``preference.gaussian`` (SFT, CPL(λ), PPL(λ, L), PPL-det), with
  BC pretraining, then an optimizer reset and an LR warm-up;
- ``preference.piql.PIQL`` (a reward model, then IQL).
The success rate (success at any step) is evaluated every ``eval_every`` gradient steps,
over ``eval_episodes`` fresh episodes with the policy's mean action.

Reported for each method, task and data kind:
- the dissertation's statistic: the maximum over evaluations of the seed-averaged success;
- the final success, with the seed spread;
- learning curves (PNG, with Fig. 5.5's PPL vs PPL-deterministic).

Presets:
- ``smoke``: one task, tiny datasets and networks; used by tests.
- ``quick``: button-press and drawer-open, both kinds, dense pairs (512 segments), 2 seeds,
  2k BC + 8k preference steps at batch 32, 25 evaluation episodes every 2k steps, on
  goal-biased behaviour data, learning rate 1e-3. Sparse pairs, the other four tasks and
  the paper's step counts are left out. The learning rate is not Table C.3's 1e-4: at batch
  32 and 10k steps, 1e-4 leaves BC unconverged (SFT at 8-24 % success on data with 49 %, a
  pilot), so every method would be compared half-trained; at 1e-3 BC reaches the data's
  level within the 2k BC steps. ``paper`` keeps 1e-4.
- ``paper``: Tables C.1/C.3 (all six tasks, 4 seeds, 200k BC + 300k steps, batch 96, dense
  2.5k and sparse 20k segments); that scale needs a GPU.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import band_legend_entry, kilo_ticks, mean_band, n_seeds, pyplot
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

METHODS = ("sft", "cpl", "ppl", "ppl-det", "p-iql")
LABELS = {"sft": "SFT", "p-iql": "P-IQL", "cpl": "CPL", "ppl": "PPL",
          "ppl-det": "PPL-deterministic"}

PRESETS = {
    "smoke": {"tasks": ["button-press"], "kinds": ["homogeneous", "heterogeneous"],
              "pairings": ["dense"], "seeds": 1, "segments": {"dense": 8, "sparse": 16},
              "segment_length": 16, "sigmas": {"p20": 0.1, "p50": 0.05},
              "hidden": [32, 32], "batch": 8, "bc_steps": 20, "steps": 40, "warmup": 5,
              "eval_every": 30, "eval_episodes": 1, "lookahead": 2, "lr": 1e-3,
              "calibrate_episodes": 4},
    "quick": {"tasks": ["button-press", "drawer-open"], "kinds": ["homogeneous",
                                                                    "heterogeneous"],
              "pairings": ["dense"], "seeds": 2, "segments": {"dense": 512, "sparse": 4096},
              "segment_length": 64, "sigmas": None, "hidden": [256, 256], "batch": 32,
              "bc_steps": 2000, "steps": 8000, "warmup": 500, "eval_every": 2000,
              "eval_episodes": 25, "lookahead": 4, "lr": 1e-3, "calibrate_episodes": 40},
    "paper": {"tasks": ["bin-picking", "button-press", "door-open", "drawer-open",
                        "plate-slide", "sweep-into"], "kinds": ["homogeneous", "heterogeneous"],
              "pairings": ["dense", "sparse"], "seeds": 4,
              "segments": {"dense": 2500, "sparse": 20000}, "segment_length": 64,
              "sigmas": None, "hidden": [256, 256], "batch": 96, "bc_steps": 200_000,
              "steps": 300_000, "warmup": 10_000, "eval_every": 5000, "eval_episodes": 25,
              "lookahead": 4, "lr": 1e-4, "calibrate_episodes": 100},
}


TRAINING_KEYS = ("hidden", "batch", "bc_steps", "steps", "warmup", "eval_every",
                 "eval_episodes", "lookahead", "lr")
# PPL's contrast and lam (``--contrast``, ``--lam``): part of a job's identity only when set,
# so the cells of a study run before they existed keep their parts
LOSS_DEFAULTS = {"contrast": "literal", "lam": 0.5}


def evaluate_success(task: str, policy, episodes: int, seed: int) -> float:
    """Fraction of fresh episodes with success at any step, acting with the mean action."""
    from distalign.envs.metaworld import EPISODE_LENGTH, make_env

    env = make_env(task, seed)
    wins = 0
    for _ in range(episodes):
        obs, _ = env.reset()
        success = False
        for _ in range(EPISODE_LENGTH):
            obs, _, _, _, info = env.step(policy.act(obs.astype(np.float32)))
            success |= info["success"]
        wins += success
    return wins / episodes


def train_job(task: str, data_dir: str, pairing: str, method: str, seed: int, p: dict
              ) -> dict[str, np.ndarray]:
    import torch

    from distalign.preference.data import DensePairs, Labeler, load_dataset
    from distalign.preference.gaussian import GaussianConfig, train_offline
    from distalign.preference.piql import PIQL, PIQLConfig

    torch.set_num_threads(1)
    from distalign.experiments.metaworld_data import LABEL_MODELS

    seg, pairs, meta = load_dataset(Path(data_dir) / "dataset.npz")
    # the dataset records its label model (absent: the advantage oracle, as before it could
    # be chosen); dense pairs are labelled on the fly by the same model
    scorer = LABEL_MODELS[str(meta.get("label_model", "advantage"))]
    source = pairs if pairing == "sparse" else DensePairs(seg, Labeler(scorer=scorer))
    curve_steps, curve = [], []

    def on_eval(step, policy):
        curve_steps.append(step)
        curve.append(evaluate_success(task, policy, p["eval_episodes"], 10_000 + seed))

    hidden = tuple(p["hidden"])
    if method == "p-iql":
        cfg = PIQLConfig(hidden=hidden, lr=p["lr"], batch=p["batch"],
                         reward_steps=p["bc_steps"], steps=p["steps"])
        PIQL(seg.obs.shape[-1], seg.actions.shape[-1], cfg).fit(
            seg, source, seed, on_eval=on_eval, eval_every=p["eval_every"])
    else:
        cfg = GaussianConfig(method=method, hidden=hidden, lr=p["lr"], batch=p["batch"],
                             bc_steps=p["bc_steps"], steps=p["steps"], warmup=p["warmup"],
                             lookahead=p["lookahead"], eval_every=p["eval_every"],
                             **{k: p.get(k, v) for k, v in LOSS_DEFAULTS.items()})
        train_offline(seg, source, cfg, seed, on_eval=on_eval)
    return {"steps": np.array(curve_steps), "success": np.array(curve)}


def run_ppl_metaworld(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                      overrides: dict | None = None) -> dict:
    from distalign.envs.metaworld import resolve_task
    from distalign.experiments.metaworld_data import generate

    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    seeds = list(range(int(p["seeds"])))
    write_config(out, {"study": "ppl-metaworld", "preset": preset, **p})
    jobs, cells = [], []
    data = {}
    # A job's identity is its cell and the training settings only: changing the list of
    # tasks, kinds or seeds keeps every finished cell's part.
    training = {k: p[k] for k in TRAINING_KEYS}
    training.update({k: p[k] for k, v in LOSS_DEFAULTS.items() if p.get(k, v) != v})
    if "contrast" in p or "lam" in p:  # refuse a bad value before any data is generated
        from distalign.preference.gaussian import GaussianConfig

        GaussianConfig(**{k: p.get(k, v) for k, v in LOSS_DEFAULTS.items()})
    label_model = p.get("label_model", "advantage")
    # each label model has its own datasets (regret and critic datasets draw windows whose
    # look-ahead stays in the episode); the advantage folders keep their old names
    suffix = "" if label_model == "advantage" else f"_{label_model}"
    for task in p["tasks"]:
        for kind in p["kinds"]:
            for pairing in p["pairings"]:
                d = out / "data" / f"{resolve_task(task)}_{kind}_{pairing}{suffix}"
                data[task, kind, pairing] = generate(
                    task, kind, pairing, int(p["segments"][pairing]), d, seed=0,
                    sigmas=p["sigmas"], segment_length=int(p["segment_length"]),
                    workers=workers, quiet=quiet, behaviour=p.get("behaviour", "goal-biased"),
                    calibrate_episodes=int(p["calibrate_episodes"]),
                    label_model=label_model)
                for method in METHODS:
                    for seed in seeds:
                        key = f"{task}__{kind}__{pairing}__{method}__s{seed}"
                        jobs.append(Job(key, train_job, dict(task=task, data_dir=str(d),
                                                             pairing=pairing, method=method,
                                                             seed=seed, p=training),
                                            files=("data_dir",)))
                        cells.append((task, kind, pairing, method, seed, key))
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "ppl-metaworld")
    results: dict = {"preset": preset, "seeds": seeds, "datasets": {
        f"{t}/{k}/{pr}": v for (t, k, pr), v in data.items()}, "cells": {}}
    rows = []
    grouped: dict = {}
    for task, kind, pairing, method, _seed, key in cells:
        grouped.setdefault((task, kind, pairing, method), []).append(res[key])
    for (task, kind, pairing, method), runs in grouped.items():
        succ = np.stack([r["success"] for r in runs])  # (seeds, evals)
        mean_curve = succ.mean(0)
        cell = {"steps": runs[0]["steps"].tolist(), "mean_curve": mean_curve.tolist(),
                "per_seed_curves": succ.tolist(),
                "max_of_mean": float(mean_curve.max()) if mean_curve.size else float("nan"),
                "final_mean": float(succ[:, -1].mean()) if succ.size else float("nan"),
                "final_std": float(succ[:, -1].std()) if succ.size else float("nan")}
        results["cells"][f"{task}/{kind}/{pairing}/{method}"] = cell
        for st, v in zip(cell["steps"], cell["mean_curve"], strict=True):
            rows.append({"task": task, "kind": kind, "pairing": pairing, "method": method,
                         "step": st, "success_mean": v})
    write_csv(out / "metrics.csv", rows)
    results["table_md"] = _table(results, p)
    write_text(out / "table.md", results["table_md"])
    _curves(results, p, out)
    write_json(out / "results.json", results)
    return results


def _table(results: dict, p: dict) -> str:
    loss = {k: p.get(k, v) for k, v in LOSS_DEFAULTS.items()}
    lines = [f"# PPL on MetaWorld ({len(results['seeds'])} seeds): success rate; lam = "
             f"{loss['lam']:g}, PPL contrast {loss['contrast']}, "
             f"{p.get('label_model', 'advantage')} labels", "",
             "max over evaluations of the seed-averaged success (the dissertation's statistic)"
             " / final success ± std over seeds", "",
             "| kind / pairing | method | " + " | ".join(p["tasks"]) + " |",
             "|---|---|" + "---|" * len(p["tasks"])]
    for kind in p["kinds"]:
        for pairing in p["pairings"]:
            for method in METHODS:
                cells = [results["cells"][f"{t}/{kind}/{pairing}/{method}"] for t in p["tasks"]]
                lines.append(f"| {kind} {pairing} | {LABELS[method]} | " + " | ".join(
                    f"{c['max_of_mean']:.2f} / {c['final_mean']:.2f} ± {c['final_std']:.2f}"
                    for c in cells) + " |")
    return "\n".join(lines) + "\n"


def _curves(results: dict, p: dict, out: Path) -> None:
    """learning_curves.png: success rate against gradient steps, one panel per task and data.

    The band is a bootstrap interval of the mean over seeds: a success rate lives in [0, 1]
    and the interval stays inside the seeds' range, where mean +- std would not. Steps are
    labelled 10k / 20k; the title says preset and seeds, so a smoke figure is not read as
    Tables C.1 / C.3."""
    plt = pyplot()
    n = len(results["seeds"])
    combos = [(k, pr) for k in p["kinds"] for pr in p["pairings"]]
    fig, axes = plt.subplots(len(combos), len(p["tasks"]),
                             figsize=(4 * len(p["tasks"]), 3 * len(combos)), squeeze=False,
                             layout="constrained")
    for i, (kind, pairing) in enumerate(combos):
        for j, task in enumerate(p["tasks"]):
            ax = axes[i][j]
            for method in METHODS:
                c = results["cells"][f"{task}/{kind}/{pairing}/{method}"]
                mean_band(ax, c["steps"], c["per_seed_curves"], label=LABELS[method],
                          ls="--" if method == "ppl-det" else "-")
            ax.axvline(p["bc_steps"], color="k", ls=":", lw=0.8)
            ax.set_title(f"{task}, {kind} {pairing}", fontsize=8)
            ax.set_ylim(-0.05, 1.05)
            ax.set_xlabel("gradient steps (dotted: end of BC)")
            kilo_ticks(ax, "x")
    axes[0][0].set_ylabel("success rate")
    if n > 1:
        band_legend_entry(axes[0][0])
    axes[0][0].legend(fontsize=6)
    fig.suptitle(f"PPL on MetaWorld: preset {results['preset']}, {n_seeds(n)}", fontsize=10)
    save_figure(fig, out / "learning_curves.png")
    plt.close(fig)
