"""Fig. 4.1's classification recomputed at the smoke preset."""

from __future__ import annotations

import csv
import json

import pytest

from distalign.errors import UserError
from distalign.experiments.sketch_table import FIG_4_1_CLAIMS, run_sketch_table
from distalign.sketches.functionals import SKETCHES

EXPECTED = {  # (BC, BC discounted, BU)
    "moments": (True, True, True),
    "normalized_moments": (True, True, True),
    "mean_variance": (True, True, True),
    "central_moments": (True, True, True),
    "mean_var_skewness": (True, True, False),
    "exp_poly": (True, False, True),
    "categorical": (False, False, True),
    "max": (True, True, False),
    "min": (True, True, False),
    "quantiles": (False, False, False),
    "median": (False, False, False),
    "variance": (False, False, False),
}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("sketch_table")
    res = run_sketch_table("smoke", out, quiet=True, workers=1)
    return out, res


def test_outputs_follow_the_contract(smoke):
    out, res = smoke
    for name in ("config.json", "results.json", "table.md", "metrics.csv"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "table.md").read_text() == res["table_md"]
    saved = json.loads((out / "results.json").read_text())
    assert set(saved["sketches"]) == set(SKETCHES)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["preset"] == "smoke" and "distalign_version" in cfg
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["sketch"] for r in rows] == list(SKETCHES)
    assert all(r[f"lsq_residual_k{r['k_max']}"] for r in rows)


def test_computed_classification(smoke):
    _, res = smoke
    for name, (bc, bcd, bu) in EXPECTED.items():
        row = res["sketches"][name]
        assert (row["bc"], row["bc_discounted"], row["bu"]) == (bc, bcd, bu), name
        assert f"| {name} |" in res["table_md"]


def test_agreement_with_fig_4_1_is_reported_not_forced(smoke):
    _, res = smoke
    # standardized skewness is BC but not BU (§4.3.2 says both); the variance alone is not BU
    # although Lemma 4.3.5 (<=) with §4.3.2's "homogeneous of degree 2" implies it
    assert res["agreement"]["disagreements"] == [
        "mean_var_skewness: bu: computed False, text says True",
        "variance: bu: computed False, text says True"]
    assert res["sketches"]["mean_var_skewness"]["agrees"] is False
    assert "**NO**" in res["table_md"]
    for name, claim in FIG_4_1_CLAIMS.items():
        if name not in ("mean_var_skewness", "variance"):
            assert res["sketches"][name]["agrees"] is True, (name, claim)


def test_the_table_states_how_far_each_bu_decision_reaches(smoke):
    """k_max is the polynomial degree where one is known (complete for every k), else the
    preset's; a refutation says whether it holds for every k or only up to k_max."""
    _, res = smoke
    rows = res["sketches"]
    degrees = {"moments": 1, "normalized_moments": 1, "mean_variance": 2,
               "central_moments": 3, "exp_poly": 1, "categorical": 1, "variance": 2}
    for name, row in rows.items():
        u = row["unbiasedness"]
        assert u["k_max"] == degrees.get(name, 4), name  # smoke preset k_max = 4
        assert u["existence"]["complete"] is (name in degrees), name
    # the variance is refuted at its degree, so for every k; skewness and max only up to 4
    assert rows["variance"]["unbiasedness"]["refuted_for"] == "any k"
    assert rows["mean_var_skewness"]["unbiasedness"]["refuted_for"] == "k <= 4"
    assert rows["max"]["unbiasedness"]["refuted_for"] == "k <= 4"
    assert "| variance | ✗ | ✗ | ✗ (any k) | 2 (degree) |" in res["table_md"]
    assert "| mean_var_skewness | ✓ | ✓ | ✗ (k ≤ 4) | 4 |" in res["table_md"]


def test_unknown_preset():
    with pytest.raises(UserError, match="unknown preset"):
        run_sketch_table("huge", "/tmp/never-written", quiet=True)
