"""``reproduce ppl-online`` end to end at its smoke preset (both methods, both ablations)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")

from distalign.cli import main  # noqa: E402
from distalign.experiments.ppl_online import BUDGETS, run_budget  # noqa: E402


def test_budgets_scale_with_the_run_length():
    p = {"budget_scale": 1.0}
    assert run_budget("button-press", 1_000_000, p) == BUDGETS["button-press"] == 20_000
    assert run_budget("button-press", 30_000, p) == 600
    assert run_budget("door-open", 30_000, p, factor=0.5) == 60


def test_smoke_study_follows_the_contract(tmp_path):
    args = ["reproduce", "ppl-online", "--preset", "smoke", "--out", str(tmp_path), "--quiet",
            "--workers", "1"]
    assert main(args) == 0
    for name in ("config.json", "metrics.csv", "results.json", "table.md",
                 "online_curves.png", "ablations.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    res = json.loads((tmp_path / "results.json").read_text())
    cells = res["cells"]
    assert set(cells) == {"main/button-press/ppl/q1/LNone", "main/button-press/pebble/q1/LNone",
                          "queries/button-press/ppl/q0.5/LNone",
                          "queries/button-press/ppl/q2/LNone",
                          "lookahead/button-press/ppl/q1/L2"}
    for c in cells.values():
        assert c["steps"] == [750, 1500] and 0.0 <= c["final_mean"] <= 1.0
    # the query ablation changes the feedback actually asked, in proportion
    assert cells["queries/button-press/ppl/q2/LNone"]["feedback"] == 4 * cells[
        "queries/button-press/ppl/q0.5/LNone"]["feedback"] > 0
    params = res["parameters"]
    assert params["button-press/ppl"]["total"] < params["button-press/pebble"]["total"]
    assert 0 < res["ppl_parameter_fraction"] < 1
    assert "Parameters" in (tmp_path / "table.md").read_text()
    # a rerun reloads every finished run instead of training again
    before = (tmp_path / "results.json").read_text()
    assert main(args) == 0
    assert json.loads((tmp_path / "results.json").read_text())["cells"] == json.loads(
        before)["cells"]


def test_unknown_preset_is_one_clear_error(capsys):
    assert main_exit(["reproduce", "ppl-online", "--preset", "huge", "--out", "/tmp/x"]) == 2
    assert "unknown preset" in capsys.readouterr().err


def main_exit(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as e:
        return int(e.code)


@pytest.mark.parametrize("argv, message", [
    (["reproduce", "nchain", "--teacher", "beta=1"], "applies to ppl-online"),
    (["reproduce", "ppl-online", "--teacher", "temperature=1"], "unknown teacher parameter"),
    (["reproduce", "ppl-online", "--teacher", "eps_mistake=0.9"], "eps_mistake"),
    (["reproduce", "ppl-online", "--teacher", "beta"], "KEY=VALUE"),
])
def test_bad_teacher_options_are_one_clear_error(argv, message, capsys, tmp_path):
    assert main_exit(argv + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_noisy_teacher_reaches_the_runs(tmp_path):
    """--teacher is part of each run's identity and reaches the teacher: rerunning into the
    same directory with a noisy teacher retrains instead of reusing the oracle's run."""
    from distalign.experiments.ppl_online import run_ppl_online

    p = {"tasks": ["button-press"], "ablation_tasks": [], "total_steps": 500, "eval_every": 500,
         "smoke_budget": 40}
    part = tmp_path / "parts" / "button-press__ppl__q1__LNone__s0.npz"
    run_ppl_online("smoke", tmp_path, quiet=True, workers=1, overrides={**p, "teacher": {}})
    oracle = np.load(part, allow_pickle=False)["heldout_accuracy"]
    run_ppl_online("smoke", tmp_path, quiet=True, workers=1,
                   overrides={**p, "teacher": {"eps_mistake": 0.5, "beta": 0.1}})
    noisy = np.load(part, allow_pickle=False)["heldout_accuracy"]
    assert json.loads((tmp_path / "config.json").read_text())["teacher"]["eps_mistake"] == 0.5
    assert not np.array_equal(oracle, noisy)
