"""The sweep engine: grid validation and expansion, a real Ray sweep, resume, failures.

Ray starts once for the module (``ray_local``); the pure tests before it never need it.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import sys

import pytest

from distalign.cli import _Parser, build_parser
from distalign.errors import UserError
from distalign.experiments.sweep import (
    RAY_MISSING,
    Grid,
    add_sweep_parser,
    cmd_sweep,
    expand,
    is_finished,
    load_grid,
    run_sweep,
    run_trial,
)

TABLE_A1 = {"algos": ["qrdqn", "pqr", "dltv"], "envs": ["LunarLander-v3"], "seeds": [0, 1, 2],
            "steps": 100000, "preset": "lunarlander",
            "train_args": {"eval_interval": 10000, "eval_episodes": 10,
                           "checkpoint_interval": 10000},
            "grid": {"pqr": {"delta0": [5e4, 5e5]}, "dltv": {"c": [1, 50]},
                     "*": {"lr": [1e-3]}}}

# Tiny real sweep: 300 steps < start_steps, so each trial is ~0.1 s of work after imports.
NCHAIN = {"algos": ["qrdqn", "pqr", "dltv"], "envs": ["nchain"], "seeds": [0, 1], "steps": 300,
          "preset": "nchain", "train_args": {"eval_episodes": 2},
          # a valid config that does not fit the environment: only running the trial can
          # tell, so the dltv trials fail at run time while the grid itself is valid
          "grid": {"dltv": {"torso": ["nature"]}}}
SAFE = re.compile(r"^[A-Za-z0-9._=+-]+$")


def _sweep_parser():
    parser = _Parser(prog="distalign")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    add_sweep_parser(sub)
    return parser


# ---------------------------------------------------------------- expansion


def test_expansion_multiplies_only_each_algorithms_own_keys(tmp_path):
    trials = expand(Grid.from_dict(TABLE_A1), tmp_path)
    by_algo = {a: [t for t in trials if t.algo == a] for a in TABLE_A1["algos"]}
    assert len(trials) == 3 + 6 + 6
    assert {len(v) for v in by_algo.values()} == {3, 6}
    assert all(set(t.hyperparameters) == {"lr"} for t in by_algo["qrdqn"])
    assert all(set(t.hyperparameters) == {"lr", "delta0"} for t in by_algo["pqr"])
    assert all(set(t.hyperparameters) == {"lr", "c"} for t in by_algo["dltv"])
    assert {t.hyperparameters["delta0"] for t in by_algo["pqr"]} == {5e4, 5e5}
    # an algorithm's own entry overrides "*" for the same field
    g = Grid.from_dict({**TABLE_A1, "grid": {"*": {"lr": [1e-3]}, "pqr": {"lr": [1e-4, 2e-4]}}})
    assert sorted(t.hyperparameters["lr"] for t in expand(g) if t.algo == "pqr") == (
        [1e-4] * 3 + [2e-4] * 3)


def test_ids_are_stable_unique_readable_and_file_name_safe(tmp_path):
    grid = Grid.from_dict({**TABLE_A1, "envs": ["LunarLander-v3", "distalign/NChain-v0"]})
    trials = expand(grid, tmp_path)
    ids = [t.id for t in trials]
    assert len(set(ids)) == len(ids) == 30
    assert all(SAFE.match(i) for i in ids)
    # stable: same grid (also after a JSON round trip) -> same ids; pinned across versions
    assert [t.id for t in expand(Grid.from_dict(grid.to_dict()), tmp_path)] == ids
    assert "qrdqn_LunarLander-v3_s0_lr=0.001_260a3e6c" in ids
    assert "pqr_LunarLander-v3_s2_delta0=500000_lr=0.001_4a1424ab" in ids
    # a trial's id depends on the trial only, not on the rest of the grid ...
    sub = Grid.from_dict({**TABLE_A1, "algos": ["qrdqn"], "seeds": [0], "grid": {
        "*": {"lr": [1e-3]}}})
    assert expand(sub)[0].id == "qrdqn_LunarLander-v3_s0_lr=0.001_260a3e6c"
    # ... but on everything that defines what it computes
    longer = Grid.from_dict({**TABLE_A1, "steps": 200000})
    assert not set(t.id for t in expand(longer)) & set(ids)
    # options that do not change the result keep the id (a rerun resumes the same dirs)
    faster = Grid.from_dict({**TABLE_A1, "train_args": {**TABLE_A1["train_args"],
                                                        "threads": 4,
                                                        "checkpoint_interval": 500}})
    assert [t.id for t in expand(faster)] == [t.id for t in expand(Grid.from_dict(TABLE_A1))]


def test_a_negative_value_stays_a_value(tmp_path, monkeypatch):
    # No AgentConfig field admits a negative value today (the grid refuses c = -1), but the
    # argv writer must never let one be read as an option: "--c=-1", not "--c -1".
    monkeypatch.setattr(Grid, "_check_resolvable", lambda self: None)
    grid = Grid.from_dict({**TABLE_A1, "algos": ["qrdqn"], "grid": {"qrdqn": {"c": [-1]}}})
    qr = expand(grid, tmp_path)[0]
    assert "--c=-1" in qr.argv
    assert build_parser().parse_args(qr.argv).cfg_c == -1


def test_argv_is_a_valid_train_command(tmp_path):
    grid = Grid.from_dict({**TABLE_A1, "grid": {**TABLE_A1["grid"],
                                                "qrdqn": {"hidden": [[32, 32]], "c": [5]}},
                           "train_args": {**TABLE_A1["train_args"],
                                          "env_args": {"right_modes": [8, 10]}}})
    parser = build_parser()
    for t in expand(grid, tmp_path, device="cuda"):
        assert t.argv[0] == "train"
        args = parser.parse_args(t.argv)
        assert (args.algo, args.env, args.seed, args.steps) == (t.algo, t.env, t.seed, 100000)
        assert args.out == tmp_path / "trials" / t.id == t.out
        assert args.quiet and args.preset == "lunarlander"
        assert (args.eval_interval, args.eval_episodes, args.checkpoint_interval) == (
            10000, 10, 10000)
        assert args.env_arg == ["right_modes=[8, 10]"]
        assert args.cfg_device == "cuda"
        assert args.cfg_lr == 1e-3
        given = {k[4:]: v for k, v in vars(args).items()
                 if k.startswith("cfg_") and v is not None}
        assert given == {**t.hyperparameters, "device": "cuda"}
    qr = expand(grid, tmp_path)[0]
    assert "--device" not in qr.argv
    assert qr.hyperparameters["hidden"] == (32, 32) and "hidden=32x32" in qr.id
    pqr = next(t for t in expand(grid, tmp_path) if t.algo == "pqr")
    i = pqr.argv.index("--delta0")
    assert pqr.argv[i + 1] == "50000"


# ---------------------------------------------------------------- validation


def _with(**changes):
    d = json.loads(json.dumps(TABLE_A1))
    for k, v in changes.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    return d


@pytest.mark.parametrize("spec, fragment", [
    (_with(foo=1), "unknown grid key 'foo'"),
    (_with(steps=None), "lacks steps"),
    (_with(algos=["qrdqn", "nope"]), "unknown algorithm 'nope'"),
    (_with(algos="qrdqn"), "algos must be a list"),
    (_with(algos=[]), "algos must not be empty"),
    (_with(envs=[]), "envs must not be empty"),
    (_with(envs=[""]), "envs must be a list of non-empty strings"),
    (_with(seeds=[]), "seeds must not be empty"),
    (_with(seeds=["0"]), "seeds must be a list of ints"),
    (_with(seeds=[0, 0]), "seeds has duplicates"),
    (_with(steps=0), "steps must be an int >= 1"),
    (_with(steps="100"), "steps must be an int >= 1"),
    (_with(preset="huge"), "unknown preset 'huge'"),
    (_with(train_args={"eval_every": 5}), "unknown train_args key 'eval_every'"),
    (_with(train_args={"eval_episodes": 0}), "train_args.eval_episodes must be an int >= 1"),
    (_with(train_args={"eval_interval": 1.5}), "train_args.eval_interval must be an int"),
    (_with(train_args={"env_args": [1]}), "env_args must be an object"),
    (_with(train_args=[]), "train_args must be an object"),
    (_with(grid={"*": {"nope": [1]}}), "unknown AgentConfig field 'nope'"),
    (_with(grid={"*": {"c": []}}), "grid.*.c: empty list"),
    (_with(grid={"*": {"c": 5}}), "expected a list of values"),
    (_with(grid={"*": {"c": ["big"]}}), "expected a finite number"),
    (_with(grid={"*": {"c": [True]}}), "expected a finite number"),
    (_with(grid={"*": {"c": [1, 1.0]}}), "duplicate values"),
    (_with(grid={"*": {"n_quantiles": [8.5]}}), "expected an int"),
    (_with(grid={"*": {"hidden": [[64, "a"]]}}), "non-empty list of ints"),
    (_with(grid={"*": {"target_action": [1]}}), "expected a string"),
    (_with(grid={"*": {"device": ["cuda"]}}), "gpus_per_trial"),
    (_with(grid={"*": {"algo": ["pqr"]}}), "use 'algos'"),
    (_with(grid={"pdltv": {"c": [1]}}), "grid key 'pdltv' is neither '*' nor one of algos"),
    (_with(grid={"nope": {"c": [1]}}), "grid key 'nope'"),
    (_with(grid={"pqr": [1]}), "grid.pqr must be an object"),
    # names and ranges are checked before any trial starts, not by each failing trial
    (_with(envs=["LunarLander-v3", "atari:Pongg:noops"]), "envs: unknown Atari game 'Pongg'"),
    (_with(envs=["atari:Pong:sticki"]), "envs: unknown Atari protocol 'sticki'"),
    (_with(envs=["atari:Pong"]), "envs: Atari needs an explicit protocol"),
    (_with(envs=["minatar:brekout"]), "envs: unknown MinAtar game 'brekout'"),
    (_with(envs=["LunarLander-v2"]), "envs: LunarLander-v2 is called LunarLander-v3"),
    (_with(envs=["NoSuchEnv-v0"]), "envs: unknown environment 'NoSuchEnv-v0'"),
    (_with(grid={"pqr": {"beta": [0.05, -1]}}),
     "grid: pqr with beta=-1.0 (preset lunarlander): beta must be > 0"),
    (_with(grid={"*": {"lr": [0.0]}}), "grid: qrdqn with lr=0.0 (preset lunarlander)"),
    ([1, 2], "must be a JSON object"),
])
def test_bad_grids_are_one_line_user_errors(spec, fragment, tmp_path):
    with pytest.raises(UserError) as exc:
        Grid.from_dict(spec)
    assert fragment in str(exc.value) and "\n" not in str(exc.value)
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(UserError) as exc:
        load_grid(path)
    assert str(exc.value).startswith(f"{path}: ") and fragment in str(exc.value)


def test_unreadable_grid_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"algos": ["pqr"],\n "envs": }')
    with pytest.raises(UserError, match=r"bad\.json: invalid JSON at line 2 column"):
        load_grid(bad)
    with pytest.raises(UserError, match="cannot read sweep grid"):
        load_grid(tmp_path / "missing.json")
    good = tmp_path / "good.json"
    good.write_text(json.dumps(TABLE_A1))
    assert load_grid(good) == Grid.from_dict(TABLE_A1)


def test_cli_dry_run_lists_trials_without_running(tmp_path, capsys):
    spec = tmp_path / "grid.json"
    spec.write_text(json.dumps(TABLE_A1))
    args = _sweep_parser().parse_args(["sweep", str(spec), "--out", str(tmp_path / "o"),
                                       "--dry-run"])
    assert cmd_sweep(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 16 and lines[-1] == "15 trials: 0 finished, 15 to run"
    assert lines[0].startswith("todo  qrdqn_LunarLander-v3_s0_lr=0.001_260a3e6c  distalign "
                               "train --algo qrdqn")
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit) as exc:
        _sweep_parser().parse_args(["sweep", str(spec)])  # --out is required
    assert exc.value.code == 2
    args = _sweep_parser().parse_args(["sweep", str(spec), "--out", str(tmp_path / "o"),
                                       "--workers", "0"])
    with pytest.raises(UserError, match="--workers must be >= 1"):
        cmd_sweep(args)


def test_run_trial_reports_the_error_line_and_never_raises(tmp_path):
    rep = run_trial(["train", "--algo", "dltv", "--env", "nchain", "--steps", "5",
                     "--out", str(tmp_path / "t"), "--quiet", "--c=-1"])
    assert rep["exit_code"] == 2 and rep["error"] == "c must be >= 0, got -1.0"
    rep = run_trial(["train", "--algo", "dltv"])  # an argparse error exits via SystemExit
    assert rep["exit_code"] == 2 and "required" in rep["error"]


def test_missing_ray_is_a_user_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(UserError) as exc:
        run_sweep(NCHAIN, tmp_path / "o", quiet=True)
    assert str(exc.value) == RAY_MISSING


# ---------------------------------------------------------------- a real sweep on Ray


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def swept(ray_local, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    return out, run_sweep(NCHAIN, out, quiet=True)


def test_sweep_collects_every_trial(swept):
    out, res = swept
    ok = [t for t in res["rows"] if t["status"] == "ok"]
    assert res["trials"] == 6 and len(res["ran"]) == 6 and res["resumed"] == []
    assert {r["algo"] for r in ok} == {"qrdqn", "pqr"} and len(ok) == 4
    for r in ok:
        trial_res = json.loads((out / "trials" / r["trial"] / "results.json").read_text())
        assert trial_res["final_eval_return"] == r["final_eval_return"]
        assert (r["algo"], r["env"], r["seed"], r["steps"]) == (
            trial_res["algo"], "nchain", trial_res["seed"], 300)
    assert json.loads((out / "results.json").read_text()) == res["rows"]
    with open(out / "metrics.csv") as f:
        csv_rows = list(csv.DictReader(f))
    assert [r["trial"] for r in csv_rows] == [r["trial"] for r in res["rows"]]
    assert load_grid(out / "sweep.json") == Grid.from_dict(NCHAIN)
    table = (out / "table.md").read_text()
    assert table == res["table_md"]
    vals = [r["final_eval_return"] for r in ok if r["algo"] == "qrdqn"]
    mean = sum(vals) / 2
    std = math.sqrt(sum((v - mean) ** 2 for v in vals))
    assert f"| qrdqn | nchain | - | 2/2 | {mean:.2f} ± {std:.2f} |" in table
    assert "| dltv | nchain | torso=nature | 0/2 | - | - |" in table


def test_a_failing_trial_is_reported_and_the_others_finish(swept):
    out, res = swept
    failed = {f["trial"]: f for f in res["failed"]}
    assert {res_id.split("_")[0] for res_id in failed} == {"dltv"} and len(failed) == 2
    for f in failed.values():
        assert f["exit_code"] == 2
        assert f["error"] == "the nature torso needs (C, H, W) observations, got shape (5,)"
        assert f["error"] in res["table_md"]
    rows = {r["trial"]: r for r in res["rows"]}
    assert all(rows[i]["status"] == "failed" and rows[i]["exit_code"] == 2 for i in failed)


def test_rerun_resumes_and_reruns_only_what_is_missing(swept, tmp_path):
    src, _ = swept
    out = tmp_path / "again"
    shutil.copytree(src / "trials", out / "trials")  # copy2 keeps the mtimes
    grid = {**NCHAIN, "algos": ["qrdqn", "pqr"], "grid": {}}  # same trials, minus dltv

    def mtimes():
        return {p.parent.name: p.stat().st_mtime_ns
                for p in (out / "trials").glob("*/results.json")}

    before = mtimes()
    res = run_sweep(grid, out, quiet=True)
    assert res["ran"] == [] and len(res["resumed"]) == 4 and res["failed"] == []
    assert mtimes() == before
    victim = res["resumed"][1]
    (out / "trials" / victim / "results.json").unlink()
    res = run_sweep(grid, out, quiet=True)
    assert res["ran"] == [victim] and len(res["resumed"]) == 3
    after = mtimes()
    assert {k: v for k, v in after.items() if k != victim} == {
        k: v for k, v in before.items() if k != victim}
    assert victim in after and "| qrdqn | nchain | - | 2/2 |" in res["table_md"]
    assert len(json.loads((out / "results.json").read_text())) == 4


def test_a_stale_config_is_not_a_finished_trial(swept, tmp_path):
    src, res = swept
    trial = next(t for t in expand(Grid.from_dict(NCHAIN), src) if t.algo == "pqr")
    assert is_finished(trial)
    cfg = json.loads((trial.out / "config.json").read_text())
    moved = expand(Grid.from_dict(NCHAIN), tmp_path)
    copy = next(t for t in moved if t.id == trial.id)
    shutil.copytree(trial.out, copy.out)
    (copy.out / "config.json").write_text(json.dumps({**cfg, "agent": {
        **cfg["agent"], "device": "cuda"}}))
    assert is_finished(copy)  # where it ran does not matter
    (copy.out / "config.json").write_text(json.dumps({**cfg, "agent": {
        **cfg["agent"], "delta0": 1.0}}))
    assert not is_finished(copy)
    (copy.out / "config.json").write_text(json.dumps({**cfg, "steps": 301}))
    assert not is_finished(copy)


def test_no_checkpoint_replay_flag_reaches_train_but_not_the_id(tmp_path):
    base = {"algos": ["qrdqn"], "envs": ["nchain"], "seeds": [0], "steps": 10}
    plain = expand(Grid.from_dict(base), tmp_path)
    flagged = expand(Grid.from_dict({**base, "train_args": {"no_checkpoint_replay": True}}),
                     tmp_path)
    assert "--no-checkpoint-replay" in flagged[0].argv
    assert "--no-checkpoint-replay" not in plain[0].argv
    assert flagged[0].id == plain[0].id  # it changes what is saved, not what is computed
    args = build_parser().parse_args(flagged[0].argv)
    assert args.no_checkpoint_replay is True
    with pytest.raises(UserError, match="true or false"):
        Grid.from_dict({**base, "train_args": {"no_checkpoint_replay": 1}})
