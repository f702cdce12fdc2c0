"""``reproduce nchain-design`` at its smoke preset, and the DLTV bonus-vs-gap computation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from distalign.cli import main
from distalign.distributional import criteria as C
from distalign.envs.nchain import START_STATE, NChainSpec, optimal_q, return_law
from distalign.experiments.nchain_design import (
    PRESETS,
    design_cells,
    dltv_preference,
    exact_quantiles,
)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("design")
    assert main(["reproduce", "nchain-design", "--preset", "smoke", "--out", str(out),
                 "--quiet", "--workers", "2"]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_smoke_writes_every_output(smoke):
    out, res = smoke
    for name in ("config.json", "metrics.csv", "results.json", "table.md",
                 "design_counts.png", "dltv_readings.png"):
        assert (out / name).stat().st_size > 0, name
    assert len(res["cells"]) == len(design_cells(PRESETS["smoke"])) == 3
    inits = {c["init"] for c in res["cells"]}
    assert inits == {"torch", "dopamine"}
    readings = {(r["algo"], r["reading"].split(" ")[0]) for r in res["readings"]}
    assert ("dltv", "c=5") in readings and ("pdltv", "t=samples") in readings
    assert "Bonus vs gap" in (out / "table.md").read_text()


def test_every_run_of_the_design_has_its_own_seed(smoke):
    """Independent replicates per (algorithm, cell): no two runs share a seed."""
    _, res = smoke
    seeds = [s for c in res["cells"] for a in c["algorithms"].values() for s in a["seeds"]]
    assert len(set(seeds)) == len(seeds)


def test_factorial_and_one_at_a_time_designs():
    p = dict(design="factorial", widths=[1, 2], lrs=[0.1, 0.2], inits=["torch", "dopamine"],
             base=(1, 0.1, "torch"))
    assert len(design_cells(p)) == 8
    cells = design_cells({**p, "design": "one_at_a_time"})
    assert cells[0] == (1, 0.1, "torch") and len(cells) == 4
    assert sum(c != cells[0] for c in cells) == 3


def test_exact_quantiles_are_the_laws_midpoint_quantiles():
    q = exact_quantiles((5.0, 13.0), 1, 200)
    law = return_law(NChainSpec(), 0.9, START_STATE, 1)
    assert q.mean() == pytest.approx(law.mean(), abs=1e-3)
    assert (np.diff(q) >= 0).all()


def test_dltv_preference_against_a_direct_evaluation():
    """The crossover step is where DLTV's criterion, evaluated with the library's own
    functions on the exact quantiles, turns to LEFT and stays there."""
    r = dltv_preference((5.0, 13.0), 5.0)
    ql = torch.as_tensor(exact_quantiles((5.0, 13.0), 0))
    qr = torch.as_tensor(exact_quantiles((5.0, 13.0), 1))
    q = torch.stack([ql, qr])

    def score(t):
        coef = C.dltv_coefficient(torch.tensor(float(t)), 5.0)
        return C.quantile_mean(q) + coef * C.dltv_spread(q)

    t = r["dltv_left_from"]
    assert t is not None and 501 < t < 20_000
    assert score(t)[0] > score(t)[1] and score(t - 1)[0] < score(t - 1)[1]
    assert r["gap"] == pytest.approx(optimal_q(NChainSpec(), 0.9)[2, 0]
                                     - optimal_q(NChainSpec(), 0.9)[2, 1], abs=1e-3)
    # a larger c or a slower clock can only push the crossover later
    assert dltv_preference((5.0, 13.0), 50.0)["dltv_left_from"] is None
    fast = dltv_preference((5.0, 13.0), 50.0, clock="samples")["dltv_left_from"]
    assert fast is not None and fast < 20_000
    assert dltv_preference((5.0, 13.0), 0.0)["dltv_left_share"] == 1.0
    assert 0.5 < r["pdltv_left_share"] < 1.0
