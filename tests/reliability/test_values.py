"""Values that cannot be meant are refused in one line: non-finite floats in every config,
seeds outside 0..2^32-1, devices this machine lacks, wrongly typed environment and MDP
arguments, runs whose memory estimate cannot fit, and sweep grids too big to expand.

The config-level cases are generated from ``dataclasses.fields`` of every config class, so a
float field added to any of them is covered the day it is added; the CLI cases call
``distalign.cli.main`` and check exit status 2 with exactly one ``distalign: error:`` line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from distalign import validation
from distalign.cli import main
from distalign.distributional.agent import QuantileAgent
from distalign.distributional.config import AgentConfig
from distalign.distributional.replay import FrameStackReplay, RunReplay
from distalign.distributional.trainer import check_train_resources, eval_seed, train
from distalign.envs.atari import PROTOCOLS
from distalign.envs.finite import make_mdp
from distalign.envs.nchain import NChainSpec
from distalign.errors import UserError
from distalign.experiments.sweep import MAX_TRIALS, Grid, expand, load_grid
from distalign.lsvi import LSVIConfig, run_learner
from distalign.preference.data import Labeler
from distalign.preference.gaussian import GaussianConfig
from distalign.preference.online import OnlinePPLConfig
from distalign.preference.pebble import PebbleConfig
from distalign.preference.piql import PIQLConfig
from distalign.preference.tabular import TabularConfig
from distalign.preference.teacher import TeacherConfig
from distalign.validation import ALLOW_INF, MAX_SEED, check_device, check_memory

# every config dataclass, as a valid instance to vary one field of
CONFIGS = {
    "AgentConfig": AgentConfig(),
    "LSVIConfig": LSVIConfig(),
    "TabularConfig": TabularConfig(),
    "GaussianConfig": GaussianConfig(),
    "PIQLConfig": PIQLConfig(),
    "PebbleConfig": PebbleConfig(),
    "OnlinePPLConfig": OnlinePPLConfig(),
    "TeacherConfig": TeacherConfig(),
    "Labeler": Labeler(),
    "NChainSpec": NChainSpec(),
    "AtariProtocol": PROTOCOLS["noops"],
}
NON_FINITE = (math.nan, math.inf, -math.inf)


def _kind(f: dataclasses.Field) -> str:
    return validation._annotation(f.type)


def _float_cases() -> list:
    """(config, field, value) for every float field and every non-finite value; tuple fields
    of floats get the value in their last entry."""
    cases = []
    for name, base in CONFIGS.items():
        for f in dataclasses.fields(base):
            kind = _kind(f)
            current = getattr(base, f.name)
            for bad in NON_FINITE:
                if kind == "float":
                    value = bad
                elif kind.startswith("tuple[float"):
                    value = (*current[:-1], bad)
                else:
                    continue
                if f.metadata.get(ALLOW_INF) and not math.isnan(bad) and bad > 0:
                    continue  # this field's +inf means something: tested below
                cases.append(pytest.param(name, f.name, value, id=f"{name}.{f.name}={bad}"))
    return cases


FLOAT_CASES = _float_cases()


def test_every_config_class_is_covered():
    """A new *Config dataclass in the config modules must join CONFIGS (and so these tests)."""
    import distalign.distributional.config as m1
    import distalign.lsvi.config as m2
    import distalign.preference.gaussian as m3
    import distalign.preference.online as m4
    import distalign.preference.pebble as m5
    import distalign.preference.piql as m6
    import distalign.preference.tabular as m7
    import distalign.preference.teacher as m8

    found = {name for m in (m1, m2, m3, m4, m5, m6, m7, m8) for name, obj in vars(m).items()
             if name.endswith("Config") and dataclasses.is_dataclass(obj)
             and obj.__module__ == m.__name__}
    assert found and found <= set(CONFIGS), found - set(CONFIGS)
    assert len(FLOAT_CASES) >= 3 * 40  # the generator really found the float fields


@pytest.mark.parametrize(("config", "name", "value"), FLOAT_CASES)
def test_non_finite_float_fields_are_refused_naming_the_field(config, name, value):
    with pytest.raises(UserError) as exc:
        dataclasses.replace(CONFIGS[config], **{name: value})
    msg = str(exc.value)
    assert name in msg and "\n" not in msg, msg


@pytest.mark.parametrize(("config", "name"), [
    pytest.param(c, f.name, id=f"{c}.{f.name}") for c, base in CONFIGS.items()
    for f in dataclasses.fields(base) if _kind(f) == "int"])
def test_bools_and_floats_are_no_ints(config, name):
    for bad in (True, 2.5):
        with pytest.raises(UserError, match=name):
            dataclasses.replace(CONFIGS[config], **{name: bad})


@pytest.mark.parametrize(("config", "name"), [
    pytest.param(c, f.name, id=f"{c}.{f.name}") for c, base in CONFIGS.items()
    for f in dataclasses.fields(base) if _kind(f) == "float"])
def test_strings_are_no_floats(config, name):
    with pytest.raises(UserError, match=name):
        dataclasses.replace(CONFIGS[config], **{name: "1.0"})


def test_the_oracle_teachers_infinite_beta_is_a_setting():
    assert TeacherConfig(beta=math.inf).beta == math.inf
    assert dataclasses.fields(TeacherConfig)[0].metadata.get(ALLOW_INF)
    with pytest.raises(UserError, match="beta"):
        TeacherConfig(beta=-math.inf)


# --------------------------------------------------------------------------- the command line
def _one_line_exit_2(argv: list[str], capsys) -> str:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, (argv, err)
    assert len(err) == 1 and err[0].startswith("distalign: error:"), err
    assert "Traceback" not in err[0]
    return err[0]


TRAIN = ["train", "--algo", "pqr", "--env", "nchain", "--steps", "600", "--quiet"]
LSVI = ["lsvi", "--algo", "sf-lsvi", "--mdp", "riverswim", "--horizon", "5", "--episodes", "5"]
NO_GPU = not torch.cuda.is_available()

CLI_CASES = [
    # non-finite floats, at the option and (for those not typed by argparse) in the config
    *[(TRAIN + [opt, v], opt) for opt in ("--lr", "--kappa", "--c", "--beta", "--delta0",
                                          "--pqr-eps", "--adam-eps", "--gamma", "--eps-eval")
      for v in ("inf", "nan")],
    (TRAIN + ["--lr=-inf"], "--lr"),
    *[(LSVI + [opt, "inf"], opt) for opt in ("--lam", "--bonus", "--epsilon", "--delta")],
    (["data", "metaworld", "--task", "door-open", "--segments", "8", "--sigma-p20", "inf"],
     "--sigma-p20"),
    (["data", "metaworld", "--task", "door-open", "--segments", "8", "--sigma-p50", "nan"],
     "--sigma-p50"),
    (["reproduce", "ppl-online", "--teacher", "gamma=Infinity"], "teacher gamma"),
    (["reproduce", "ppl-online", "--teacher", "beta=NaN"], "teacher beta"),
    # seeds
    *[(TRAIN + ["--seed", v], "0..2^32-1") for v in ("-1", str(2**32), str(2**64), "x")],
    (LSVI + ["--seed=-1"], "0..2^32-1"),
    (LSVI + ["--mdp-seed", str(2**32)], "0..2^32-1"),
    (["data", "metaworld", "--task", "door-open", "--segments", "8", "--seed", "-5"],
     "0..2^32-1"),
    # devices
    (TRAIN + ["--device", "bogus"], "unknown torch device 'bogus'"),
    (TRAIN + ["--device", "cuda:99"], "cuda:99"),
    *([(TRAIN + ["--device", "cuda"], "not available")] if NO_GPU else []),
    # environment and MDP arguments, by type and name
    (TRAIN + ["--env-arg", "right_modes=5"], "right_modes"),
    (TRAIN + ["--env-arg", "right_modes=\"ab\""], "right_modes"),
    (TRAIN + ["--env-arg", "left_mean=\"x\""], "left_mean"),
    (TRAIN + ["--env-arg", "max_steps=2.5"], "max_steps"),
    (TRAIN + ["--env-arg", "colour=1"], "unknown argument 'colour'"),
    (["train", "--algo", "qrdqn", "--env", "CartPole-v1", "--steps", "5", "--env-arg",
      "max_episode_steps=1.5"], "max_episode_steps"),
    (LSVI + ["--mdp-arg", "S=5.5"], "S must be an integer"),
    (LSVI + ["--mdp-arg", "S=true"], "S must be an integer"),
    (LSVI + ["--mdp-arg", "Q=1"], "unknown argument 'Q'"),
    (LSVI + ["--mdp-arg", "H=3"], "'H' is set by its own option"),
    (LSVI + ["--mdp-arg", "p_right=\"x\""], "p_right"),
    # resource sizes: refused with the estimate and what is available
    (["train", "--algo", "qrdqn", "--env", "nchain", "--steps", str(10**15), "--quiet"],
     "PiB of memory"),
    (TRAIN + ["--batch-size", "100000"], "batch_size 100000 is larger than the replay"),
    (TRAIN + ["--memory-size", "100", "--batch-size", "101", "--start-steps", "10"],
     "min(memory_size 100, steps 600) = 100"),
    (["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "600", "--hidden",
      "1000000,1000000", "--quiet"], "network"),
    (["lsvi", "--algo", "sf-lsvi", "--mdp", "riverswim", "--horizon", str(10**12),
      "--episodes", "5"], "PiB of memory"),
    (["lsvi", "--algo", "lsvi-ucb", "--mdp", "riverswim", "--horizon", "20", "--episodes",
      str(10**11)], "TiB of memory"),
    (LSVI[:-4] + ["--horizon", "5", "--episodes", "5", "--mdp-arg", "S=1000000"],
     "of memory"),
]


@pytest.mark.parametrize(("argv", "fragment"), CLI_CASES,
                         ids=[" ".join(a[-2:])[:60] for a, _ in CLI_CASES])
def test_cli_refuses_in_one_line(argv, fragment, tmp_path, capsys):
    out = tmp_path / "o"
    line = _one_line_exit_2([*argv, "--out", str(out)], capsys)
    assert fragment in line, line
    assert not out.exists()  # refused before the output directory is made


def test_memory_refusals_say_what_is_needed_and_available(tmp_path, capsys):
    line = _one_line_exit_2(["train", "--algo", "qrdqn", "--env", "nchain", "--steps",
                             str(10**15), "--quiet", "--out", str(tmp_path / "o")], capsys)
    assert "needs about 3.6 PiB" in line and "logs 3.6 PiB" in line and "available" in line


def _grid(tmp_path: Path, **kw) -> Path:
    spec = {"algos": ["qrdqn"], "envs": ["nchain"], "seeds": [0], "steps": 10, **kw}
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(spec))
    return path


def test_sweep_refusals(tmp_path, capsys):
    out = str(tmp_path / "o")
    vals = list(range(1, 101))  # 100^4 = 10^8 settings, counted without expanding
    big = _grid(tmp_path, grid={"*": {"n_quantiles": [v + 1 for v in vals], "batch_size": vals,
                                      "memory_size": vals, "start_steps": vals}})
    line = _one_line_exit_2(["sweep", str(big), "--out", out, "--dry-run"], capsys)
    assert "100,000,000 trials" in line and f"at most {MAX_TRIALS:,}" in line
    small = _grid(tmp_path)
    for opt, value in (("--cpus-per-trial", "inf"), ("--gpus-per-trial", "nan"),
                       ("--cpus-per-trial", "-inf")):
        line = _one_line_exit_2(["sweep", str(small), "--out", out, f"{opt}={value}"], capsys)
        assert opt in line
    latin = tmp_path / "latin.json"
    latin.write_bytes(b'{"algos": ["caf\xe9"]}')
    line = _one_line_exit_2(["sweep", str(latin), "--out", out, "--dry-run"], capsys)
    assert "not UTF-8" in line and "latin.json" in line
    line = _one_line_exit_2(["sweep", str(_grid(tmp_path, seeds=[2**32])), "--out", out,
                             "--dry-run"], capsys)
    assert "seeds" in line and "0..2^32-1" in line
    assert not Path(out).exists()


def test_a_real_process_prints_one_line_for_a_missing_device(tmp_path):
    device = "cuda" if NO_GPU else "cuda:99"
    p = subprocess.run([sys.executable, "-m", "distalign.cli", *TRAIN, "--device", device,
                        "--out", str(tmp_path / "o")], capture_output=True, text=True,
                       timeout=300)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0].startswith("distalign: error:") and device in lines[0]


def test_the_largest_seed_is_accepted(tmp_path, capsys):
    """2^32 - 1 is a seed like any other, evaluation included (its seed wraps)."""
    assert eval_seed(MAX_SEED) == 9_999 and eval_seed(0) == 10_000
    for seed in (str(MAX_SEED),):
        code = main(["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "30",
                     "--n-quantiles", "4", "--batch-size", "4", "--start-steps", "10",
                     "--eval-episodes", "1", "--seed", seed, "--quiet",
                     "--out", str(tmp_path / seed)])
        assert code == 0
        assert json.loads((tmp_path / seed / "results.json").read_text())["seed"] == int(seed)


# ------------------------------------------------------------------------ the library itself
def test_library_entry_points_refuse_bad_seeds():
    cfg = AgentConfig(n_quantiles=4, batch_size=4, start_steps=5)
    for seed in (-1, 2**32, True, 1.0):
        with pytest.raises(UserError, match="seed"):
            train([cfg], "nchain", [seed], 10, progress=False)
    mdp = make_mdp("riverswim", 3, np.random.default_rng(0))
    for seed in (-1, 2**32):
        with pytest.raises(UserError, match="seed"):
            run_learner(mdp, LSVIConfig(), 3, seed)
    with pytest.raises(UserError, match="episodes"):
        run_learner(mdp, LSVIConfig(), 0, 0)


def test_devices():
    assert check_device("cpu") == "cpu" and check_device(torch.device("cpu")) == "cpu"
    assert AgentConfig(device=torch.device("cpu")).device == "cpu"
    for bad in ("bogus", "cuda:99", "", 3):
        with pytest.raises(UserError, match="device"):
            check_device(bad)
    with pytest.raises(UserError, match="device"):
        PebbleConfig(device="cuda:99")


def test_replay_estimates_are_what_the_buffers_allocate():
    """The memory check sizes the replay exactly: what the agent then allocates."""
    def held(buf) -> int:
        return sum(t.numel() * t.element_size() for t in vars(buf).values()
                   if isinstance(t, torch.Tensor))

    for shape, discrete, dtype in (((), True, None), ((8,), False, None),
                                   ((10, 10, 4), False, torch.uint8)):
        buf = RunReplay(3, 50, shape, discrete, obs_dtype=dtype)
        assert RunReplay.estimate_bytes(3, 50, shape, discrete, dtype) == held(buf)
    frames = FrameStackReplay(2, 40, (4, 84, 84))
    assert FrameStackReplay.estimate_bytes(2, 40, (4, 84, 84)) == held(frames)
    space = gym.spaces.Box(0.0, 1.0, (6,), np.float32)
    cfg = AgentConfig(memory_size=70)
    agent = QuantileAgent([cfg, cfg], space, 3, [0, 1], capacity=500)
    from distalign.distributional.agent import memory_estimate

    assert memory_estimate([cfg, cfg], space, 3, 500)["replay"] == held(agent.replay)


def test_check_memory_refuses_what_cannot_fit(monkeypatch):
    assert validation.available_memory() > 0
    monkeypatch.setattr(validation, "available_memory", lambda: 1024**3)
    check_memory(1024**3, "a run")  # exactly fits
    with pytest.raises(UserError) as exc:
        check_memory(3 * 1024**3, "a run", {"replay": 2 * 1024**3, "logs": 1024**3})
    assert str(exc.value) == ("a run needs about 3.0 GiB of memory (replay 2.0 GiB, logs "
                              "1.0 GiB) but only 1.0 GiB is available; reduce its size")
    # the trainer's own check uses it, before anything is allocated
    space = gym.spaces.Discrete(5)
    cfg = AgentConfig(memory_size=10**8)
    with pytest.raises(UserError, match="replay"):
        check_train_resources([cfg], [0], 10**8, space, 2)


def test_grid_counts_its_trials_without_expanding(tmp_path):
    grid = Grid.from_dict({"algos": ["qrdqn", "pqr"], "envs": ["nchain"], "seeds": [0, 1, 2],
                           "steps": 10, "grid": {"*": {"lr": [1e-3, 1e-4]},
                                                 "pqr": {"delta0": [1.0, 2.0, 3.0]}}})
    assert grid.n_trials == len(expand(grid, tmp_path)) == (2 + 2 * 3) * 3
    path = _grid(tmp_path, seeds=list(range(MAX_TRIALS + 1)))
    with pytest.raises(UserError, match=f"{MAX_TRIALS + 1:,} trials"):
        load_grid(path)
