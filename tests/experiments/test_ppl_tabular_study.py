"""``reproduce ppl-tabular`` end to end at its smoke preset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from distalign.cli import main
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
    assert len(files) == 2 * 2 * 2 * 2 * 2  # rules x MDPs x kinds x pairings x seeds
    segments, pairs, meta = load_dataset(files[0])
    assert segments.label_kind == "categorical" and meta["alpha"] == 0.1
    assert "regret" in segments.scores


def test_every_cell_is_filled_and_preferences_help(smoke):
    _, res = smoke
    for entry in res["mdps"].values():
        ppl, bc = [], []
        for kind in ("homogeneous", "heterogeneous"):
            for pairing in ("dense", "sparse"):
                cell = entry["main"]["deterministic"][kind][pairing]
                assert set(cell) == {"bc", "sft", "cpl", "dpo", "ppl", "ppl-det", "ppl-exact"}
                ppl.append(cell["ppl"]["normalized_return"]["mean"])
                bc.append(cell["bc"]["normalized_return"]["mean"])
                assert all(np.isfinite(c["kl_star"]["mean"]) for c in cell.values())
        assert np.mean(ppl) > np.mean(bc) + 0.2
