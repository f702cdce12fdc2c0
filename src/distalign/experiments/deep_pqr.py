"""Chapter 3 at scale: ``reproduce lunarlander | minatar | atari | pong-schedules``.

Every study trains each (environment, algorithm) cell as one job with all its seeds batched
into one learner (``QuantileAgent`` trains R independent runs in one set of tensor ops), with
periodic evaluation episodes at epsilon_eval = 0.001 (Table A.1). Jobs are resumable twice
over: a finished cell is a part file under ``OUT/parts/``, and an unfinished one checkpoints
every ``checkpoint_every`` steps under ``OUT/checkpoints/`` and continues from there. Atari
checkpoints leave the replay out unless ``checkpoint_replay`` (1M frames of replay are tens of
GB); a run resumed without it refills its replay before learning again and says so.

Reported for each cell: the final evaluation score (mean +- std over seeds) and the best one
(the maximum over evaluations of each seed's score, averaged over seeds; Tables 3.2 and A.2/A.3
report best scores -- labelled as such everywhere). Atari adds human-normalised scores
(Table A.2's RANDOM / HUMAN), their mean, median, IQM and optimality gap with stratified
bootstrap 95 % intervals (rliable), and a per-game raw-score table shaped like Table A.2/A.3
with the dissertation's reported columns beside ours.

Presets: ``smoke`` (seconds; tiny networks; tests), ``quick`` (this 2-core machine; each
study's docstring line in ``PRESETS`` says what it covers) and ``paper`` (the dissertation's
scale: 3 seeds; Atari 50M frames = 12.5M agent steps; that needs a cluster -- run it with
``distalign sweep``, whose trials are ``distalign train`` runs with the same settings).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distalign.envs.make import later_env_defaults
from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs, set_aside
from distalign.experiments.figures import band_legend_entry, kilo_ticks, mean_band, n_seeds, pyplot
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

LABELS = {"pqr": "PQR", "pdltv": "p-DLTV", "dltv": "DLTV", "qrdqn": "QR-DQN", "iqn": "IQN",
          "pqr-fixed": "1/t^0", "pqr-opt": "OPT", "pqr-sqrtlog": "sqrt(log t/t)",
          "pqr-sqrtlog-opt": "sqrt(log t/t) + OPT"}

# Small learner settings for smoke presets: they make a run take seconds, nothing more.
_TINY = {"n_quantiles": 8, "hidden": [16], "batch_size": 8, "start_steps": 50,
         "eps_decay_steps": 100, "target_update_interval": 20, "iqn_n": 8, "iqn_n_prime": 8,
         "iqn_k": 4, "iqn_embedding": 8}

STUDY_PRESETS = {
    "lunarlander": {
        # quick: Fig. 3.8's four algorithms, 3 seeds, 60k steps at Table A.1's setting.
        "smoke": {"envs": ["LunarLander-v3"], "algos": ["pqr", "qrdqn"], "seeds": 2,
                  "steps": 300, "eval_every": 150, "eval_episodes": 1,
                  "agent_preset": "lunarlander", "agent": _TINY},
        "quick": {"envs": ["LunarLander-v3"], "algos": ["pqr", "pdltv", "dltv", "qrdqn"],
                  "seeds": 3, "steps": 60_000, "eval_every": 10_000, "eval_episodes": 5,
                  "agent_preset": "lunarlander", "agent": {}},
        # The text gives no LunarLander training length; 500k steps is our choice. 5 seeds,
        # so that each ordering of the four comes with a usable 95 % interval. QR-DQN second:
        # with --workers 2 the first two cells are PQR and the baseline, whose learning is
        # the evidence every comparison needs, so they are reported first.
        "paper": {"envs": ["LunarLander-v3"], "algos": ["pqr", "qrdqn", "pdltv", "dltv"],
                  "seeds": 5, "steps": 500_000, "eval_every": 10_000, "eval_episodes": 10,
                  "agent_preset": "lunarlander", "agent": {}},
        # `paper` with Table A.1's "update interval 1, target update interval 1" read as the
        # zoo applies the same values (its QR-DQN LunarLander settings, which the column's
        # numbers match): 256 gradient steps every 256 agent steps, the target copied between
        # blocks, so each block bootstraps from one fixed network; still one update per agent
        # step on average. The 256 updates of a block share the criterion's draw of the
        # block's last step (Alg. 1 draws once per step). Our reading, offered because under
        # the literal one QR-DQN's training return fell as epsilon annealed (docs/results/
        # lunarlander.md) while the zoo's recipe passes its control.
        "paper-blocks": {"envs": ["LunarLander-v3"], "algos": ["pqr", "qrdqn", "pdltv", "dltv"],
                         "seeds": 5, "steps": 500_000, "eval_every": 10_000,
                         "eval_episodes": 10, "agent_preset": "lunarlander",
                         "agent": {"update_interval": 256, "gradient_steps": 256}},
    },
    "minatar": {
        # quick: all five games, PQR / QR-DQN / IQN / DLTV, 2 seeds, 20k steps (learning has
        # started, nothing has converged: Young & Tian train 5M frames).
        "smoke": {"envs": ["minatar:breakout"], "algos": ["pqr", "iqn"], "seeds": 1,
                  "steps": 200, "eval_every": 100, "eval_episodes": 1, "agent_preset": "minatar",
                  "agent": _TINY},
        "quick": {"envs": [f"minatar:{g}" for g in ("asterix", "breakout", "freeway",
                                                    "seaquest", "space_invaders")],
                  "algos": ["pqr", "qrdqn", "iqn", "dltv"], "seeds": 2, "steps": 20_000,
                  "eval_every": 5_000, "eval_episodes": 5, "agent_preset": "minatar", "agent": {}},
        "paper": {"envs": [f"minatar:{g}" for g in ("asterix", "breakout", "freeway",
                                                    "seaquest", "space_invaders")],
                  "algos": ["pqr", "qrdqn", "iqn", "dltv"], "seeds": 5, "steps": 5_000_000,
                  "eval_every": 100_000, "eval_episodes": 10, "agent_preset": "minatar",
                  "agent": {}},
    },
    "atari": {
        # quick: Pong (or --games), PQR and QR-DQN, 1 seed, 100k agent steps = 400k frames,
        # with learning from step 10k and a target copy every 2k steps so that something
        # happens in that budget (Table A.1: 50k and 10k). A pipeline check, not a result.
        "smoke": {"games": ["Pong"], "algos": ["pqr", "qrdqn"], "seeds": 1, "steps": 120,
                  "eval_every": 120, "eval_episodes": 1, "agent_preset": "atari",
                  "agent": {**_TINY, "torso": "nature", "update_interval": 4},
                  "env_kwargs": {"max_frames": 2_000}},
        "quick": {"games": ["Pong"], "algos": ["pqr", "qrdqn"], "seeds": 1, "steps": 100_000,
                  "eval_every": 25_000, "eval_episodes": 2, "agent_preset": "atari",
                  "agent": {"start_steps": 10_000, "target_update_interval": 2_000,
                            "memory_size": 100_000, "eps_decay_steps": 50_000}},
        "paper": {"games": "all", "algos": ["pqr", "qrdqn", "iqn"], "seeds": 3,
                  "steps": 12_500_000, "eval_every": 250_000, "eval_episodes": 10,
                  "agent_preset": "atari", "agent": {}},
    },
    "pong-schedules": {
        # Fig. 3.11: PQR's schedule of Delta_t on Pong (no-ops, v4 in the text).
        "smoke": {"games": ["Pong"], "algos": ["pqr", "pqr-fixed"], "seeds": 1, "steps": 120,
                  "eval_every": 120, "eval_episodes": 1, "agent_preset": "atari",
                  "agent": {**_TINY, "torso": "nature", "update_interval": 4},
                  "env_kwargs": {"max_frames": 2_000}, "protocol": "noops"},
        "quick": {"games": ["Pong"], "algos": ["pqr", "pqr-fixed", "pqr-opt", "pqr-sqrtlog",
                                               "pqr-sqrtlog-opt"], "seeds": 1,
                  "steps": 100_000, "eval_every": 25_000, "eval_episodes": 2,
                  "agent_preset": "atari", "protocol": "noops",
                  "agent": {"start_steps": 10_000, "target_update_interval": 2_000,
                            "memory_size": 100_000, "eps_decay_steps": 50_000}},
        "paper": {"games": ["Pong"], "algos": ["pqr", "pqr-fixed", "pqr-opt", "pqr-sqrtlog",
                                               "pqr-sqrtlog-opt"], "seeds": 3,
                  "steps": 2_500_000, "eval_every": 50_000, "eval_episodes": 10,
                  "agent_preset": "atari", "protocol": "noops", "agent": {}},
    },
}

CHECKPOINT_EVERY = 25_000


def train_cell(env_id: str, algo: str, preset: str, agent: dict, seeds: list[int], steps: int,
               eval_every: int, eval_episodes: int, env_kwargs: dict, checkpoint: str,
               checkpoint_every: int, checkpoint_replay: bool) -> dict[str, np.ndarray]:
    """One (environment, algorithm) cell, all seeds in one batched learner; its curves."""
    from distalign.distributional.config import PRESETS as AGENT_PRESETS
    from distalign.distributional.config import AgentConfig
    from distalign.distributional.trainer import train
    from distalign.integrity import CorruptFile

    values = {**AGENT_PRESETS[preset], **agent}
    if "hidden" in values:
        values["hidden"] = tuple(values["hidden"])
    cfg = AgentConfig(algo=algo, **values)

    def run():
        return train([cfg] * len(seeds), env_id, seeds, steps, [env_kwargs] * len(seeds),
                     eval_interval=eval_every, eval_episodes=eval_episodes, progress=False,
                     checkpoint=Path(checkpoint), checkpoint_interval=checkpoint_every,
                     checkpoint_replay=checkpoint_replay)

    try:
        _, log = run()
    except CorruptFile as e:
        # A cell's checkpoint is only a cache of its progress: a damaged one, or one left by
        # an earlier version of the cell's config, is set aside and the cell recomputed, so
        # the study always finishes (a lone `train` refuses instead: there the file is the
        # user's).
        set_aside(Path(checkpoint), e, "the cell")
        _, log = run()
    # the finished cell becomes a part file; its checkpoint (replay included: ~80 MB for a
    # MinAtar cell) is no longer needed
    Path(checkpoint).unlink(missing_ok=True)
    evals = np.array([v for _, v in log.evals], dtype=np.float64).reshape(-1, len(seeds))
    ends = [np.array(e, dtype=np.float64).reshape(-1, 2) for e in log.episodes]
    return {"eval_steps": np.array([s for s, _ in log.evals], dtype=np.int64),
            "eval_returns": evals,  # (evaluations, seeds)
            "train_episodes": np.array([len(e) for e in ends]),
            "seconds": np.array(log.seconds)}


def _cells(study: str, p: dict) -> list[str]:
    if study in ("lunarlander", "minatar"):
        return list(p["envs"])
    from distalign.envs.atari import GAMES_55, PROTOCOLS, canonical_game

    protocol = p["protocol"]
    require(protocol in PROTOCOLS, f"unknown Atari protocol {protocol!r}; choose from "
            f"{', '.join(PROTOCOLS)}")
    games = GAMES_55 if p["games"] == "all" else [canonical_game(g) for g in p["games"]]
    return [f"atari:{g}:{protocol}" for g in games]


def run_deep(study: str, preset: str, out: Path, quiet: bool = False, workers: int | None = None,
             overrides: dict | None = None) -> dict:
    """Shared runner of the four studies; ``overrides`` may set games, protocol, steps..."""
    p = check_preset(preset, STUDY_PRESETS[study])
    p.setdefault("protocol", "noops")
    p.update({k: v for k, v in (overrides or {}).items() if v is not None})
    out = Path(out)
    cells = _cells(study, p)
    seeds = list(range(int(p["seeds"])))
    write_config(out, {"study": study, "preset": preset, **p, "cells": cells})
    jobs, keys = [], []
    for env_id in cells:
        env_kwargs = dict(p.get("env_kwargs", {}))
        # a default changed since release is written out, so the part and checkpoint of a
        # run made under the old default are not taken for this one (envs.make)
        env_kwargs.update(later_env_defaults(env_id, [env_kwargs]))
        for algo in p["algos"]:
            key = f"{env_id.replace(':', '_')}__{algo}"
            jobs.append(Job(key, train_cell, dict(
                env_id=env_id, algo=algo, preset=p["agent_preset"], agent=p["agent"], seeds=seeds,
                steps=int(p["steps"]), eval_every=int(p["eval_every"]),
                eval_episodes=int(p["eval_episodes"]), env_kwargs=env_kwargs,
                checkpoint=str(out / "checkpoints" / f"{key}.pt"),
                checkpoint_every=min(CHECKPOINT_EVERY, int(p["steps"])),
                checkpoint_replay=not env_id.startswith("atari:")), files=("checkpoint",)))
            keys.append((env_id, algo, key))

    def summarise(res: dict) -> dict:
        return _summarise(study, preset, p, out, cells, keys, seeds, res)

    # each finished cell is reported at once: a `paper` study runs for days
    return summarise(run_jobs(jobs, out, workers or default_workers(), not quiet, study,
                              on_part=summarise))


def _summarise(study: str, preset: str, p: dict, out: Path, cells: list[str],
               keys: list[tuple[str, str, str]], seeds: list[int], res: dict) -> dict:
    """results.json, metrics.csv, table.md and the curves from the cells finished so far
    (``res``: job key -> arrays). The ordering, its intervals and the Atari aggregates need
    every cell, so a partial table names the cells still to go instead."""
    results: dict = {"study": study, "preset": preset, "seeds": seeds,
                     "statistics": "final = last evaluation; best = max over evaluations of "
                                   "each seed's score, then the mean over seeds (the "
                                   "dissertation's tables report best)",
                     "eval_epsilon": 1e-3, "cells": {},
                     "complete": all(k in res for _, _, k in keys),
                     "pending": [k for _, _, k in keys if k not in res]}
    rows = []
    for env_id, algo, key in keys:
        if key not in res:
            continue
        d = res[key]
        ev = d["eval_returns"]
        best = ev.max(axis=0)
        results["cells"][f"{env_id}/{algo}"] = {
            "env": env_id, "algo": algo, "eval_steps": d["eval_steps"].tolist(),
            "eval_mean": ev.mean(axis=1).tolist(), "final": ev[-1].tolist(),
            "final_mean": float(ev[-1].mean()), "final_std": float(ev[-1].std()),
            "best": best.tolist(), "best_mean": float(best.mean()),
            "best_std": float(best.std()), "seconds": float(d["seconds"])}
        for i, st in enumerate(d["eval_steps"].tolist()):
            for s, v in zip(seeds, ev[i].tolist(), strict=True):
                rows.append({"env": env_id, "algo": algo, "seed": s, "step": st,
                             "eval_return": v})
    write_csv(out / "metrics.csv", rows,
              fieldnames=["env", "algo", "seed", "step", "eval_return"])
    table = _table(results, cells, p["algos"])
    if not results["complete"]:
        table += (f"\nnot finished yet: {', '.join(results['pending'])} (rerun the command to "
                  "resume; the ordering and its intervals come when every cell is done)\n")
    elif study in ("atari", "pong-schedules"):
        table += "\n" + _atari_summary(results, cells, p, seeds)
    else:
        results["ordering"] = _ordering(results, cells, p["algos"])
        table += "\n" + _intervals_table(results, cells, p["algos"])
    results["table_md"] = table
    write_text(out / "table.md", table)
    _curves(results, cells, p["algos"], out, study,
            {f"{e}/{a}": res[k]["eval_returns"] for e, a, k in keys if k in res})
    write_json(out / "results.json", results)
    return results


def _table(results: dict, cells: list[str], algos: list[str]) -> str:
    lines = [f"# {results['study']} ({len(results['seeds'])} seeds, preset "
             f"{results['preset']}): evaluation return, epsilon_eval = 0.001", "",
             "final (last evaluation) / best (max over evaluations), mean ± std over seeds", "",
             "| environment | " + " | ".join(LABELS.get(a, a) for a in algos) + " |",
             "|---|" + "---|" * len(algos)]
    for env_id in cells:
        parts = []
        for a in algos:
            c = results["cells"].get(f"{env_id}/{a}")
            parts.append("–" if c is None else f"{c['final_mean']:.1f} ± {c['final_std']:.1f} "
                         f"/ {c['best_mean']:.1f} ± {c['best_std']:.1f}")
        lines.append(f"| {env_id} | " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n"


def _ordering(results: dict, cells: list[str], algos: list[str]) -> dict:
    """Each cell's algorithms ordered by mean, with each adjacent gap's 95 % Welch interval;
    a gap is *resolved* when its interval excludes 0. The seeds of two algorithms are
    separate runs, hence Welch (unpaired) rather than a paired interval. Returns
    ``{env: {"final"|"best": [gap, ...]}}``, the ordering by mean being ``above`` of the
    first gap followed by each gap's ``below``."""
    from distalign.experiments.stats import welch_difference

    ordering: dict = {}
    for env_id in cells:
        for stat in ("final", "best"):
            runs = {a: np.asarray(results["cells"][f"{env_id}/{a}"][stat]) for a in algos}
            order = sorted(algos, key=lambda a: -float(runs[a].mean()))
            gaps = []
            for hi, lo in zip(order, order[1:], strict=False):
                d, low, high = welch_difference(runs[hi], runs[lo])
                gaps.append({"above": hi, "below": lo, "difference": d, "low": low,
                             "high": high, "resolved": bool(low > 0)})
            ordering.setdefault(env_id, {})[stat] = gaps
    return ordering


def _intervals_table(results: dict, cells: list[str], algos: list[str]) -> str:
    """Renders each algorithm's mean with its 95 % Student-t interval over seeds, beside the
    ordering that ``_ordering`` put into ``results``."""
    from distalign.experiments.stats import t_interval

    lines = ["## 95 % intervals and ordering", "",
             "Mean over seeds [95 % Student-t interval]; the ordering is by mean, and each "
             "gap carries its 95 % Welch interval (resolved when it excludes 0).", ""]
    for stat in ("final", "best"):
        lines += [f"**{stat}**", "", "| environment | " + " | ".join(
            LABELS.get(a, a) for a in algos) + " | ordering |", "|---|" + "---|" * len(algos)
            + "---|"]
        for env_id in cells:
            parts = []
            for a in algos:
                m, h = t_interval(np.asarray(results["cells"][f"{env_id}/{a}"][stat]))
                parts.append(f"{m:.1f} [{m - h:.1f}, {m + h:.1f}]")
            gaps = results["ordering"][env_id][stat]
            first = gaps[0]["above"] if gaps else algos[0]
            text = LABELS.get(first, first)
            for g in gaps:
                text += (f" {'>' if g['resolved'] else '≈'} {LABELS.get(g['below'], g['below'])} "
                         f"(Δ {g['difference']:.1f} [{g['low']:.1f}, {g['high']:.1f}])")
            lines.append(f"| {env_id} | " + " | ".join(parts) + f" | {text} |")
        lines.append("")
    return "\n".join(lines)


def _atari_summary(results: dict, cells: list[str], p: dict, seeds: list[int]) -> str:
    """Human-normalised aggregates (rliable) and a raw-score table shaped like Table A.2/A.3."""
    from distalign.envs.atari import REFERENCE_SCORES, REPORTED, human_normalized
    from distalign.experiments.stats import aggregate_metrics, raw_score_table

    games = [c.split(":")[1] for c in cells]
    text = []
    for stat in ("best", "final"):
        scores = {}
        for a in p["algos"]:
            per_game = [results["cells"][f"{c}/{a}"][stat] for c in cells]  # games x seeds
            scores[LABELS.get(a, a)] = np.array(
                [[human_normalized(g, v) for v in vals] for g, vals in zip(games, per_game,
                                                                          strict=True)]).T
        agg = aggregate_metrics(scores, seed=0)
        results[f"human_normalized_{stat}"] = {k: {m: list(v) for m, v in d.items()}
                                               for k, d in agg.items()}
        text += [f"## Human-normalised {stat} scores ({len(games)} games, {len(seeds)} seeds; "
                 "stratified bootstrap 95 % CI)", "",
                 "| algorithm | mean | median | IQM | optimality gap |", "|---|---|---|---|---|"]
        for name, d in agg.items():
            text.append(f"| {name} | " + " | ".join(
                f"{d[m][0]:.3f} [{d[m][1]:.3f}, {d[m][2]:.3f}]"
                for m in ("mean", "median", "iqm", "optimality_gap")) + " |")
        text.append("")
    measured = {LABELS.get(a, a): {
        c.split(":")[1]: results["cells"][f"{c}/{a}"]["best_mean"] for c in cells}
        for a in p["algos"]}
    # only the games that were run: the table compares, it does not restate Table A.2
    reported = {alg: {g: v for g, v in col.items() if g in games}
                for alg, col in REPORTED.get(p["protocol"], {}).items()}
    text.append(f"## Raw scores, protocol {p['protocol']}: reported columns from the "
                f"dissertation's Table {'A.2' if p['protocol'] == 'noops' else 'A.3'} (50M "
                f"frames, best); measured columns ours after {4 * int(p['steps']):,} frames "
                f"({int(p['steps']):,} agent steps)")
    text.append("")
    reference = {g: REFERENCE_SCORES[g] for g in games}
    text.append(raw_score_table(measured, reference, reported, statistic_label="best"))
    return "\n".join(text) + "\n"


def _curves(results: dict, cells: list[str], algos: list[str], out: Path, study: str,
            per_seed: dict) -> None:
    """``<study>_curves.png``: evaluation return against agent steps, one panel per game.

    The band is a bootstrap interval of the mean over seeds (``per_seed``: cell -> (evals,
    seeds)): with 2-5 seeds, mean +- std overstates how far apart the algorithms are and can
    leave the game's score range; the title carries preset and seeds so a smoke or quick
    figure is not mistaken for the paper's."""
    plt = pyplot()
    n = len(results["seeds"])
    cols = min(len(cells), 5)
    rows = -(-len(cells) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False,
                             layout="constrained")
    for i, env_id in enumerate(cells):
        ax = axes[i // cols][i % cols]
        for a in algos:
            key = f"{env_id}/{a}"
            if key not in per_seed:  # not finished yet
                continue
            mean_band(ax, results["cells"][key]["eval_steps"], np.asarray(per_seed[key]).T,
                      label=LABELS.get(a, a))
        ax.set_title(env_id, fontsize=8)
        ax.set_xlabel("agent steps")
        kilo_ticks(ax, "x")
    axes[0][0].set_ylabel(f"evaluation return (mean over {n_seeds(n)})")
    if n > 1:
        band_legend_entry(axes[0][0])
    if axes[0][0].get_legend_handles_labels()[0]:  # a partial figure may have none there
        axes[0][0].legend(fontsize=6)
    for j in range(len(cells), rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.suptitle(f"{study}: evaluation return; preset {results['preset']}, {n_seeds(n)}",
                 fontsize=10)
    save_figure(fig, out / f"{study}_curves.png")
    plt.close(fig)


def run_lunarlander(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                    overrides: dict | None = None) -> dict:
    """Fig. 3.8: PQR, p-DLTV, DLTV and QR-DQN on LunarLander-v3 (the text's v2)."""
    return run_deep("lunarlander", preset, out, quiet, workers, overrides)


def run_minatar(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                overrides: dict | None = None) -> dict:
    """All five MinAtar games: PQR, QR-DQN, IQN, DLTV."""
    return run_deep("minatar", preset, out, quiet, workers, overrides)


def run_atari(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
              overrides: dict | None = None) -> dict:
    """Table 3.2 / A.2 / A.3 shaped output for the games and frames that were run."""
    return run_deep("atari", preset, out, quiet, workers, overrides)


def run_pong_schedules(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                       overrides: dict | None = None) -> dict:
    """Fig. 3.11: PQR's Delta_t schedule ablation on Pong (no-ops protocol)."""
    return run_deep("pong-schedules", preset, out, quiet, workers, overrides)
