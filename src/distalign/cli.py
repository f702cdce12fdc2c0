"""The ``distalign`` command: train, fit, evaluate and compare the learners of "A Distributional
Perspective on Human-Aligned Decision Making under Uncertainty", and reproduce its studies.

``train`` runs one chapter-3 learner on one environment; ``fit`` one offline preference learner
on a dataset file; ``online`` online PPL or PEBBLE on a MetaWorld task; ``eval`` evaluates a
saved model (and records videos); ``lsvi`` runs one chapter-4 learner on an exact episodic MDP;
``data`` generates a preference dataset; ``reproduce`` runs a study of the dissertation;
``sweep`` runs a grid of ``train`` runs on Ray; ``status`` says where run directories stand;
``list`` shows what exists. Every learner's
options are generated from its config dataclass (:mod:`distalign.options`; their help texts are
the field docs), so the CLI and the library cannot drift apart, and each command calls one
library function (:mod:`distalign.api.runs`, the studies' ``run_*``).

Exit status: 0 when the run finished; 1 when ``sweep`` finished with some failed trials; 2 for
a user error or a file-system fault, with one line ``distalign: error: ...`` on stderr and no
traceback; 130 when interrupted. Both kinds share status 2 (as argparse does for bad options):
bad input names the value (``unknown algorithm 'x'``), a fault names the path (``cannot write
OUT/results.json: No space left on device``, ``OUT is in use by another distalign run (pid
N)``), and either way the run's earlier outputs are intact, since every file is replaced
atomically. A traceback means a bug in distalign.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from distalign import __version__
from distalign.api.runs import MAX_THREADS, add_train_parser, cmd_train, one_row_table
from distalign.errors import UserError, require
from distalign.options import Parser, add_config_options, config_overrides, parse_pairs, run_command
from distalign.validation import SEED_HELP, finite_float, seed_arg

_Parser = Parser  # the name tests and older code import
_parse_env_args = parse_pairs
__all__ = ["MAX_THREADS", "STUDIES", "build_parser", "cmd_train", "main"]

# study name -> (module under distalign.experiments, function, what it reproduces)
STUDIES = {
    "nchain": ("nchain", "run_nchain",
               "Table 3.1, Fig. 3.5, Fig. 3.6: N-Chain optimal-action counts and densities"),
    "nchain-sensitivity": ("nchain", "run_sensitivity",
                           "Fig. 3.7: W2 to the ground truth over the c / Delta_0 grid"),
    "nchain-design": ("nchain_design", "run_design",
                      "Table 3.1's unstated choices: width x lr x init for all four algorithms, "
                      "DLTV readings (t, sigma_+, c, target action)"),
    "sketch-table": ("sketch_table", "run_sketch_table",
                     "Fig. 4.1: Bellman closedness / unbiasedness of each sketch, computed"),
    "sflsvi-regret": ("sflsvi_regret", "run_sflsvi_regret",
                      "Thm 4.5.5: exact regret of SF-LSVI and baselines, bonus sweep"),
    "moment-tracking": ("moment_tracking", "run_moment_tracking",
                        "Sec. 4.4: moment estimates vs exact moments; quantile/categorical DP; "
                        "density reconstruction"),
    "ppl-tabular": ("ppl_tabular", "run_ppl_tabular",
                    "Table 5.2 shape on exact MaxEnt MDPs: BC, SFT, CPL, DPO, PPL, PPL-det"),
    "ppl-mismatch": ("ppl_mismatch", "run_ppl_mismatch",
                     "§5.2.1 / Fig. 5.3 as a curve: PPL - CPL against the likelihood-mismatch "
                     "rate on exact MDPs"),
    "ppl-online": ("ppl_online", "run_ppl_online",
                   "Fig. 5.6, C.11-C.13: online PPL vs PEBBLE on MetaWorld, query and look-ahead "
                   "ablations"),
    "ppl-metaworld": ("ppl_metaworld", "run_ppl_metaworld",
                      "Table 5.2 / Fig. 5.5 on generated MetaWorld data: SFT, CPL, PPL, "
                      "PPL-det, P-IQL"),
    "controls": ("controls", "run_controls",
                 "positive controls: QR-DQN vs rl-baselines3-zoo's benchmark on CartPole-v1 "
                 "and LunarLander (zoo hyperparameters and budget); --preset minatar or "
                 "minatar-paper: vs Young & Tian's MinAtar DQN curves (Breakout, Space "
                 "Invaders); --preset pong: Pong under Lapan's fast DQN-Pong recipe, from -21 "
                 "to a positive training mean"),
    "sac-control": ("sac_control", "run_sac_control",
                    "positive control: SAC on MetaWorld's task reward (B-Pref's settings, "
                    "1M steps) against success >= 0.9 on button-press and drawer-open; "
                    "--preset pebble or pebble-paper: PEBBLE with the oracle teacher under "
                    "B-Pref's run_PEBBLE.sh on button-press"),
    "lunarlander": ("deep_pqr", "run_lunarlander",
                    "Fig. 3.8: PQR, p-DLTV, DLTV, QR-DQN on LunarLander-v3 (the text's v2)"),
    "minatar": ("deep_pqr", "run_minatar", "MinAtar's five games: PQR, QR-DQN, IQN, DLTV"),
    "atari": ("deep_pqr", "run_atari",
              "Table 3.2 / A.2 / A.3 shaped: human-normalised and raw scores (--protocol, "
              "--games)"),
    "pong-schedules": ("deep_pqr", "run_pong_schedules",
                       "Fig. 3.11: PQR's Delta_t schedule ablation on Pong"),
}
ATARI_STUDIES = ("atari", "pong-schedules")
TASK_STUDIES = ("sac-control", "ppl-metaworld")  # presets with a plain list of tasks
def _study(name: str):
    import importlib

    module, fn, _ = STUDIES[name]
    mod = importlib.import_module(f"distalign.experiments.{module}")
    # a module holding several studies keeps their presets in STUDY_PRESETS[name]
    presets = getattr(mod, "STUDY_PRESETS", {}).get(name) or mod.PRESETS
    return getattr(mod, fn), presets


MDPS = ("riverswim", "random", "linear", "hard-linear")  # envs.finite.make_mdp's generators

DESCRIPTION = """distalign trains, fits and evaluates the learners of "A Distributional Perspective
on Human-Aligned Decision Making under Uncertainty" -- distributional RL exploration (PQR,
QR-DQN, DLTV, p-DLTV, IQN), provable distributional RL (SF-LSVI, LSVI-UCB, UCBVI) and
policy-labeled preference learning (PPL, CPL, SFT, BC, DPO, P-IQL, online PPL, PEBBLE) -- and
reproduces the dissertation's tables and figures. Every run writes config.json, results.json,
table.md (and metrics.csv, model.pt where there are any) into --out; bad input is one line
and exit status 2."""

EPILOG = """examples:
  distalign train --algo pqr --env CartPole-v1 --steps 20000 --gamma 0.99 --out runs/pqr
  distalign eval --model runs/pqr --episodes 10
  distalign fit --algo ppl --data data/dataset.npz --out runs/ppl
  distalign lsvi --algo sf-lsvi --mdp riverswim --horizon 20 --episodes 500 --out runs/sf
  distalign reproduce nchain --preset quick --out runs/nchain
  distalign list

Python: from distalign import PQR; PQR(gamma=0.99).learn("CartPole-v1", 20_000).save("m.pt")
(docs/quickstart.md, docs/library.md)"""


def _closed(module, **names: str) -> dict[str, tuple]:
    """{field: the module's constant ``names[field]``} for the constants the module has."""
    out = {}
    for field_name, const in names.items():
        value = getattr(module, const, None)
        if value:
            out[field_name] = tuple(value)
    return out


def _add_fit_parser(sub) -> None:
    from distalign.api.preference import FIT_ALGOS
    from distalign.preference import data as D
    from distalign.preference import losses
    from distalign.preference.gaussian import GaussianConfig
    from distalign.preference.piql import PIQLConfig
    from distalign.preference.tabular import TabularConfig
    from distalign.rundir import add_out_arguments

    f = sub.add_parser(
        "fit", help="fit one offline preference learner on a dataset file",
        description="Fit BC, SFT, CPL, DPO, PPL, PPL-det or P-IQL on a preference dataset "
                    "(distalign data, or any file in the format of docs/dataset-format.md) "
                    "and write config.json, results.json, table.md and model.pt into --out. "
                    "Discrete data train the tabular softmax policy (TabularConfig), "
                    "continuous data the Gaussian MLP policy (GaussianConfig) or P-IQL "
                    "(PIQLConfig); each option applies to the learners named after it.")
    f.add_argument("--algo", required=True, choices=list(FIT_ALGOS), help="method")
    f.add_argument("--data", required=True, type=Path, help="dataset file (.npz)")
    f.add_argument("--seed", type=seed_arg, default=0, help=f"random seed, {SEED_HELP}")
    add_out_arguments(f)
    f.add_argument("--labeler", default=None, choices=list(D.SCORERS),
                   help="datasets without pairs: the score that labels dense pairs (default: "
                        "regret, else optimal-advantage, else partial-return, whichever the "
                        "data have)")
    f.add_argument("--label-rule", default=None, choices=["deterministic", "bt-soft"],
                   help="datasets without pairs: hard labels or Bradley-Terry probabilities "
                        "(default deterministic)")
    add_config_options(f, [TabularConfig, GaussianConfig, PIQLConfig], "learner settings",
                       skip=("method",),
                       choices=_closed(losses, boundary="BOUNDARIES", contrast="CONTRASTS"),
                       owners={TabularConfig: "tabular", GaussianConfig: "gaussian",
                               PIQLConfig: "p-iql"})


def _add_online_parser(sub) -> None:
    from distalign.preference import online, pebble
    from distalign.preference.online import OnlinePPLConfig
    from distalign.preference.pebble import PebbleConfig
    from distalign.rundir import add_out_arguments

    o = sub.add_parser("online", help="online PPL or PEBBLE on a MetaWorld task",
                       description="Learn a MetaWorld task from scratch with a scripted "
                                   "teacher's preferences; write config.json, results.json, "
                                   "table.md and model.pt into --out.")
    learners = o.add_subparsers(dest="online_algo", required=True, parser_class=type(o))
    for name, cls, closed, text in (
            ("ppl", OnlinePPLConfig, _closed(online, rank="RANKS"),
             "online PPL (Sec. 5.3.4, Table C.2)"),
            ("pebble", PebbleConfig, _closed(pebble, query="QUERY_KINDS", scorer="SCORERS",
                                                  reward="REWARDS"),
             "PEBBLE (B-Pref's MetaWorld settings)")):
        p = learners.add_parser(name, help=text, description=text)
        p.add_argument("--task", required=True,
                       help="MetaWorld task, e.g. door-open, button-press, drawer-open, "
                            "plate-slide, sweep-into, bin-picking")
        p.add_argument("--steps", type=int, required=True, help="environment steps")
        p.add_argument("--seed", type=seed_arg, default=0, help=f"random seed, {SEED_HELP}")
        add_out_arguments(p)
        p.add_argument("--teacher", action="append", default=[], metavar="KEY=VALUE",
                       help="the scripted teacher's B-Pref parameters (beta, gamma, "
                            "eps_mistake, skip, equal); default: the oracle")
        p.add_argument("--checkpoint", action="store_true",
                       help="save OUT/checkpoint.pt as configured (checkpoint_every); a rerun "
                            "with the same --out resumes from it")
        p.add_argument("--eval-episodes", type=int, default=10,
                       help="episodes of the success rate measured every eval_every steps "
                            "(deterministic actions; 0: none; default 10)")
        if name == "ppl":
            g = p.add_argument_group("labels from a label server (docs/labelling.md)")
            g.add_argument("--label-server", default=None, metavar="URL",
                           help="post each phase's queries to this `distalign label serve` "
                                "and wait for the answers (default: the in-process teacher)")
            g.add_argument("--label-token", default=None,
                           help="an admin token of that server (not needed on a loopback "
                                "server without tokens)")
            g.add_argument("--label-timeout", type=finite_float, default=600.0,
                           help="seconds to wait for a phase's answers; the rest count as "
                                "skipped (default 600)")
            g.add_argument("--clips", default="none", choices=("none", "mujoco"),
                           help="none: a scripted teacher answers (label teach --batches); "
                                "mujoco: both segments are rendered and people answer at the "
                                "page (default none)")
        add_config_options(p, cls, f"{name} settings", skip=("total_steps",), choices=closed)


def _add_eval_parser(sub) -> None:
    e = sub.add_parser("eval", help="evaluate a saved model (and record videos)",
                       description="Load a model (a model.pt, or a run's --out holding one), "
                                   "play --episodes evaluation episodes and print the mean "
                                   "return (and the success rate on MetaWorld). With --video, "
                                   "record every episode as MP4 (needs MoviePy: pip install "
                                   "'distalign[video]').")
    e.add_argument("--model", required=True, type=Path, help="model file or run directory")
    e.add_argument("--env", default=None,
                   help="environment (default: the one it was trained on): an id as in train "
                        "(LunarLander-v3, atari:Pong:noops, ...) or metaworld:<task>")
    e.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="environment keyword argument (default: the training run's)")
    e.add_argument("--episodes", type=int, default=10, help="episodes (default 10)")
    e.add_argument("--seed", type=seed_arg, default=None,
                   help=f"seed of the evaluation environment, {SEED_HELP} (default: the "
                        "model's seed + 10,000, as train's final evaluation)")
    e.add_argument("--video", type=Path, default=None, metavar="DIR",
                   help="record every episode into DIR (LunarLander, Atari, MetaWorld, "
                        "classic control)")


def build_parser() -> argparse.ArgumentParser:
    from distalign.lsvi.config import ALGORITHMS as LSVI_ALGORITHMS
    from distalign.lsvi.config import LSVIConfig
    from distalign.rundir import add_out_arguments

    parser = Parser(prog="distalign", description=DESCRIPTION, epilog=EPILOG,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"distalign {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser,
                                metavar="COMMAND")

    add_train_parser(sub)
    _add_fit_parser(sub)
    _add_online_parser(sub)
    _add_eval_parser(sub)

    v = sub.add_parser("lsvi", help="run one chapter-4 learner on an exact episodic MDP",
                       description="Play K episodes and write the exact regret (config.json, "
                                   "metrics.csv, results.json, table.md) into --out.")
    v.add_argument("--algo", required=True, choices=list(LSVI_ALGORITHMS),
                   help="learner (distalign list describes each)")
    v.add_argument("--mdp", required=True, choices=list(MDPS), help="MDP generator")
    v.add_argument("--horizon", type=int, required=True, help="horizon H")
    v.add_argument("--episodes", type=int, required=True, help="episodes K")
    v.add_argument("--seed", type=seed_arg, default=0,
                   help=f"interaction seed, {SEED_HELP} (default 0)")
    v.add_argument("--mdp-seed", type=seed_arg, default=0,
                   help=f"seed of the random MDP instance, {SEED_HELP} (default 0)")
    v.add_argument("--mdp-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="generator keyword argument, VALUE parsed as JSON (e.g. S=8); "
                        "repeatable")
    add_out_arguments(v)
    add_config_options(v, LSVIConfig, "learner hyperparameters",
                       choices={"features": ("auto", "onehot", "own"),
                                "projection": ("sequential", "nearest")})

    d = sub.add_parser("data", help="generate a dataset (data metaworld ...)",
                       description="Generate an offline preference dataset with exact policy "
                                   "labels: OUT/dataset.npz, OUT/results.json, OUT/config.json")
    d.add_argument("source", choices=["metaworld"], help="dataset source")
    d.add_argument("--task", required=True, help="bin-picking, button-press, door-open, "
                                                 "drawer-open, plate-slide or sweep-into")
    d.add_argument("--kind", default="homogeneous", choices=["homogeneous", "heterogeneous"],
                   help="behaviour mix (default homogeneous)")
    d.add_argument("--pairing", default="dense", choices=["dense", "sparse"],
                   help="dense (pairs on the fly) or sparse (default dense)")
    d.add_argument("--segments", type=int, required=True, help="number of 64-step segments")
    d.add_argument("--labels", default="deterministic",
                   choices=["deterministic", "bt-soft", "bt-sample"],
                   help="sparse labels (default deterministic)")
    d.add_argument("--sigma-p20", type=finite_float, default=None,
                   help="parameter (bias or noise) of the ~20%%-success behaviour "
                        "(default: calibrate)")
    d.add_argument("--sigma-p50", type=finite_float, default=None,
                   help="parameter of the ~50%%-success behaviour (default: calibrate)")
    d.add_argument("--calibrate-episodes", type=int, default=20,
                   help="episodes per calibration evaluation (default 20)")
    d.add_argument("--segments-per-episode", type=int, default=4)
    d.add_argument("--behaviour", default="goal-biased",
                   choices=["goal-biased", "biased", "noisy"],
                   help="goal-biased (the expert aims at object/goal positions displaced by "
                        "up to b metres, a fixed function of the goal, noise 0.3; default), "
                        "biased (the same with a random per-episode displacement) or noisy "
                        "(expert mean, noise sigma); --sigma-p20/--sigma-p50 then give b or "
                        "sigma")
    d.add_argument("--label-model", default="advantage",
                   choices=["advantage", "regret", "critic"],
                   help="what labels the pairs: advantage (CPL's optimal-advantage sum, exact; "
                        "default), regret (Eq. 5.2, estimated with a fixed look-ahead) or "
                        "critic (a critic fit to the dataset's transitions); see "
                        "docs/algorithms/preference.md")
    d.add_argument("--regret-horizon", type=int, default=None,
                   help="regret labels: look-ahead H in steps (default 64)")
    d.add_argument("--regret-gamma", type=finite_float, default=None,
                   help="regret labels: discount of the look-ahead (default 0.95)")
    d.add_argument("--regret-stride", type=int, default=None,
                   help="regret labels: expert values at every k-th state (default 2)")
    d.add_argument("--critic-steps", type=int, default=None,
                   help="critic labels: gradient steps of the critic (default 20000)")
    d.add_argument("--seed", type=seed_arg, default=0, help=f"random seed, {SEED_HELP}")
    add_out_arguments(d)
    d.add_argument("--workers", type=int, default=None)
    d.add_argument("--quiet", action="store_true")

    r = sub.add_parser("reproduce", help="reproduce a study of the dissertation",
                       description="Studies: " + "; ".join(f"{k}: {v[2]}"
                                                            for k, v in STUDIES.items()))
    r.add_argument("study", choices=list(STUDIES), metavar="STUDY",
                   help="study name: " + ", ".join(STUDIES))
    r.add_argument("--preset", default="quick",
                   help="smoke (seconds), quick (minutes on 2 cores) or paper (default quick)")
    add_out_arguments(r)
    r.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: min(2, CPU count))")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--protocol", default=None, choices=["noops", "sticky"],
                   help="atari: noops (30 no-op starts, DQN-Zoo) or sticky (p = 0.25, "
                        "Dopamine); default: the preset's (noops)")
    r.add_argument("--games", default=None,
                   help="atari, pong-schedules: comma-separated games (e.g. Pong,Breakout) or "
                        "'all' for the 55 of Table A.2; default: the preset's")
    r.add_argument("--tasks", default=None,
                   help="sac-control, ppl-metaworld: comma-separated MetaWorld tasks (e.g. "
                        "drawer-open); default: the preset's")
    r.add_argument("--kinds", default=None,
                   help="ppl-metaworld: comma-separated dataset kinds (homogeneous, "
                        "heterogeneous); default: the preset's")
    r.add_argument("--teacher", action="append", default=[], metavar="KEY=VALUE",
                   help="ppl-online: the scripted teacher's B-Pref parameters (beta, gamma, "
                        "eps_mistake, skip, equal), e.g. --teacher beta=1 --teacher "
                        "eps_mistake=0.1; default: the oracle teacher")
    r.add_argument("--contrast", default=None, choices=["literal", "symmetric"],
                   help="ppl-metaworld: where lam sits in PPL (literal: App. C.3, the whole "
                        "less-preferred score; symmetric: the likelihood only); default "
                        "literal")
    r.add_argument("--label-model", default=None, choices=["advantage", "regret", "critic"],
                   help="ppl-metaworld: what labels the pairs (advantage: CPL's exact "
                        "optimal-advantage, the default; regret: Eq. 5.2 estimated; critic: "
                        "a learned critic's advantage; see data metaworld --label-model)")
    r.add_argument("--lam", type=finite_float, default=None,
                   help="ppl-metaworld: the asymmetric regulariser lam of CPL(lambda) and "
                        "PPL(lambda) (default 0.5, Table C.3)")

    from distalign.experiments.sweep import add_sweep_parser

    add_sweep_parser(sub)
    from distalign.label.cli import add_label_parser

    add_label_parser(sub)
    sub.add_parser("list", help="list algorithms, studies and presets")
    st = sub.add_parser("status", help="where run directories stand: running or stopped, "
                        "parts finished, each checkpoint's step and latest scores",
                        description="Report what made each OUT, whether its run is alive, how "
                        "many study parts are finished and, per checkpoint, the steps taken and "
                        "the latest training and evaluation scores. Reads only; a stopped run "
                        "resumes when its command is rerun into the same OUT.")
    st.add_argument("dirs", nargs="+", metavar="OUT", type=Path, help="a run directory")
    st.add_argument("--evals", action="store_true",
                    help="also print each checkpoint's evaluations so far (step: score; the "
                    "mean over a batched run's seeds, or the success rate)")
    return parser


def cmd_fit(args: argparse.Namespace) -> int:
    from distalign.api.runs import run_fit

    labeler = None
    if args.labeler is not None or args.label_rule is not None:
        labeler = {"scorer": args.labeler or "regret", "kind": args.label_rule or
                   "deterministic"}
    res = run_fit(args.algo, args.data, args.out, seed=args.seed,
                  overrides=config_overrides(args), labeler=labeler, overwrite=args.overwrite)
    print(res["table_md"], end="")
    return 0


def _teacher(items: list[str], flag: str = "--teacher") -> dict:
    """``--teacher KEY=VALUE`` pairs, checked against TeacherConfig (one line each)."""
    from distalign.preference.teacher import TeacherConfig

    teacher = parse_pairs(items, flag)
    fields = set(TeacherConfig.__dataclass_fields__)
    unknown = sorted(set(teacher) - fields)
    require(not unknown, f"unknown teacher parameter {(unknown or [''])[0]!r}; choose "
                         f"from {', '.join(sorted(fields))}")
    try:
        TeacherConfig(**teacher)
    except TypeError as e:
        raise UserError(f"bad --teacher value: {e}") from None
    return teacher


def cmd_online(args: argparse.Namespace) -> int:
    from distalign.api.runs import run_online

    labels = {k: getattr(args, k) for k in ("label_server", "label_token", "label_timeout",
                                             "clips") if hasattr(args, k)}
    res = run_online(args.online_algo, args.task, args.steps, args.out, seed=args.seed,
                     teacher=_teacher(args.teacher), overrides=config_overrides(args),
                     checkpoint=args.checkpoint, overwrite=args.overwrite,
                     eval_episodes=args.eval_episodes, **labels)
    print(res["table_md"], end="")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from distalign.api.runs import run_eval

    res = run_eval(args.model, args.env, args.episodes, seed=args.seed,
                   env_kwargs=parse_pairs(args.env_arg, "--env-arg") or None,
                   video=args.video)
    print(res["table_md"], end="")
    if res.get("videos"):
        print(f"wrote {len(res['videos'])} video(s) into {args.video}/")
    return 0


def cmd_lsvi(args: argparse.Namespace) -> int:
    import numpy as np

    from distalign.envs.finite import make_mdp, optimal_values
    from distalign.experiments.sflsvi_regret import loglog_slope
    from distalign.io import write_config, write_csv, write_json
    from distalign.lsvi import LSVIConfig, run_learner
    from distalign.lsvi.runner import check_run
    from distalign.rundir import RunDir

    require(args.episodes >= 1, f"--episodes must be >= 1, got {args.episodes}")
    require(args.horizon >= 1, f"--horizon must be >= 1, got {args.horizon}")
    cfg = LSVIConfig(algo=args.algo, **config_overrides(args))
    mdp_kwargs = parse_pairs(args.mdp_arg, "--mdp-arg")
    mdp = make_mdp(args.mdp, args.horizon, np.random.default_rng(args.mdp_seed), **mdp_kwargs)
    check_run(mdp, cfg, args.episodes, args.seed, {"metrics rows": 500 * args.episodes})
    out = Path(args.out)
    record = {"command": "lsvi", "mdp": args.mdp, "horizon": args.horizon,
              "mdp_kwargs": mdp_kwargs, "mdp_seed": args.mdp_seed, "episodes": args.episodes,
              "seed": args.seed, "learner": cfg.to_dict(), "mdp_info": mdp.info}
    with RunDir(out, "lsvi", record, overwrite=args.overwrite):
        write_config(out, record)
        r = run_learner(mdp, cfg, args.episodes, args.seed)
        cum = np.cumsum(r["regret"])
        write_csv(out / "metrics.csv", [{"episode": k + 1, "regret": r["regret"][k],
                                         "cum_regret": cum[k], "return": r["return"][k]}
                                        for k in range(args.episodes)])
        results = {"algo": cfg.algo, "mdp": args.mdp, "episodes": args.episodes,
                   "v_star": float(optimal_values(mdp)[1][0] @ mdp.init),
                   "cum_regret": float(cum[-1]), "loglog_slope": loglog_slope(cum),
                   "seconds": r["seconds"], "episodes_per_second": args.episodes / r["seconds"],
                   **{k: v for k, v in r.items() if k.startswith("moment_vectors")}}
        write_json(out / "results.json", results)
        print(one_row_table(out, ("learner", "MDP", "K", "Reg(K)", "log-log slope",
                                  "episodes/s"),
                            (cfg.algo, args.mdp, args.episodes, f"{cum[-1]:.2f}",
                             f"{results['loglog_slope']:.2f}",
                             f"{results['episodes_per_second']:.0f}")), end="")
        return 0


def cmd_data(args: argparse.Namespace) -> int:
    from distalign.experiments.metaworld_data import generate
    from distalign.rundir import RunDir

    require(args.source == "metaworld", f"unknown dataset source {args.source!r}; "
                                        "choose from metaworld")
    require(args.workers is None or args.workers >= 1, "--workers must be >= 1")
    require(args.calibrate_episodes >= 1, "--calibrate-episodes must be >= 1")
    given = {k: v for k, v in (("p20", args.sigma_p20), ("p50", args.sigma_p50))
             if v is not None}
    for name, v in given.items():
        require(v > 0, f"--sigma-{name} must be > 0, got {v}")
    # what the dataset depends on (not --workers / --quiet), for the run record
    record = {"source": args.source, "task": args.task, "kind": args.kind,
              "pairing": args.pairing, "segments": args.segments, "labels": args.labels,
              "sigmas": given, "calibrate_episodes": args.calibrate_episodes,
              "segments_per_episode": args.segments_per_episode, "behaviour": args.behaviour,
              "seed": args.seed}
    regret = {k: v for k, v in (("horizon", args.regret_horizon), ("gamma", args.regret_gamma),
                                ("stride", args.regret_stride)) if v is not None}
    critic = {} if args.critic_steps is None else {"steps": args.critic_steps}
    require(args.label_model != "advantage" or not (regret or critic),
            "--regret-* and --critic-* options need --label-model regret or critic")
    require(args.label_model == "critic" or not critic,
            "--critic-steps needs --label-model critic")
    if args.label_model != "advantage":  # absent at the default: older runs still resume
        record.update(label_model=args.label_model, regret=regret, critic=critic)
    with RunDir(args.out, f"data {args.source}", record, overwrite=args.overwrite):
        res = generate(args.task, args.kind, args.pairing, args.segments, args.out,
                       seed=args.seed, sigmas=given or None,
                       calibrate_episodes=args.calibrate_episodes, labels=args.labels,
                       segments_per_episode=args.segments_per_episode, workers=args.workers,
                       quiet=args.quiet, behaviour=args.behaviour,
                       label_model=args.label_model, regret=regret or None,
                       critic=critic or None)
    print(f"wrote {args.out}/dataset.npz: {res['segments']} segments from {res['episodes']} "
          f"episodes (success {res['episode_success_rate']:.2f}), "
          f"{res['env_steps_per_second_per_worker']:.0f} env steps/s per worker, "
          f"{res['wall_seconds']:.0f} s")
    if "labels" in res:
        rep = res["labels"]
        print(f"{args.label_model} labels; pair agreement: " + ", ".join(
            f"{k} {v:.3f}" for k, v in rep["agreement"].items())
              + f"; regret standard error {rep['regret_se_mean']:.3g} (regret sums' std "
              f"{rep['regret_sum_std']:.3g})")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    require(args.study in STUDIES,
            f"unknown study {args.study!r}; choose from {', '.join(STUDIES)}")
    require(args.workers is None or args.workers >= 1, "--workers must be >= 1")
    fn, _ = _study(args.study)
    overrides: dict = {}
    if args.protocol is not None or args.games is not None:
        require(args.study in ATARI_STUDIES,
                f"--protocol and --games apply to {', '.join(ATARI_STUDIES)}, not {args.study}")
        games = None
        if args.games is not None:
            games = "all" if args.games == "all" else [g for g in args.games.split(",") if g]
            require(games == "all" or len(games) >= 1, "--games needs at least one game")
        overrides.update(protocol=args.protocol, games=games)
    if args.teacher:
        require(args.study == "ppl-online", f"--teacher applies to ppl-online, not {args.study}")
        overrides["teacher"] = _teacher(args.teacher)
    if args.contrast is not None or args.lam is not None or args.label_model is not None:
        require(args.study == "ppl-metaworld",
                f"--contrast, --lam and --label-model apply to ppl-metaworld, not {args.study}")
        require(args.lam is None or args.lam >= 0, f"--lam must be >= 0, got {args.lam}")
        overrides.update({k: v for k, v in (("contrast", args.contrast), ("lam", args.lam),
                                            ("label_model", args.label_model))
                          if v is not None})
    if args.tasks is not None:
        require(args.study in TASK_STUDIES,
                f"--tasks applies to {', '.join(TASK_STUDIES)}, not {args.study}")
        from distalign.envs.metaworld_env import resolve_task

        tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
        require(len(tasks) >= 1, "--tasks needs at least one task")
        # an unknown task is one error line, before anything runs
        require(len({resolve_task(t) for t in tasks}) == len(tasks), "--tasks names a task twice")
        overrides["tasks"] = tasks
    if args.kinds is not None:
        require(args.study == "ppl-metaworld",
                f"--kinds applies to ppl-metaworld, not {args.study}")
        from distalign.experiments.metaworld_data import KINDS

        kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
        require(len(kinds) >= 1, "--kinds needs at least one kind")
        for k in kinds:
            require(k in KINDS, f"unknown dataset kind {k!r}; choose from {', '.join(KINDS)}")
        require(len(set(kinds)) == len(kinds), "--kinds names a kind twice")
        overrides["kinds"] = kinds
    extra = {"overrides": overrides} if overrides else {}
    from distalign.rundir import RunDir

    t0 = time.perf_counter()
    record = {"study": args.study, "preset": args.preset, **extra}
    with RunDir(args.out, f"reproduce {args.study}", record, overwrite=args.overwrite):
        results = fn(args.preset, args.out, quiet=args.quiet, workers=args.workers, **extra)
    print(results["table_md"], end="")
    print(f"\nwrote {args.out}/ (results.json, table.md, metrics.csv, config.json, PNGs) "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from distalign.api.status import format_status, run_status

    reports = [run_status(d) for d in args.dirs]  # every OUT checked before any is printed
    print("\n".join(format_status(r, evals=args.evals) for r in reports), end="")
    return 0


def cmd_list(_: argparse.Namespace) -> int:
    from distalign.distributional.config import ALGORITHMS, PRESETS
    from distalign.lsvi.config import ALGORITHMS as LSVI_ALGORITHMS

    print("algorithms (distalign train):")
    for name, a in ALGORITHMS.items():
        print(f"  {name:16s} {a.summary}")
    print("learners (distalign lsvi):")
    for name, text in LSVI_ALGORITHMS.items():
        print(f"  {name:16s} {text}")
    print("studies (distalign reproduce STUDY --preset P):")
    for name, (_, _, text) in STUDIES.items():
        print(f"  {name:19s} {text}; presets: {', '.join(_study(name)[1])}")
    print("train presets (--preset): " + ", ".join(PRESETS))
    print("environments: nchain, LunarLander-v3, minatar:<asterix|breakout|freeway|seaquest|"
          "space_invaders>, atari:<Game>:<noops|sticky> (55 games of Table A.2), or any "
          "gymnasium id with a discrete action space")
    print("MDPs (distalign lsvi --mdp): " + ", ".join(MDPS))
    from distalign.api.preference import FIT_ALGOS

    print("offline preference learners (distalign fit --algo): " + ", ".join(FIT_ALGOS))
    print("online preference learners (distalign online): ppl, pebble")
    print("Python classes (from distalign import ...): PQR, QRDQN, DLTV, PDLTV, IQN; BC, SFT, "
          "CPL, DPO, PPL, PIQL, OnlinePPL, PEBBLE; SFLSVI, LSVIUCB, UCBVI; evaluate, load")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from distalign.experiments.sweep import cmd_sweep
    from distalign.label.cli import cmd_label

    commands = {"train": cmd_train, "fit": cmd_fit, "online": cmd_online, "eval": cmd_eval,
                "lsvi": cmd_lsvi, "data": cmd_data, "reproduce": cmd_reproduce,
                "sweep": cmd_sweep, "list": cmd_list, "label": cmd_label,
                "status": cmd_status}
    return run_command(commands[args.command], args)


if __name__ == "__main__":
    sys.exit(main())
