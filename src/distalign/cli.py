"""The ``distalign`` command.

``train`` runs one chapter-3 learner on one environment; ``lsvi`` runs one chapter-4 learner on
an exact episodic MDP; ``reproduce`` runs a study of the dissertation; ``sweep`` runs a grid of
``train`` runs on Ray (local or a cluster); ``list`` shows what exists. The ``train`` /
``lsvi`` options are generated from ``AgentConfig`` / ``LSVIConfig``
(their help texts are the field docs), so the CLI and the library cannot drift apart.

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
import dataclasses
import json
import sys
import time
import typing
from pathlib import Path

from distalign import __version__
from distalign.errors import UserError, require
from distalign.validation import ALLOW_INF, SEED_HELP, finite_float, float_or_inf, seed_arg

# study name -> (module under distalign.experiments, function, what it reproduces)
STUDIES = {
    "nchain": ("nchain", "run_nchain",
               "Table 3.1, Fig. 3.5, Fig. 3.6: N-Chain optimal-action counts and densities"),
    "nchain-sensitivity": ("nchain", "run_sensitivity",
                           "Fig. 3.7: W2 to the ground truth over the c / Delta_0 grid"),
    "sketch-table": ("sketch_table", "run_sketch_table",
                     "Fig. 4.1: Bellman closedness / unbiasedness of each sketch, computed"),
    "sflsvi-regret": ("sflsvi_regret", "run_sflsvi_regret",
                      "Thm 4.5.5: exact regret of SF-LSVI and baselines, bonus sweep"),
    "moment-tracking": ("moment_tracking", "run_moment_tracking",
                        "Sec. 4.4: moment estimates vs exact moments; quantile/categorical DP; "
                        "density reconstruction"),
    "ppl-tabular": ("ppl_tabular", "run_ppl_tabular",
                    "Table 5.2 shape on exact MaxEnt MDPs: BC, SFT, CPL, DPO, PPL, PPL-det"),
    "ppl-online": ("ppl_online", "run_ppl_online",
                   "Fig. 5.6, C.11-C.13: online PPL vs PEBBLE on MetaWorld, query and look-ahead "
                   "ablations"),
    "ppl-metaworld": ("ppl_metaworld", "run_ppl_metaworld",
                      "Table 5.2 / Fig. 5.5 on generated MetaWorld data: SFT, CPL, PPL, "
                      "PPL-det, P-IQL"),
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
MAX_THREADS = 1024  # --threads: beyond any machine's cores (torch takes a C int)


def _study(name: str):
    import importlib

    module, fn, _ = STUDIES[name]
    mod = importlib.import_module(f"distalign.experiments.{module}")
    # a module holding several studies keeps their presets in STUDY_PRESETS[name]
    presets = getattr(mod, "STUDY_PRESETS", {}).get(name) or mod.PRESETS
    return getattr(mod, fn), presets


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message and exit status 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"distalign: error: {message} (see {self.prog} --help)\n")


def _field_type(f: dataclasses.Field):
    """argparse type of an ``AgentConfig`` field (annotations are strings under
    ``from __future__ import annotations``)."""
    t = str(f.type)
    if "tuple" in t:
        def parse_tuple(s: str) -> tuple[int, ...]:
            try:
                return tuple(int(x) for x in s.split(",") if x.strip())
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"expected comma-separated ints, got {s!r}") from None
        return parse_tuple
    if t == "bool":
        def parse_bool(s: str) -> bool:
            if s.lower() in ("1", "true", "yes", "on"):
                return True
            if s.lower() in ("0", "false", "no", "off"):
                return False
            raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")
        return parse_bool
    if t == "float":  # inf and nan are no settings, except where a field says inf means one
        return float_or_inf if f.metadata.get(ALLOW_INF) else finite_float
    return {"int": int, "str": str}.get(t, str)


def _add_config_options(p: argparse.ArgumentParser, cls, title: str) -> None:
    """One option per field of a config dataclass (except ``algo``), help from its metadata."""
    g = p.add_argument_group(title)
    for f in dataclasses.fields(cls):
        if f.name == "algo":
            continue
        default = f.default
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        g.add_argument(f"--{f.name.replace('_', '-')}", dest=f"cfg_{f.name}", default=None,
                       type=_field_type(f), metavar=f.name.upper(),
                       help=f"{f.metadata.get('help', '')} (default {shown})")


def _add_agent_options(p: argparse.ArgumentParser) -> None:
    from distalign.distributional.config import AgentConfig

    _add_config_options(p, AgentConfig,
                        "learner hyperparameters (default: the preset, then Table A.1)")


def build_parser() -> argparse.ArgumentParser:
    from distalign.distributional.config import ALGORITHMS, PRESETS
    from distalign.rundir import add_out_arguments

    parser = _Parser(prog="distalign", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"distalign {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser("train", help="train one learner on one environment",
                       description="Train one run and write config.json, metrics.csv, "
                                   "results.json and table.md into --out.")
    t.add_argument("--algo", required=True, help="algorithm: " + ", ".join(ALGORITHMS))
    t.add_argument("--env", required=True,
                   help="nchain, LunarLander-v3, minatar:<game>, atari:<Game>:<noops|sticky> "
                        "or any registered gymnasium id with a discrete action space")
    t.add_argument("--steps", type=int, required=True, help="agent steps to train")
    t.add_argument("--seed", type=seed_arg, default=0,
                   help=f"random seed, {SEED_HELP} (default 0)")
    add_out_arguments(t)
    t.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="hyperparameter preset (Table A.1 column); default: the "
                        "environment's (atari for atari:, minatar for minatar:, lunarlander "
                        "for LunarLander-v3), the N-Chain column otherwise")
    t.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="environment keyword argument, VALUE parsed as JSON "
                        "(e.g. right_modes=[8,10]); repeatable")
    t.add_argument("--eval-interval", type=int, default=0,
                   help="agent steps between evaluation rounds (0: only at the end)")
    t.add_argument("--eval-episodes", type=int, default=10,
                   help="episodes per evaluation round, epsilon_eval-greedy (default 10)")
    t.add_argument("--checkpoint-interval", type=int, default=0,
                   help="save a resumable checkpoint every this many steps (0: never); a "
                        "rerun with the same --out resumes from it")
    t.add_argument("--no-checkpoint-replay", action="store_true",
                   help="leave the replay buffer out of checkpoints (Atari's 1M transitions "
                        "are GBs); a resumed run then says so, starts with an empty buffer "
                        "and refills start_steps transitions before learning again")
    t.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (default 1: the models are small and extra "
                        f"threads mostly spin; raise it for big networks; at most {MAX_THREADS})")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_agent_options(t)

    from distalign.lsvi.config import ALGORITHMS as LSVI_ALGORITHMS
    from distalign.lsvi.config import LSVIConfig

    v = sub.add_parser("lsvi", help="run one chapter-4 learner on an exact episodic MDP",
                       description="Play K episodes and write the exact regret (config.json, "
                                   "metrics.csv, results.json, table.md) into --out.")
    v.add_argument("--algo", required=True, help="learner: " + ", ".join(LSVI_ALGORITHMS))
    v.add_argument("--mdp", required=True,
                   help="riverswim, random, linear or hard-linear")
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
    _add_config_options(v, LSVIConfig, "learner hyperparameters")

    d = sub.add_parser("data", help="generate a dataset (data metaworld ...)",
                       description="Generate an offline preference dataset with exact policy "
                                   "labels: OUT/dataset.npz, OUT/results.json, OUT/config.json")
    d.add_argument("source", help="dataset source: metaworld")
    d.add_argument("--task", required=True, help="bin-picking, button-press, door-open, "
                                                 "drawer-open, plate-slide or sweep-into")
    d.add_argument("--kind", default="homogeneous", help="homogeneous or heterogeneous")
    d.add_argument("--pairing", default="dense", help="dense (pairs on the fly) or sparse")
    d.add_argument("--segments", type=int, required=True, help="number of 64-step segments")
    d.add_argument("--labels", default="deterministic",
                   help="sparse labels: deterministic, bt-soft or bt-sample")
    d.add_argument("--sigma-p20", type=finite_float, default=None,
                   help="parameter (bias or noise) of the ~20%%-success behaviour "
                        "(default: calibrate)")
    d.add_argument("--sigma-p50", type=finite_float, default=None,
                   help="parameter of the ~50%%-success behaviour (default: calibrate)")
    d.add_argument("--calibrate-episodes", type=int, default=20,
                   help="episodes per calibration evaluation (default 20)")
    d.add_argument("--segments-per-episode", type=int, default=4)
    d.add_argument("--behaviour", default="goal-biased",
                   help="goal-biased (the expert aims at object/goal positions displaced by "
                        "up to b metres, a fixed function of the goal, noise 0.3; default), "
                        "biased (the same with a random per-episode displacement) or noisy "
                        "(expert mean, noise sigma); --sigma-p20/--sigma-p50 then give b or "
                        "sigma")
    d.add_argument("--seed", type=seed_arg, default=0, help=f"random seed, {SEED_HELP}")
    add_out_arguments(d)
    d.add_argument("--workers", type=int, default=None)
    d.add_argument("--quiet", action="store_true")

    r = sub.add_parser("reproduce", help="reproduce a study of the dissertation",
                       description="Studies: " + "; ".join(f"{k}: {v[2]}"
                                                            for k, v in STUDIES.items()))
    r.add_argument("study", help="study name: " + ", ".join(STUDIES))
    r.add_argument("--preset", default="quick",
                   help="smoke (seconds), quick (minutes on 2 cores) or paper (default quick)")
    add_out_arguments(r)
    r.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: min(2, CPU count))")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--protocol", default=None,
                   help="atari: noops (30 no-op starts, DQN-Zoo) or sticky (p = 0.25, "
                        "Dopamine); default: the preset's (noops)")
    r.add_argument("--games", default=None,
                   help="atari, pong-schedules: comma-separated games (e.g. Pong,Breakout) or "
                        "'all' for the 55 of Table A.2; default: the preset's")
    r.add_argument("--teacher", action="append", default=[], metavar="KEY=VALUE",
                   help="ppl-online: the scripted teacher's B-Pref parameters (beta, gamma, "
                        "eps_mistake, skip, equal), e.g. --teacher beta=1 --teacher "
                        "eps_mistake=0.1; default: the oracle teacher")

    from distalign.experiments.sweep import add_sweep_parser

    add_sweep_parser(sub)
    sub.add_parser("list", help="list algorithms, studies and presets")
    return parser


def _parse_env_args(items: list[str], flag: str = "--env-arg") -> dict:
    out = {}
    for item in items:
        require("=" in item, f"{flag} expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from distalign.distributional.config import PRESETS, AgentConfig
    from distalign.distributional.trainer import eval_seed, evaluate, preflight_train, train
    from distalign.envs.make import NCHAIN_NAMES, default_preset
    from distalign.integrity import config_hash
    from distalign.io import read_json, write_config, write_csv, write_json
    from distalign.rundir import RunDir

    require(args.steps >= 1, f"--steps must be >= 1, got {args.steps}")
    require(1 <= args.threads <= MAX_THREADS,
            f"--threads must be in 1..{MAX_THREADS}, got {args.threads}")
    import torch

    torch.set_num_threads(args.threads)
    require(args.eval_episodes >= 1, "--eval-episodes must be >= 1")
    require(args.eval_interval >= 0 and args.checkpoint_interval >= 0,
            "--eval-interval and --checkpoint-interval must be >= 0")
    preset = args.preset or default_preset(args.env)
    values = dict(PRESETS[preset])
    for key, value in vars(args).items():
        if key.startswith("cfg_") and value is not None:
            values[key[4:]] = value
    cfg = AgentConfig(algo=args.algo, **values)
    env_kwargs = _parse_env_args(args.env_arg)
    if args.env in NCHAIN_NAMES and isinstance(env_kwargs.get("right_modes"), list):
        env_kwargs["right_modes"] = tuple(env_kwargs["right_modes"])  # else NChainSpec refuses
    out: Path = args.out
    record = {"command": "train", "algo": args.algo, "env": args.env, "steps": args.steps,
              "seed": args.seed, "preset": preset, "env_kwargs": env_kwargs,
              "agent": cfg.to_dict()}
    # environment options, seeds, batch vs replay and the memory estimate, before --out exists
    preflight_train([cfg], args.env, [args.seed], args.steps, [env_kwargs],
                    checkpoint=args.checkpoint_interval > 0,
                    checkpoint_replay=not args.no_checkpoint_replay)
    with RunDir(out, "train", record, overwrite=args.overwrite):
        ckpt = out / "checkpoint.pt" if args.checkpoint_interval else None
        if ckpt is not None and ckpt.exists():
            prev = read_json(out / "config.json") if (out / "config.json").exists() else {}
            same = {k: prev.get(k) for k in record} == json.loads(json.dumps(record))
            require(same, f"{out} holds a checkpoint of a different run; use another --out")
        write_config(out, record)
        t0 = time.perf_counter()
        agent, log = train([cfg], args.env, [args.seed], args.steps, [env_kwargs],
                           eval_interval=args.eval_interval, eval_episodes=args.eval_episodes,
                           progress=not args.quiet, label=f"{args.algo} on {args.env}",
                           checkpoint=ckpt, checkpoint_interval=args.checkpoint_interval,
                           checkpoint_replay=not args.no_checkpoint_replay,
                           config_hash=config_hash(record))
        wall = time.perf_counter() - t0
        final = log.evals[-1][1][0] if log.evals else float(
            evaluate(agent, args.env, [eval_seed(args.seed)], [env_kwargs], args.eval_episodes)[0])
        rows = [{"step": s, "loss": v} for s, v in log.losses]
        rows += [{"step": s, "episode_return": ret} for s, ret in log.episodes[0]]
        rows += [{"step": s, "eval_return": v[0]} for s, v in log.evals]
        rows.sort(key=lambda r: r["step"])
        write_csv(out / "metrics.csv", rows, ["step", "loss", "episode_return", "eval_return"])
        returns = [ret for _, ret in log.episodes[0]]
        results = {"algo": args.algo, "env": args.env, "steps": args.steps, "seed": args.seed,
                   "final_eval_return": final, "eval_episodes": args.eval_episodes,
                   "best_eval_return": max([v[0] for _, v in log.evals], default=final),
                   "train_episodes": len(returns),
                   "last10_train_return": sum(returns[-10:]) / max(1, len(returns[-10:])),
                   "wall_seconds": wall, "agent_steps_per_second": args.steps / max(log.seconds,
                                                                                     1e-9)}
        write_json(out / "results.json", results)
        return _one_row_table(out, ("algo", "env", "steps", "final eval return",
                                    "best eval return", "steps/s"),
                              (args.algo, args.env, args.steps, f"{final:.2f}",
                               f"{results['best_eval_return']:.2f}",
                               f"{results['agent_steps_per_second']:.0f}"))


def _one_row_table(out: Path, header: tuple, row: tuple) -> int:
    """``table.md`` of a single run (printed too); returns the exit status 0."""
    from distalign.io import write_text

    table = ("| " + " | ".join(header) + " |\n|" + "---|" * len(header) + "\n| "
             + " | ".join(map(str, row)) + " |\n")
    write_text(Path(out) / "table.md", table)
    print(table, end="")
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
    overrides = {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg_") and v is not None}
    cfg = LSVIConfig(algo=args.algo, **overrides)
    mdp_kwargs = _parse_env_args(args.mdp_arg, "--mdp-arg")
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
        return _one_row_table(out, ("learner", "MDP", "K", "Reg(K)", "log-log slope", "episodes/s"),
                              (cfg.algo, args.mdp, args.episodes, f"{cum[-1]:.2f}",
                               f"{results['loglog_slope']:.2f}",
                               f"{results['episodes_per_second']:.0f}"))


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
    with RunDir(args.out, f"data {args.source}", record, overwrite=args.overwrite):
        res = generate(args.task, args.kind, args.pairing, args.segments, args.out,
                       seed=args.seed, sigmas=given or None,
                       calibrate_episodes=args.calibrate_episodes, labels=args.labels,
                       segments_per_episode=args.segments_per_episode, workers=args.workers,
                       quiet=args.quiet, behaviour=args.behaviour)
    print(f"wrote {args.out}/dataset.npz: {res['segments']} segments from {res['episodes']} "
          f"episodes (success {res['episode_success_rate']:.2f}), "
          f"{res['env_steps_per_second_per_worker']:.0f} env steps/s per worker, "
          f"{res['wall_seconds']:.0f} s")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    require(args.study in STUDIES,
            f"unknown study {args.study!r}; choose from {', '.join(STUDIES)}")
    require(args.workers is None or args.workers >= 1, "--workers must be >= 1")
    fn, _ = _study(args.study)
    extra = {}
    if args.protocol is not None or args.games is not None:
        require(args.study in ATARI_STUDIES,
                f"--protocol and --games apply to {', '.join(ATARI_STUDIES)}, not {args.study}")
        games = None
        if args.games is not None:
            games = "all" if args.games == "all" else [g for g in args.games.split(",") if g]
            require(games == "all" or len(games) >= 1, "--games needs at least one game")
        extra = {"overrides": {"protocol": args.protocol, "games": games}}
    if args.teacher:
        require(args.study == "ppl-online", f"--teacher applies to ppl-online, not {args.study}")
        from distalign.preference.teacher import TeacherConfig

        teacher = _parse_env_args(args.teacher, "--teacher")
        fields = set(TeacherConfig.__dataclass_fields__)
        unknown = sorted(set(teacher) - fields)
        require(not unknown, f"unknown teacher parameter {(unknown or [''])[0]!r}; choose "
                             f"from {', '.join(sorted(fields))}")
        try:
            TeacherConfig(**teacher)
        except TypeError as e:
            raise UserError(f"bad --teacher value: {e}") from None
        extra = {"overrides": {"teacher": teacher}}
    from distalign.rundir import RunDir

    t0 = time.perf_counter()
    record = {"study": args.study, "preset": args.preset, **extra}
    with RunDir(args.out, f"reproduce {args.study}", record, overwrite=args.overwrite):
        results = fn(args.preset, args.out, quiet=args.quiet, workers=args.workers, **extra)
    print(results["table_md"], end="")
    print(f"\nwrote {args.out}/ (results.json, table.md, metrics.csv, config.json, PNGs) "
          f"in {time.perf_counter() - t0:.0f} s")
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
    print("MDPs (distalign lsvi --mdp): riverswim, random, linear, hard-linear")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        from distalign.experiments.sweep import cmd_sweep

        return {"train": cmd_train, "lsvi": cmd_lsvi, "data": cmd_data,
                "reproduce": cmd_reproduce, "sweep": cmd_sweep,
                "list": cmd_list}[args.command](args)
    except UserError as e:
        print(f"distalign: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("distalign: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.: not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as e:  # last resort: a fault no writer turned into an OutputError
        where = f"{e.filename}: " if e.filename is not None else ""
        print(f"distalign: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
