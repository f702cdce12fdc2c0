"""The commands around models: train writes the final model, eval (and videos), fit, and the
CLI's structure (help, choices, no import cycle)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from api_helpers import TINY_ARGV, S, good_action, tabular_data

from distalign import PPL, PQR, load
from distalign.cli import main
from distalign.preference.data import PreferenceSet, SegmentSet, save_dataset


def _lines(capsys) -> tuple[str, list[str]]:
    cap = capsys.readouterr()
    return cap.out, [ln for ln in cap.err.splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "pqr"
    code = main(["train", "--algo", "pqr", "--env", "CartPole-v1", "--steps", "80",
                 "--eval-episodes", "1", "--delta0", "1", "--out", str(out), *TINY_ARGV])
    assert code == 0
    return out


def test_train_always_writes_the_final_model(trained):
    model = PQR.load(trained)  # the run directory: its model.pt
    assert model.steps == 80 and model.env_id == "CartPole-v1" and model.config.delta0 == 1.0
    results = json.loads((trained / "results.json").read_text())
    assert results["model"] == "model.pt"
    obs = np.zeros((3, 4), np.float32)
    assert model.predict(obs).shape == (3,)


def test_eval_runs_on_cartpole(trained, capsys):
    assert main(["eval", "--model", str(trained), "--episodes", "2"]) == 0
    out, err = _lines(capsys)
    assert "| PQR | CartPole-v1 | 2 |" in out and not err


def test_video_needs_moviepy_in_one_line(trained, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "moviepy", None)  # `import moviepy` now fails
    assert main(["eval", "--model", str(trained), "--episodes", "1", "--video",
                 str(tmp_path / "v")]) == 2
    _, err = _lines(capsys)
    assert err == ["distalign: error: recording videos needs MoviePy: pip install "
                   "'distalign[video]'"]


def test_video_records_each_episode(trained, tmp_path, capsys):
    pytest.importorskip("moviepy")
    assert main(["eval", "--model", str(trained), "--episodes", "2", "--video",
                 str(tmp_path / "v")]) == 0
    assert len(list((tmp_path / "v").glob("*.mp4"))) == 2


def test_fit_writes_a_model_from_a_dataset_file(tmp_path, capsys):
    d = tabular_data()
    seg = SegmentSet(obs=d["obs"], actions=d["actions"], label_kind="categorical",
                     label_probs=d["label_probs"])
    save_dataset(tmp_path / "d.npz", seg,
                 PreferenceSet(d["pair_first"], d["pair_second"], d["pair_label"]))
    out = tmp_path / "fit"
    assert main(["fit", "--algo", "ppl", "--data", str(tmp_path / "d.npz"), "--out", str(out),
                 "--steps", "200", "--batch", "16", "--lookahead", "2"]) == 0
    model = load(out)
    assert isinstance(model, PPL) and model.config.lookahead == 2
    np.testing.assert_array_equal(model.predict(np.arange(S)), good_action(np.arange(S)))
    res = json.loads((out / "results.json").read_text())
    assert res["learner"] == "tabular" and 0.5 < res["pair_accuracy"] <= 1.0
    capsys.readouterr()
    for argv, fragment in (
            (["--algo", "p-iql"], "implemented for continuous"),
            (["--algo", "dpo", "--bc-steps", "3"], "unknown DPO setting 'bc_steps'"),
            (["--algo", "nope"], "invalid choice: 'nope'")):
        try:
            code = main(["fit", "--data", str(tmp_path / "d.npz"), "--out",
                         str(tmp_path / "x"), *argv])
        except SystemExit as e:
            code = e.code
        _, err = _lines(capsys)
        assert code == 2 and len(err) == 1 and fragment in err[0], err
    assert not (tmp_path / "x").exists()


def test_help_says_what_it_does_and_lists_closed_sets(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "distalign trains, fits and evaluates" in out
    for command in ("train", "fit", "online", "eval", "lsvi", "reproduce", "sweep"):
        assert f"\n    {command}" in out
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    assert "{qrdqn,dltv,pdltv,pqr" in out and "{auto,mlp,nature,minatar}" in out
    with pytest.raises(SystemExit):
        main(["online", "pebble", "--help"])
    assert "{uniform,disagreement,entropy}" in capsys.readouterr().out


def test_the_sweep_does_not_import_the_cli():
    code = ("import sys, distalign.experiments.sweep as s; s._trial_parser(); "
            "sys.exit('distalign.cli' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], timeout=600).returncode == 0
