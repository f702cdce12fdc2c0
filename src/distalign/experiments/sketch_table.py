"""Fig. 4.1 recomputed: the (Bellman closed, Bellman unbiased) class of every sketch.

For each sketch of :data:`distalign.sketches.functionals.SKETCHES` we run the numerical
decisions of :mod:`distalign.sketches.checks`: closedness under B_r (gamma = 1, the
episodic setting of §4.2) and under B_{r,gamma} with gamma = 0.9 (Thm 4.3.6's discounted
remark), and unbiasedness (Def. 4.3.4) examined up to a sample size k_max per sketch: its
polynomial degree where it has one (which decides for every k, see
:func:`~distalign.sketches.checks.default_k_max`), else the preset's ``k_max``, in which case a
"not BU" holds for k <= k_max only unless another certificate covers every k; the table says
which. :data:`FIG_4_1_CLAIMS` writes down what the
dissertation *says* (Fig. 4.1 and the passages it summarises); it is the thing being checked,
never an input to a verdict. Disagreements are reported, not forced.

Outputs (``out/``): config.json, results.json (verdicts, evidence, agreement), table.md,
metrics.csv (one row per sketch with the numeric evidence).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from distalign.errors import require
from distalign.experiments.common import check_preset, default_workers, worker_pool
from distalign.io import write_config, write_csv, write_json, write_text
from distalign.progress import Progress
from distalign.sketches.checks import check_closedness, check_unbiasedness, default_k_max
from distalign.sketches.functionals import SKETCHES, make_sketch

DISCOUNT = 0.9
SEED = 20240401

PRESETS = {
    "smoke": dict(trials=6, configs=16, n_verify=20, n_mc=2000, instances=4, k_max=4,
                  ks=[1, 2, 3, 5]),
    "quick": dict(trials=40, configs=32, n_verify=300, n_mc=50_000, instances=12, k_max=5,
                  ks=[1, 2, 3, 5]),
    "paper": dict(trials=150, configs=64, n_verify=2000, n_mc=200_000, instances=40, k_max=6,
                  ks=[1, 2, 3, 4, 5]),
}

# What the dissertation states (None: not stated). "bc_discounted" is under B_{r,gamma}.
FIG_4_1_CLAIMS: dict[str, dict] = {
    "moments": dict(bc=True, bu=True, bc_discounted=True,
                    source="Fig. 4.1 (Red ∩ Blue); Thm 4.3.6 incl. discounted remark"),
    "normalized_moments": dict(bc=True, bu=True, bc_discounted=True,
                               source="§4.4 (moments rescaled); Thm 4.3.6"),
    "mean_variance": dict(bc=True, bu=True, bc_discounted=None,
                          source="§4.3.2 (mean-variance estimator); Fig. 4.1 central moments"),
    "central_moments": dict(bc=True, bu=True, bc_discounted=None,
                            source="Fig. 4.1 (Red ∩ Blue): central moments"),
    "mean_var_skewness": dict(bc=True, bu=True, bc_discounted=None,
                              source="§4.3.2 after Thm 4.3.6: 'variance or skewness are "
                                     "exactly learnable and unbiasedly estimatable'"),
    "exp_poly": dict(bc=True, bu=True, bc_discounted=False,
                     source="Thm 4.3.6; discounted: only moments (App. B.4)"),
    "categorical": dict(bc=False, bu=True, bc_discounted=False,
                        source="Fig. 4.1 (Yellow ∩ Blue^c), Rowland et al. Lemmas 3.2/4.4"),
    "max": dict(bc=True, bu=False, bc_discounted=True, source="Fig. 4.1 (A); App. B.3.2"),
    "min": dict(bc=True, bu=False, bc_discounted=True, source="Fig. 4.1 (A); App. B.3.2"),
    "quantiles": dict(bc=False, bu=False, bc_discounted=False,
                      source="Fig. 4.1 (B); Thm 4.3.3"),
    "median": dict(bc=False, bu=False, bc_discounted=False,
                   source="Fig. 4.1 (B); §4.3.2; App. B.3.3 Example 5"),
    "variance": dict(bc=False, bu=True, bc_discounted=None,
                     source="App. B.3.3 Example 2 (not mixture-consistent, so not BC by "
                            "Lemma B.3.3); BU implied, not stated: Lemma 4.3.5 (<=) with the "
                            "§4.3.2 remark 'variance is homogeneous of degree 2'"),
}


def _sym(v: bool | None) -> str:
    return {True: "✓", False: "✗", None: "?"}[v]


def _bu_cell(row: dict) -> str:
    """The BU verdict with its scope: a refutation says up to which k it holds."""
    u = row["unbiasedness"]
    if row["bu"] is False:
        scope = u["refuted_for"]
        return "✗ (any k)" if scope == "any k" else f"✗ (k ≤ {u['k_max']})"
    return _sym(row["bu"])


def classify_sketch(name: str, params: dict, seed: int = SEED) -> dict:
    """The three decisions for one sketch; top level and JSON-argumented (worker process).

    Each decision gets its own generator seeded from (seed, crc32(name), decision), so the
    result does not depend on the order or the number of workers.
    """
    sketch = make_sketch(name)
    tag = zlib.crc32(name.encode())
    rngs = [np.random.default_rng([seed, tag, i]) for i in range(3)]
    bc = check_closedness(sketch, rngs[0], trials=params["trials"], configs=params["configs"],
                          n_verify=params["n_verify"], gamma=1.0)
    bcd = check_closedness(sketch, rngs[1], trials=params["trials"],
                           configs=params["configs"], n_verify=params["n_verify"],
                           gamma=DISCOUNT)
    bu = check_unbiasedness(sketch, rngs[2], ks=tuple(params["ks"]), n_mc=params["n_mc"],
                            instances=params["instances"],
                            k_max=default_k_max(sketch, params["k_max"]))
    return {"name": name, "description": SKETCHES[name].description,
            "params": sketch.params(), "dim": sketch.dim, "linear": sketch.linear,
            "closedness": bc.to_dict(), "closedness_discounted": bcd.to_dict(),
            "unbiasedness": bu.to_dict()}


def _evidence(row: dict) -> str:
    c, u = row["closedness"], row["unbiasedness"]
    parts = []
    if c["counterexample"] is not None:
        parts.append(f"BC counterexample gap {c['counterexample']['gap']:.1e} "
                     f"(partner residual {c['counterexample']['partner_residual']:.0e})")
    elif c["operator_max_error"] is not None:
        parts.append(f"operator error {c['operator_max_error']:.0e}")
    cd = row["closedness_discounted"]
    if cd["counterexample"] is not None and c["counterexample"] is None:
        parts.append(f"γ = {DISCOUNT}: counterexample gap {cd['counterexample']['gap']:.1e}")
    ex = u["existence"]
    res = ex["max_rel_residual"][-1]
    if ex["k_min_unbiased"] is not None:
        parts.append(f"lsq residual {res:.0e}, solvable from k = {ex['k_min_unbiased']}")
    else:
        parts.append(f"lsq residual {res:.1e} at k = {ex['k'][-1]}")
        if (ex.get("split_gap") or 0.0) > 1e-6:
            parts.append(f"target moves by {ex['split_gap']:.1e} between equal-sketch states")
    if u["estimator_mc"] is not None:
        parts.append(f"estimator max |z| {u['estimator_mc']['max_abs_z']:.1f} "
                     f"(crit {u['estimator_mc']['z_crit']:.1f})")
    elif u["plugin_bias"]:
        k1 = min(u["plugin_bias"])
        parts.append(f"plug-in bias {u['plugin_bias'][k1]:.2f} at k = {k1}")
    return "; ".join(parts)


def _table(rows: dict[str, dict]) -> str:
    lines = [f"| sketch | BC computed | BC computed (γ = {DISCOUNT}) | BU computed | k_max | "
             "Fig. 4.1 says (BC, BU, BC γ<1) | agrees | evidence |",
             "|---|---|---|---|---|---|---|---|"]
    for name, row in rows.items():
        cl = row["claim"]
        claim = f"{_sym(cl['bc'])}, {_sym(cl['bu'])}, {_sym(cl['bc_discounted'])}"
        agree = {True: "yes", False: "**NO**", None: "n/a"}[row["agrees"]]
        u = row["unbiasedness"]
        kmax = f"{u['k_max']}" + (" (degree)" if u["existence"]["complete"] else "")
        lines.append(f"| {name} | {_sym(row['bc'])} | {_sym(row['bc_discounted'])} | "
                     f"{_bu_cell(row)} | {kmax} | {claim} | {agree} | {_evidence(row)} |")
    lines.append("")
    lines.append("✓ decided true, ✗ decided false (certificate or counterexample), "
                 "? undecided / not stated. 'agrees' compares only what the text states. "
                 "BU is examined for estimators of k = 1..k_max sampled sketches; "
                 "'(degree)': k_max is the sketch's polynomial degree in the law, which "
                 "decides for every k. ✗ (k ≤ k_max): no unbiased estimator from up to k_max "
                 "samples; ✗ (any k): from any number (a degree-complete refutation, or the "
                 "target moves while every sampled sketch keeps its law).")
    return "\n".join(lines) + "\n"


def _agreement(row: dict, claim: dict) -> tuple[bool | None, list[str]]:
    bad, compared = [], 0
    for key in ("bc", "bu", "bc_discounted"):
        if claim[key] is None:
            continue
        compared += 1
        if row[key] != claim[key]:
            bad.append(f"{key}: computed {row[key]}, text says {claim[key]}")
    return (None if compared == 0 else not bad), bad


def _metrics_row(name: str, row: dict) -> dict:
    c, cd, u = row["closedness"], row["closedness_discounted"], row["unbiasedness"]
    mc = u["estimator_mc"] or {}
    out = {"sketch": name, "bc": row["bc"], "bc_discounted": row["bc_discounted"],
           "bu": row["bu"], "claim_bc": row["claim"]["bc"], "claim_bu": row["claim"]["bu"],
           "claim_bc_discounted": row["claim"]["bc_discounted"], "agrees": row["agrees"],
           "operator_max_error": c["operator_max_error"],
           "partners_found": c["partners_found"], "partner_attempts": c["partner_attempts"],
           "counterexample_gap": (c["counterexample"] or {}).get("gap"),
           "counterexample_gap_discounted": (cd["counterexample"] or {}).get("gap"),
           "k_min_unbiased": u["existence"]["k_min_unbiased"], "k_max": u["k_max"],
           "bu_refuted_for": u["refuted_for"],
           "estimator_max_abs_z": mc.get("max_abs_z"), "estimator_z_crit": mc.get("z_crit"),
           "estimator_exact_rel_bias": mc.get("max_exact_rel_bias")}
    for k, res in zip(u["existence"]["k"], u["existence"]["max_rel_residual"], strict=True):
        out[f"lsq_residual_k{k}"] = res
    for k, b in (u["plugin_bias"] or {}).items():
        out[f"plugin_bias_k{k}"] = b
    return out


def run_sketch_table(preset: str, out: Path, quiet: bool = False,
                     workers: int | None = None) -> dict:
    """``distalign reproduce sketch-table``: Fig. 4.1's classification, computed."""
    p = check_preset(preset, PRESETS)
    workers = default_workers() if workers is None else int(workers)
    require(workers >= 1, f"workers must be >= 1, got {workers}")
    out = Path(out)
    names = list(SKETCHES)
    write_config(out, {"experiment": "sketch_table", "preset": preset, "seed": SEED,
                       "discount": DISCOUNT, **p,
                       "sketches": {n: SKETCHES[n].description for n in names}})
    bar = Progress(len(names), "sketch table (sketches)", enabled=not quiet, every=1)
    raw: dict[str, dict] = {}
    if workers <= 1:
        for i, n in enumerate(names):
            raw[n] = classify_sketch(n, p)
            bar.update(i + 1)
    else:
        with worker_pool(workers) as pool:
            for i, res in enumerate(pool.map(classify_sketch, names, [p] * len(names))):
                raw[res["name"]] = res
                bar.update(i + 1)
    bar.close()

    rows: dict[str, dict] = {}
    disagreements = []
    for n in names:
        row = raw[n]
        row["bc"] = row["closedness"]["verdict"]
        row["bc_discounted"] = row["closedness_discounted"]["verdict"]
        row["bu"] = row["unbiasedness"]["verdict"]
        claim = FIG_4_1_CLAIMS.get(n, dict(bc=None, bu=None, bc_discounted=None, source=""))
        row["claim"] = claim
        row["agrees"], bad = _agreement(row, claim)
        disagreements += [f"{n}: {b}" for b in bad]
        rows[n] = row
    compared = [r["agrees"] for r in rows.values() if r["agrees"] is not None]
    results = {
        "preset": preset, "discount": DISCOUNT, "sketches": rows,
        "agreement": {"sketches_compared": len(compared), "sketches_agreeing": sum(compared),
                      "disagreements": disagreements},
    }
    results["table_md"] = _table(rows)
    write_text(out / "table.md", results["table_md"])
    write_csv(out / "metrics.csv", [_metrics_row(n, r) for n, r in rows.items()])
    write_json(out / "results.json", results)
    return results
