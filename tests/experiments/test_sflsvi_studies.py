"""The chapter-4 studies end to end at their smoke presets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from distalign.cli import main


@pytest.fixture(scope="module")
def regret(tmp_path_factory):
    out = tmp_path_factory.mktemp("regret")
    assert main(["reproduce", "sflsvi-regret", "--preset", "smoke", "--out", str(out),
                 "--quiet", "--workers", "2"]) == 0
    return out, json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def tracking(tmp_path_factory):
    out = tmp_path_factory.mktemp("tracking")
    assert main(["reproduce", "moment-tracking", "--preset", "smoke", "--out", str(out),
                 "--quiet", "--workers", "2"]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_regret_study_follows_the_contract(regret):
    out, res = regret
    for name in ("config.json", "metrics.csv", "results.json", "table.md", "regret_curves.png",
                 "bonus_sweep.png"):
        assert (out / name).stat().st_size > 0, name
    assert set(res["mdps"]) == {"riverswim", "random", "linear"}
    # tuning and report seeds are both recorded and disjoint
    assert res["tune_seeds"] and res["report_seeds"]
    assert not set(res["tune_seeds"]) & set(res["report_seeds"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["tune_seeds"] == res["tune_seeds"] and cfg["report_seeds"] == res["report_seeds"]
    for entry in res["mdps"].values():
        for cell in entry["selected"].values():
            assert cell["seeds"] == "report"
            assert len(cell["final_regret_per_seed"]) == len(res["report_seeds"])
        for sweep in entry["sweep"].values():
            assert all(c["seeds"] == "tune" and len(c["final_regret_per_seed"])
                       == len(res["tune_seeds"]) for c in sweep)
        assert {"published", "greedy"} <= set(entry["reference"]["ucbvi-hoeffding"])
        assert "sf-lsvi-pooled" in entry["selected"]
        # reported SF-LSVI runs carry N = 4 moments, so they project; the tuning runs (N = 1,
        # the same actions) have nothing to project
        assert entry["selected"]["sf-lsvi"]["projected_fraction"] > 0
        assert "projected_fraction" not in entry["sweep"]["sf-lsvi"][0]


def test_selection_uses_only_the_tuning_seeds(regret):
    """The selected point is the tuning sweep's argmin, whatever the report seeds say."""
    _, res = regret
    for entry in res["mdps"].values():
        for label, cell in entry["selected"].items():
            sweep = entry["sweep"]["sf-lsvi" if label == "lsvi-ucb" else label]
            tuned = next(c for c in sweep
                         if (c["bonus_point"], c["lam"]) == (cell["bonus_point"], cell["lam"]))
            assert tuned["final_regret_mean"] == min(c["final_regret_mean"] for c in sweep)


def test_sf_lsvi_regret_equals_lsvi_ucb_and_beats_random(regret):
    _, res = regret
    for entry in res["mdps"].values():
        assert entry["max_regret_gap_sf_vs_lsvi_ucb"] == 0.0
        for name, cells in (("selected", entry["selected"]),
                            ("theory", {k: v["theory"] for k, v in entry["reference"].items()
                                        if k in ("sf-lsvi", "lsvi-ucb")})):
            assert (cells["sf-lsvi"]["final_regret_per_seed"]
                    == cells["lsvi-ucb"]["final_regret_per_seed"]), name
        st = entry["steering"]
        assert st["runs"] == 2 * 3 * len(st["n_moments"])
        assert st["identical_to_lsvi_ucb"] == st["runs"]
        rnd = entry["selected"]["random"]["final_regret_mean"]
        assert entry["selected"]["sf-lsvi"]["final_regret_mean"] < rnd
        # random's regret per episode is the constant V*_1 - V^unif_1: slope exactly 1
        assert entry["selected"]["random"]["loglog_slope"] == pytest.approx(1.0, abs=1e-9)


def test_the_theoretical_bonus_is_uniform_random_play(regret):
    """At the theory scale Q = H at every pair in every episode: the learners tie everywhere,
    so their equality there is that of two uniformly random players."""
    _, res = regret
    for entry in res["mdps"].values():
        theory = entry["reference"]["sf-lsvi"]["theory"]
        assert theory["capped_fraction"] == 1.0
        assert theory["final_regret_mean"] > entry["selected"]["sf-lsvi"]["final_regret_mean"]
        assert entry["theory_point"]["capped_fraction"] == 1.0


def test_edges_of_the_grid_are_extended(regret):
    """A selected numeric point is interior unless the extension budget ran out."""
    _, res = regret
    for entry in res["mdps"].values():
        for label in ("ucbvi-hoeffding", "ucbvi-bernstein", "sf-lsvi"):
            cell = entry["selected"][label]
            assert cell["interior"] or cell["grid_extensions"] >= 1, (label, cell)


def test_half_decade_ladder_and_extension_rule():
    from distalign.experiments.sflsvi_regret import _extension, half_decade

    assert half_decade(0.0003, up=False) == pytest.approx(0.0001)
    assert half_decade(0.001, up=False) == pytest.approx(0.0003)
    assert half_decade(1.0, up=True) == pytest.approx(3.0)
    assert half_decade(3.0, up=True) == pytest.approx(10.0)
    assert _extension([(1.0, 5.0), (0.01, 3.0), (0.001, 1.0)]) == pytest.approx(0.0003)
    assert _extension([(1.0, 1.0), (0.01, 3.0)]) == pytest.approx(3.0)
    assert _extension([(1.0, 5.0), (0.01, 1.0), (0.001, 3.0)]) is None
    assert _extension([("theory", 0.5), (3.0, 5.0), (1.0, 1.0)]) is None  # theory: no edge


def test_tracking_study_follows_the_contract(tracking):
    out, res = tracking
    for name in ("config.json", "metrics.csv", "results.json", "table.md",
                 "moment_tracking_riverswim.png", "density_random.png"):
        assert (out / name).stat().st_size > 0, name
    for mdp in res["mdps"]:  # every MDP's two figures
        for name in (f"moment_tracking_{mdp}.png", f"density_{mdp}.png"):
            assert (out / name).stat().st_size > 0, name
    for entry in res["mdps"].values():
        methods = entry["methods"]
        assert "sf-lsvi (pi^k eval)" in methods and "quantile DP (4)" in methods
        for s in methods.values():
            assert np.all(np.isfinite(s["final"])) and min(s["final"]) >= 0
        # the optimistic estimate carries the bonus: its first-moment error is the larger
        assert (methods["sf-lsvi (own, optimistic)"]["final"][0]
                >= methods["sf-lsvi (pi^k eval)"]["final"][0])
        w1 = entry["density"]["w1"]
        assert all(v["gauss"] is None or v["gauss"] >= 0 for k, v in w1.items()
                   if isinstance(v, dict))


def test_moment_regression_error_shrinks_with_data(tracking):
    _, res = tracking
    for entry in res["mdps"].values():
        s = entry["methods"]["sf-lsvi (pi^k eval)"]
        assert max(s["final"]) < max(s["first_checkpoint"])
