"""The command line: outputs of a run, and one clear line + exit 2 for every bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from distalign.cli import main

TINY = ["--n-quantiles", "8", "--start-steps", "20", "--batch-size", "8", "--quiet"]


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("distalign: error:")
    return err[0]


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["train", "--algo", "nope", "--env", "nchain", "--steps", "5"],
         "argument --algo: invalid choice: 'nope' (choose from 'qrdqn', 'dltv'"),
        (["train", "--algo", "pqr", "--env", "nchain", "--steps", "5", "--torso", "resnet"],
         "argument --torso: invalid choice: 'resnet' (choose from 'auto', 'mlp'"),
        (["train", "--algo", "pqr", "--env", "NoSuchEnv-v9", "--steps", "5"],
         "unknown environment"),
        (["train", "--algo", "pqr", "--env", "nchain", "--steps", "0"], "--steps must be >= 1"),
        (["train", "--algo", "pqr", "--env", "nchain", "--steps", "-3"], "--steps must be >= 1"),
        (["train", "--algo", "pqr", "--env", "nchain", "--steps", "5", "--delta0", "-1"],
         "delta0 must be >= 0"),
        (["train", "--algo", "pqr", "--env", "nchain", "--steps", "5", "--beta", "0"],
         "beta must be > 0"),
        (["train", "--algo", "pqr", "--env", "nchain", "--steps", "5", "--n-quantiles", "1"],
         "n_quantiles must be >= 2"),
        (["train", "--algo", "qrdqn", "--env", "Pendulum-v1", "--steps", "5"], "discrete"),
        (["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "5", "--env-arg",
          "reward_std=-1"], "reward_std"),
        (["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "5", "--lr", "abc"],
         "invalid float value"),
        (["reproduce", "nope"], "argument STUDY: invalid choice: 'nope'"),
        (["reproduce", "nchain", "--preset", "huge"], "unknown preset"),
    ],
)
def test_bad_input_one_line_exit_2(argv, fragment, tmp_path, capsys):
    if "--out" not in argv:
        argv = [*argv, "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as exc:
        code = main(argv)
        raise SystemExit(code)
    assert exc.value.code == 2
    assert fragment in _err_line(capsys)


def test_train_writes_the_run_contract(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["train", "--algo", "pqr", "--env", "nchain", "--steps", "120", "--seed", "3",
                 "--out", str(out), "--eval-episodes", "2", "--env-arg", "right_modes=[1,17]",
                 *TINY])
    assert code == 0
    for name in ("config.json", "metrics.csv", "results.json", "table.md"):
        assert (out / name).is_file(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["seed"] == 3 and cfg["agent"]["algo"] == "pqr"
    assert cfg["env_kwargs"]["right_modes"] == [1, 17]
    res = json.loads((out / "results.json").read_text())
    assert res["steps"] == 120 and "final_eval_return" in res
    assert "| pqr | nchain |" in capsys.readouterr().out


def test_train_on_a_gymnasium_id_and_resume(tmp_path):
    out = tmp_path / "cp"
    args = ["train", "--algo", "dltv", "--env", "CartPole-v1", "--out", str(out),
            "--checkpoint-interval", "50", "--eval-episodes", "1", "--gamma", "0.99", *TINY]
    assert main([*args, "--steps", "100"]) == 0
    assert (out / "checkpoint.pt").is_file()
    assert main([*args, "--steps", "100"]) == 0  # same run: resumes (already finished)


def test_console_script_and_list():
    # the timeout only guards against a hang: `list` takes ~7 s of CPU but was seen at 54 s of
    # wall time on 2 cores shared with other test runs, so a tight limit would fail by load
    done = subprocess.run([sys.executable, "-m", "distalign.cli", "list"], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0
    for name in ("qrdqn", "dltv", "pdltv", "pqr", "pqr-sqrtlog-opt", "nchain-sensitivity"):
        assert name in done.stdout


def test_lsvi_command_writes_the_run_contract(tmp_path):
    out = tmp_path / "l"
    assert main(["lsvi", "--algo", "sf-lsvi", "--mdp", "riverswim", "--horizon", "5",
                 "--episodes", "30", "--n-moments", "3", "--bonus", "2", "--mdp-arg", "S=4",
                 "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["episodes"] == 30 and res["cum_regret"] >= 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["learner"]["n_moments"] == 3 and cfg["mdp_kwargs"] == {"S": 4}
    assert (out / "metrics.csv").read_text().count("\n") == 31


@pytest.mark.parametrize("argv, message", [
    (["--algo", "dqn", "--mdp", "riverswim"], "argument --algo: invalid choice: 'dqn'"),
    (["--algo", "sf-lsvi", "--mdp", "grid"], "argument --mdp: invalid choice: 'grid'"),
    (["--algo", "sf-lsvi", "--mdp", "riverswim", "--lam", "0"], "lam must be > 0"),
    (["--algo", "sf-lsvi", "--mdp", "riverswim", "--n-moments", "0"], "n_moments"),
    (["--algo", "sf-lsvi", "--mdp", "riverswim", "--mdp-arg", "S=1"], "S >= 2"),
    (["--algo", "sf-lsvi", "--mdp", "riverswim", "--mdp-arg", "S"], "KEY=VALUE"),
])
def test_lsvi_bad_input_is_one_line(tmp_path, capsys, argv, message):
    try:
        code = main(["lsvi", *argv, "--horizon", "3", "--episodes", "2", "--out",
                     str(tmp_path)])
    except SystemExit as e:  # argparse: an invalid choice
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_list_names_every_study(capsys):
    assert main(["list"]) == 0
    text = capsys.readouterr().out
    for study in ("sketch-table", "sflsvi-regret", "moment-tracking", "sf-lsvi", "ucbvi"):
        assert study in text
