"""The N-Chain studies end to end at their smoke presets, and the pieces they are built of."""

from __future__ import annotations

import json

import numpy as np
import pytest

from distalign.cli import main
from distalign.envs.nchain import LEFT, RIGHT, NChainEnv, NChainSpec, optimal_q
from distalign.experiments.nchain import (
    COUNTS,
    PRIMARY,
    bootstrap_mean_ci,
    end_of_run,
    oracle_counts,
    run_seed,
)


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
    oracle = res["oracle"]
    for algo in res["algorithms"].values():
        for cell in algo["settings"].values():
            counts = {k: np.array(cell["counts"][k]["per_run"]) for k in COUNTS}
            for k, v in counts.items():
                assert len(v) == 2 and ((0 <= v) & (v <= oracle[k])).all(), k
                assert cell["counts"][k]["mean"] == pytest.approx(v.mean())
                lo, hi = cell["counts"][k]["ci95"]
                assert v.min() <= lo <= hi <= v.max()
            # LEFT in s1-s3 is part of LEFT anywhere; each s0 episode took one of its steps
            assert (counts["left_interior"] <= counts["left_all"]).all()
            assert (counts["left_interior"] + counts["s0_episodes"] <= counts["left_or_end"]).all()
            eor = cell["end_of_run"]
            assert len(eor["settled_left"]) == len(eor["q_check"]) == 2
    table = (out / "table.md").read_text()
    assert "LEFT in s1-s3 (primary)" in table and "episodes ending in s0" in table


def test_claimed_ordering_is_tested_pair_by_pair(smoke):
    """Each claimed difference is the two cells' mean difference with a Welch interval
    (recomputed from the per-run counts by scipy), and the verdict follows the interval."""
    from scipy import stats as sps

    out, res = smoke
    comps = res["comparisons"][PRIMARY]
    assert set(comps) == {"pqr-qrdqn", "pdltv-qrdqn", "qrdqn-dltv", "pqr-pdltv"}
    for pair, row in comps.items():
        a, b = pair.split("-")
        for col, v in row.items():
            x, y = (np.array(res["algorithms"][k]["settings"][col]["counts"][PRIMARY]
                             ["per_run"], dtype=float) for k in (a, b))
            assert v["difference"] == pytest.approx(x.mean() - y.mean())
            if x.std() + y.std() > 0:
                ci = sps.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
                assert (v["low"], v["high"]) == pytest.approx((ci.low, ci.high))
            assert v["verdict"] == (">" if v["low"] > 0 else "<" if v["high"] < 0 else "≈")
    assert "The chapter's ordering on count A" in (out / "table.md").read_text()


def test_dltv_is_one_sided_and_pqr_is_not(smoke):
    """The chapter's mechanism, which a wrong criterion breaks: DLTV's variance bonus pulls it
    to the high-variance right end (few LEFT actions in s1-s3), PQR's randomised criterion
    and QR-DQN's epsilon-greedy do not."""
    _, res = smoke

    def left(algo):
        cells = res["algorithms"][algo]["settings"].values()
        return np.mean([c["counts"][PRIMARY]["mean"] for c in cells])

    assert left("dltv") < 0.5 * left("pqr")
    assert left("dltv") < 0.5 * left("qrdqn")


def test_replicates_are_independent_unless_paired(smoke):
    _, res = smoke
    seeds = [tuple(c["seeds"]) for a in res["algorithms"].values()
             for c in a["settings"].values()]
    flat = [s for t in seeds for s in t]
    assert len(set(flat)) == len(flat)  # no two runs of the study share a seed
    assert run_seed(3, "pqr", (5, 13), replicates="paired") == 3
    assert run_seed(3, "pqr", (5, 13)) == run_seed(3, "pqr", (5.0, 13.0))  # a function of its key
    assert run_seed(3, "pqr", (5, 13)) != run_seed(3, "dltv", (5, 13))


def test_rerun_resumes_from_parts(smoke):
    out, res = smoke
    assert main(["reproduce", "nchain", "--preset", "smoke", "--out", str(out), "--quiet"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["algorithms"] == res["algorithms"]


def test_oracle_counts_are_what_the_optimal_agent_scores():
    """Step the real environment with LEFT always (the optimal policy) and count."""
    for steps in (1, 2, 3, 7, 300):
        env = NChainEnv()
        state, _ = env.reset(seed=0)
        counts = dict.fromkeys(COUNTS, 0)
        for _ in range(steps):
            counts["left_all"] += 1
            counts["left_interior"] += int(0 < state < 4)
            counts["s0_episodes"] += int(state == 0)
            counts["left_or_end"] += 1
            state, _, term, trunc, _ = env.step(LEFT)
            if term or trunc:
                state, _ = env.reset()
        assert counts == oracle_counts(steps), steps


def test_end_of_run_check_reads_q_star_and_the_greedy_policy():
    q = optimal_q(NChainSpec(), 0.9)[None]  # (1, S, A): the exact Q*
    wrong = q.copy()
    wrong[0, 2, RIGHT] = 9.0  # greedy goes right at s2, Q(s2, left) still exact
    off = q.copy()
    off[0, 0, 3] = 9.0  # one action of s0 learned 10 % too low
    e = end_of_run(np.concatenate([q, wrong, off]), (5.0, 13.0))
    assert e["settled_left"] == [True, False, True]
    assert e["q_check"] == [True, True, False]


def test_bootstrap_band_stays_inside_the_runs():
    v = np.array([[0, 10], [0, 20], [0, 9000], [0, 30]], dtype=float)
    lo, hi = bootstrap_mean_ci(v)
    assert (lo >= v.min(0)).all() and (hi <= v.max(0)).all() and hi[1] > lo[1]


def test_sensitivity_smoke_writes_its_figure_and_counts(tmp_path):
    from distalign.experiments.nchain import run_sensitivity

    res = run_sensitivity("smoke", tmp_path, quiet=True, workers=1)
    assert (tmp_path / "fig3_7_sensitivity.png").stat().st_size > 0
    assert len(res["algorithms"]["dltv"][f"{PRIMARY}_mean"]) == len(res["grid"])


def test_a_column_alone_is_the_full_tables_column(smoke, tmp_path):
    """Seeds depend on (algorithm, setting, replicate) only, so a study of one setting trains
    the very runs of the full table: with the full study's parts it recomputes nothing."""
    import shutil

    from distalign.experiments.nchain import run_nchain

    out, res = smoke
    shutil.copytree(out / "parts", tmp_path / "parts")
    sub = run_nchain("smoke", tmp_path, quiet=True, workers=1,
                     overrides={"settings": [(5, 13)]})
    for algo, a in sub["algorithms"].items():
        assert a["settings"]["(5,13)"] == res["algorithms"][algo]["settings"]["(5,13)"]
