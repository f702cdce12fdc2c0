"""``reproduce ppl-tabular`` and ``reproduce ppl-mismatch`` end to end at their smoke presets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from distalign.cli import main
from distalign.experiments.ppl_tabular import GRID_VARIANTS, MAIN_VARIANTS
from distalign.preference.data import load_dataset


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppl")
    assert main(["reproduce", "ppl-tabular", "--preset", "smoke", "--out", str(out), "--quiet",
                 "--workers", "2"]) == 0
    return out, json.loads((out / "results.json").read_text())


def test_contract_and_datasets(smoke):
    out, res = smoke
    for name in ("config.json", "metrics.csv", "results.json", "table.md",
                 "table5_2_tabular.png"):
        assert (out / name).stat().st_size > 0, name
    files = sorted((out / "datasets").glob("*/*.npz"))
    assert len(files) == 2 * 1 * 2 * 2 * 2  # rules x MDPs x kinds x pairings x seeds
    segments, pairs, meta = load_dataset(files[0])
    assert segments.label_kind == "categorical" and meta["alpha"] == 0.1
    assert {"regret", "advantage"} <= set(segments.scores)


def test_every_cell_is_filled_and_preferences_help(smoke):
    _, res = smoke
    for entry in res["mdps"].values():
        ppl, bc = [], []
        for kind in ("homogeneous", "heterogeneous"):
            for pairing in ("dense", "sparse"):
                cell = entry["main"]["deterministic"][kind][pairing]
                assert set(cell) == set(MAIN_VARIANTS)
                ppl.append(cell["ppl"]["normalized_return"]["mean"])
                bc.append(cell["bc"]["normalized_return"]["mean"])
                assert all(np.isfinite(c["kl_star"]["mean"]) for c in cell.values())
        assert np.mean(ppl) > np.mean(bc) + 0.2
        # the lam = 1 column: every lam-dependent method (one contrast: they coincide there)
        assert set(entry["lambda1"]["deterministic"]) == {"cpl", "ppl", "ppl-det", "ppl-exact"}


def test_grid_covers_labels_designs_contrasts_and_lambdas(smoke):
    out, res = smoke
    grid = res["grid"]
    assert set(grid) == {"eps-mix", "state-local", "downstream", "fork"}
    for by_model in grid.values():
        assert set(by_model) == {"regret", "advantage"}
        for model, by_pairing in by_model.items():
            for by_lam in by_pairing.values():
                for lam, variants in GRID_VARIANTS.items():
                    assert set(by_lam[str(lam)]) == set(variants)
                mm = by_lam["0.5"]["cpl"]["mismatch"]["mean"]
                # CPL's own (advantage) labels never contradict it at pi*
                assert mm == 0.0 if model == "advantage" else 0.0 <= mm <= 1.0
    hidden = grid["downstream"]["regret"]["dense"]["0.5"]["cpl"]["mismatch"]["mean"]
    mixed = grid["eps-mix"]["regret"]["dense"]["0.5"]["cpl"]["mismatch"]["mean"]
    assert hidden > mixed + 0.1
    assert "Grid: label model" in (out / "table.md").read_text()


def test_mismatch_study(tmp_path):
    out = tmp_path / "mm"
    assert main(["reproduce", "ppl-mismatch", "--preset", "smoke", "--out", str(out),
                 "--quiet", "--workers", "2"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert (out / "ppl_minus_cpl_vs_mismatch.png").stat().st_size > 0
    pts = res["points"]
    assert {e["family"] for e in pts.values()} == {"eps-mix", "state-local", "downstream",
                                                   "fork"}
    assert pts["downstream d=6"]["mismatch"]["mean"] > pts["downstream d=0"]["mismatch"][
        "mean"] + 0.1
    for e in pts.values():  # the reported difference is the paired per-seed difference
        d = e["ppl_minus_cpl"]["ppl-sym@0.5"]["normalized_soft_return"]
        assert np.isfinite(d["mean"]) and len(d["per_seed"]) == 2
        assert d["mean"] == pytest.approx(np.mean(d["per_seed"]))
    # resumable: a rerun into the same directory recomputes nothing and reproduces the table
    table = (out / "table.md").read_text()
    assert main(["reproduce", "ppl-mismatch", "--preset", "smoke", "--out", str(out),
                 "--quiet", "--workers", "1"]) == 0
    assert (out / "table.md").read_text() == table
