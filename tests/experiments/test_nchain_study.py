"""The N-Chain study end to end at its smoke preset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from distalign.cli import main


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("nchain")
    assert main(["reproduce", "nchain", "--preset", "smoke", "--out", str(out), "--quiet",
                 "--workers", "2"]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_outputs_follow_the_contract(smoke):
    out, res = smoke
    for name in ("config.json", "metrics.csv", "results.json", "table.md",
                 "fig3_5_densities.png", "fig3_6_optimal_counts.png"):
        assert (out / name).stat().st_size > 0, name
    assert set(res["algorithms"]) == {"qrdqn", "dltv", "pdltv", "pqr"}
    for algo in res["algorithms"].values():
        for cell in algo["settings"].values():
            counts = np.array(cell["counts"])
            assert len(counts) == 2 and ((0 <= counts) & (counts <= res["oracle_count"])).all()
            assert cell["mean"] == pytest.approx(counts.mean())


def test_dltv_is_one_sided_and_pqr_is_not(smoke):
    """The chapter's mechanism, which a wrong criterion breaks: DLTV's variance bonus pulls it
    to the high-variance right end (few LEFT actions), PQR's randomised criterion does not."""
    _, res = smoke

    def left(algo):
        return np.mean([c["mean"] for c in res["algorithms"][algo]["settings"].values()])

    assert left("dltv") < 0.5 * left("pqr")
    assert left("dltv") < 0.5 * left("qrdqn")


def test_rerun_resumes_from_parts(smoke, capsys):
    out, res = smoke
    assert main(["reproduce", "nchain", "--preset", "smoke", "--out", str(out), "--quiet"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["algorithms"] == res["algorithms"]
