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


def test_sf_lsvi_regret_equals_lsvi_ucb_and_beats_random(regret):
    _, res = regret
    for entry in res["mdps"].values():
        assert entry["max_regret_gap_sf_vs_lsvi_ucb"] == 0.0
        sweep = entry["sweep"]
        for a, b in zip(sweep["sf-lsvi"], sweep["lsvi-ucb"], strict=True):
            assert a["final_regret_per_seed"] == b["final_regret_per_seed"]
        rnd = entry["tuned"]["random"]["final_regret_mean"]
        assert entry["tuned"]["sf-lsvi"]["final_regret_mean"] < rnd
        # random's regret per episode is the constant V*_1 - V^unif_1: slope exactly 1
        assert entry["tuned"]["random"]["loglog_slope"] == pytest.approx(1.0, abs=1e-9)


def test_the_theoretical_bonus_over_explores(regret):
    _, res = regret
    for entry in res["mdps"].values():
        theory = next(c for c in entry["sweep"]["sf-lsvi"] if c["bonus_point"] == "theory")
        assert theory["final_regret_mean"] > entry["tuned"]["sf-lsvi"]["final_regret_mean"]


def test_tracking_study_follows_the_contract(tracking):
    out, res = tracking
    for name in ("config.json", "metrics.csv", "results.json", "table.md",
                 "moment_tracking_riverswim.png", "density_random.png"):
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
