"""``reproduce ppl-metaworld`` end to end at its smoke preset (generation, training, tables)."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("metaworld")

from distalign.cli import main  # noqa: E402


def test_smoke_study_follows_the_contract(tmp_path):
    assert main(["reproduce", "ppl-metaworld", "--preset", "smoke", "--out", str(tmp_path),
                 "--quiet", "--workers", "2"]) == 0
    for name in ("config.json", "metrics.csv", "results.json", "table.md",
                 "learning_curves.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    res = json.loads((tmp_path / "results.json").read_text())
    assert len(res["cells"]) == 2 * 5  # kinds x methods
    for cell in res["cells"].values():
        assert cell["steps"] == [30, 60] and 0.0 <= cell["final_mean"] <= 1.0
    assert (tmp_path / "data" / "button-press-v3_heterogeneous_dense" / "dataset.npz").exists()
