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
    assert all(r["lsq_residual_k4"] for r in rows)


def test_computed_classification(smoke):
    _, res = smoke
    for name, (bc, bcd, bu) in EXPECTED.items():
        row = res["sketches"][name]
        assert (row["bc"], row["bc_discounted"], row["bu"]) == (bc, bcd, bu), name
        assert f"| {name} |" in res["table_md"]


def test_agreement_with_fig_4_1_is_reported_not_forced(smoke):
    _, res = smoke
    # the one disagreement: standardized skewness is BC but not BU (§4.3.2 says both)
    assert res["agreement"]["disagreements"] == [
        "mean_var_skewness: bu: computed False, text says True"]
    assert res["sketches"]["mean_var_skewness"]["agrees"] is False
    assert "**NO**" in res["table_md"]
    for name, claim in FIG_4_1_CLAIMS.items():
        if name != "mean_var_skewness":
            assert res["sketches"][name]["agrees"] is True, (name, claim)


def test_unknown_preset():
    with pytest.raises(UserError, match="unknown preset"):
        run_sketch_table("huge", "/tmp/never-written", quiet=True)
