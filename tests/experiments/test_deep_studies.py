"""The chapter-3 studies at scale, at their smoke presets: outputs, statistics, CLI errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from distalign.cli import main
from distalign.experiments.deep_pqr import run_atari, run_lunarlander, run_minatar


def test_lunarlander_smoke_writes_the_contract(tmp_path):
    res = run_lunarlander("smoke", tmp_path, quiet=True, workers=1)
    for name in ("config.json", "results.json", "metrics.csv", "table.md",
                 "lunarlander_curves.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    cell = res["cells"]["LunarLander-v3/pqr"]
    assert cell["eval_steps"] == [150, 300]
    # best is the max over evaluations of each seed, then the mean over seeds
    ev = np.array([[r["eval_return"] for r in rows] for rows in _by_step(tmp_path, "pqr")])
    assert np.isclose(cell["best_mean"], ev.max(axis=0).mean())
    assert np.isclose(cell["final_mean"], ev[-1].mean())
    assert "best" in res["table_md"] and "final" in res["table_md"]
    # the ordering is by mean, each gap a Welch interval around the difference of means
    gaps = res["ordering"]["LunarLander-v3"]["final"]
    finals = {a: np.mean(res["cells"][f"LunarLander-v3/{a}"]["final"]) for a in ("pqr", "qrdqn")}
    (gap,) = gaps
    assert finals[gap["above"]] >= finals[gap["below"]]
    assert np.isclose(gap["difference"], finals[gap["above"]] - finals[gap["below"]])
    assert gap["low"] <= gap["difference"] <= gap["high"]
    assert gap["resolved"] == (gap["low"] > 0)
    assert "95 % intervals and ordering" in res["table_md"]


def test_a_study_reports_its_finished_cells_before_the_rest(tmp_path, monkeypatch):
    import signal

    from distalign import stopping
    from distalign.experiments import deep_pqr

    real = deep_pqr.train_cell

    def stopped_at_qrdqn(**kw):  # the second cell is stopped before it finishes
        if kw["algo"] == "qrdqn":
            raise stopping.StopRequested(signal.SIGTERM)
        return real(**kw)

    # a part's digest names its function: the stand-in keeps the cell's, so the rerun reuses
    # the part it wrote
    stopped_at_qrdqn.__qualname__ = real.__qualname__
    monkeypatch.setattr(deep_pqr, "train_cell", stopped_at_qrdqn)
    with pytest.raises(stopping.StopRequested):
        run_lunarlander("smoke", tmp_path, quiet=True, workers=1)
    partial = json.loads((tmp_path / "results.json").read_text())
    assert not partial["complete"] and partial["pending"] == ["LunarLander-v3__qrdqn"]
    assert set(partial["cells"]) == {"LunarLander-v3/pqr"} and "ordering" not in partial
    pqr = partial["cells"]["LunarLander-v3/pqr"]
    table = (tmp_path / "table.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| LunarLander-v3"))
    assert row.endswith(" | – |") and f"{pqr['final_mean']:.1f} ± " in row
    assert "not finished yet: LunarLander-v3__qrdqn" in table
    assert {r[0]["eval_return"] for r in _by_step(tmp_path, "qrdqn")} == set()
    assert len(_by_step(tmp_path, "pqr")) == 2
    assert (tmp_path / "lunarlander_curves.png").stat().st_size > 0

    monkeypatch.setattr(deep_pqr, "train_cell", real)  # the rerun finishes the study
    res = run_lunarlander("smoke", tmp_path, quiet=True, workers=1)
    assert res["complete"] and not res["pending"] and "ordering" in res
    assert res["cells"]["LunarLander-v3/pqr"] == pqr  # reloaded from its part
    assert "not finished yet" not in (tmp_path / "table.md").read_text()


def test_lunarlander_paper_blocks_holds_the_target_fixed_over_each_block_of_updates():
    """The zoo's reading of Table A.1's LunarLander column: 256 updates every 256 steps,
    the target copied between blocks, so within a block every update sees one target."""
    from distalign.distributional.agent import QuantileAgent
    from distalign.distributional.config import PRESETS, AgentConfig
    from distalign.experiments.deep_pqr import STUDY_PRESETS

    blocks, paper = STUDY_PRESETS["lunarlander"]["paper-blocks"], \
        STUDY_PRESETS["lunarlander"]["paper"]
    assert {k: v for k, v in blocks.items() if k != "agent"} == \
        {k: v for k, v in paper.items() if k != "agent"}
    values = {**PRESETS["lunarlander"], **blocks["agent"], "start_steps": 16,
              "batch_size": 8, "hidden": (16,), "n_quantiles": 8, "memory_size": 64}
    cfg = AgentConfig(algo="qrdqn", **values)
    assert (cfg.update_interval, cfg.gradient_steps, cfg.target_update_interval) == (256, 256, 1)
    import gymnasium as gym

    space = gym.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    agent = QuantileAgent([cfg], space, 2, [0], capacity=600)
    seen = []
    real = agent.update

    def update():
        seen.append((agent.t, [p.detach().clone() for p in agent.target_net.parameters()]))
        return real()

    agent.update = update
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (1, 3)).astype(np.float32)
    for _ in range(512):
        nxt = rng.uniform(-1, 1, (1, 3)).astype(np.float32)
        agent.observe(obs, agent.act(obs), np.ones(1, np.float32), nxt, np.zeros(1, bool))
        obs = nxt
    assert [t for t, _ in seen] == [256] * 256 + [512] * 256
    first, second = seen[:256], seen[256:]
    for block in (first, second):  # one target for the whole block
        assert all(all(torch.equal(a, b) for a, b in zip(block[0][1], w, strict=True))
                   for _, w in block)
    assert not all(torch.equal(a, b) for a, b in zip(first[0][1], second[0][1], strict=True))


def _by_step(out, algo):
    import csv

    with open(out / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["algo"] == algo]
    steps = sorted({int(r["step"]) for r in rows})
    return [[{"eval_return": float(r["eval_return"])} for r in rows if int(r["step"]) == s]
            for s in steps]


def test_minatar_smoke_trains_iqn_and_pqr_on_the_conv_torso(tmp_path):
    res = run_minatar("smoke", tmp_path, quiet=True, workers=1)
    assert set(res["cells"]) == {"minatar:breakout/pqr", "minatar:breakout/iqn"}
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["preset"] == "smoke" and cfg["cells"] == ["minatar:breakout"]
    assert (tmp_path / "minatar_curves.png").stat().st_size > 0


def test_atari_smoke_reports_human_normalised_scores_and_table(tmp_path):
    res = run_atari("smoke", tmp_path, quiet=True, workers=1, overrides={"games": ["pong"]})
    best = res["cells"]["atari:Pong:noops/pqr"]["best_mean"]
    hns = res["human_normalized_best"]["PQR"]["mean"][0]
    assert np.isclose(hns, (best + 20.7) / (14.6 + 20.7))
    table = res["table_md"]
    assert "| Pong" in table and "Breakout" not in table  # only the games that were run
    assert "21.0" in table  # the reported PQR column of Table A.2
    assert "IQM" in table and "optimality gap" in table
    assert (tmp_path / "atari_curves.png").stat().st_size > 0


@pytest.mark.parametrize("argv, message", [
    (["reproduce", "nchain", "--preset", "smoke", "--protocol", "sticky"], "apply to"),
    (["reproduce", "atari", "--preset", "smoke", "--protocol", "v5"], "protocol"),
    (["reproduce", "atari", "--preset", "smoke", "--games", "NotAGame"], "NotAGame"),
])
def test_reproduce_atari_bad_options(tmp_path, capsys, argv, message):
    """Refused with exit status 2 and one line, whether argparse (a closed set of choices)
    or the study itself refuses it."""
    try:
        code = main([*argv, "--out", str(tmp_path), "--quiet"])
    except SystemExit as e:
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("distalign: error:") and message in err and len(err.splitlines()) == 1
