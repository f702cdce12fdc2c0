"""``reproduce ppl-mismatch``: PPL - CPL against the likelihood-mismatch rate (§5.2.1, Fig. 5.3).

Chapter 5's claim is conditional: CPL reads every segment as if pi* had produced it, so when
the preference labels come from the regret of the segment's *own* behaviour policy (§5.2.2),
CPL's model is wrong on some pairs, and PPL, which is told the behaviour policy, should gain
the more the more pairs that are. This study makes that a curve.

The mismatch rate of a dataset is the fraction of its comparisons on which CPL's logit at
pi_psi = pi* (sum_t log pi*(a_t|s_t), first minus second, lam = 1) disagrees in sign with the
label (:func:`distalign.preference.tabular.mismatch_rate`). Behaviour designs of
:mod:`distalign.envs.mismatch`, each swept along one knob, move it from about 0 to above 30 %:

* ``eps-mix``: the original testbed, (1 - eps) pi* + eps worst with eps = 0.2 / 0.8, on the
  random MDP and the gridworld (no knob);
* ``state-local``: pi* and three policies that are worst in a random ``fraction`` of the
  states (knob: the fraction, 1 = worst everywhere);
* ``downstream``: a layered ring, segments starting at layer 0, pi* and policies that are pi*
  before layer ``from_layer`` and bad from there on (knob: ``from_layer``; at T the
  suboptimality lies wholly beyond the segments);
* ``fork``: Fig. 5.3 as an exact MDP, 2-step segments (knob: the fork's outcome noise).

Every point trains CPL(lam), PPL(lam, L) with both contrasts, and the exact regret model
(PPL-exact) with both contrasts at lam = 0.5 (Table C.3), and CPL, PPL and PPL-exact at
lam = 1, on the same data per seed (deterministic regret labels, dense pairs). Reported: the
paired per-seed differences PPL - CPL of the normalised soft return and of KL(pi* || pi-hat)
(mean and 95 % t-interval over seeds) against the measured mismatch rate.
"""

from __future__ import annotations

from pathlib import Path

from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import n_seeds, pyplot
from distalign.experiments.ppl_tabular import (
    ALPHA,
    DOWNSTREAM_EPS,
    KINDS,
    VARIANT_LABELS,
    VARIANTS,
    cell_job,
)
from distalign.experiments.stats import t_interval
from distalign.io import save_figure, write_config, write_csv, write_json, write_text
from distalign.preference.tabular import TabularConfig

RANDOM = {"kind": "random", "S": 20, "A": 4, "gamma": 0.9}
GRIDWORLD = {"kind": "gridworld", "n": 5, "gamma": 0.9, "slip": 0.2}
#: lam -> variants trained at each point; PPL - CPL is taken at the same lam
VARIANTS_BY_LAM = {0.5: ("cpl", "ppl", "ppl-sym", "ppl-exact", "ppl-exact-sym"),
                   1.0: ("cpl", "ppl", "ppl-exact")}
METRICS = ("normalized_soft_return", "kl_star")

PRESETS = {
    "smoke": {"seeds": 2, "T": 6, "M": 48, "steps": 40,
              "points": {"eps-mix": [None], "state-local": [0.25], "downstream": [0, 6],
                         "fork": [0.4]},
              "variants": {0.5: ("cpl", "ppl-sym")}},
    "quick": {"seeds": 10, "T": 16, "M": 256, "steps": 1500,
              "points": {"eps-mix": [None, "gridworld"], "state-local": [0.25, 0.1],
                         "downstream": [0, 8, 15, 16], "fork": [0.0, 0.3, 0.45]},
              "variants": VARIANTS_BY_LAM},
    "paper": {"seeds": 20, "T": 16, "M": 512, "steps": 3000,
              "points": {"eps-mix": [None, "gridworld"],
                         "state-local": [1.0, 0.75, 0.5, 0.25, 0.1, 0.05],
                         "downstream": [0, 2, 4, 6, 8, 10, 12, 14, 16],
                         "fork": [0.0, 0.1, 0.2, 0.3, 0.35, 0.4, 0.45]},
              "variants": VARIANTS_BY_LAM},
}


def point(family: str, knob, T: int) -> tuple[str, dict, dict | str, int]:
    """(name, MDP spec, behaviour design, segment length) of one point of the curve."""
    if family == "eps-mix":
        spec = GRIDWORLD if knob == "gridworld" else RANDOM
        return f"eps-mix {spec['kind']}", spec, "heterogeneous", T
    if family == "state-local":
        return (f"state-local f={knob:g}", RANDOM,
                {"family": "state-local", "fraction": float(knob), "n": 3}, T)
    if family == "downstream":
        spec = {"kind": "ring", "layers": 2 * T, "width": 4, "A": 4, "gamma": 0.9}
        return (f"downstream d={int(knob)}", spec,
                {"family": "downstream", "from_layer": int(knob), "eps": list(DOWNSTREAM_EPS),
                 "start": "episode"}, T)
    spec = {"kind": "fork", "noise": float(knob), "tail": 1, "gamma": 0.9}
    return f"fork p={knob:g}", spec, {"family": "fork"}, 2


def run_ppl_mismatch(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                     overrides: dict | None = None) -> dict:
    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    seeds, T, M = list(range(int(p["seeds"]))), int(p["T"]), int(p["M"])
    variants = {float(k): tuple(v) for k, v in p["variants"].items()}
    jobs, cells, points = [], [], []
    for family, knobs in p["points"].items():
        for knob in knobs:
            name, spec, kind, seg_T = point(family, knob, T)
            points.append((family, knob, name))
            for lam, vs in variants.items():
                for variant in vs:
                    method, contrast = VARIANTS[variant]
                    cfg = {"steps": int(p["steps"]), "lookahead": min(4, seg_T - 1),
                           "lam": lam, "contrast": contrast}
                    key = f"{name}__{lam}__{variant}".replace(" ", "_").replace("=", "")
                    key = key.replace(".", "p")
                    jobs.append(Job(key, cell_job, dict(
                        mdp_spec=spec, kind=kind, pairing="dense", method=method, cfg=cfg,
                        seeds=seeds, T=seg_T, M=M, flip=0.0, dataset_dir=None,
                        label_rule="deterministic", label_model="regret")))
                    cells.append((name, lam, variant, key))
    write_config(out, {"study": "ppl-mismatch", "preset": preset, **p, "alpha": ALPHA,
                       "eps_mix": KINDS["heterogeneous"],
                       "training": TabularConfig(steps=int(p["steps"])).__dict__})
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "ppl-mismatch")

    results: dict = {"preset": preset, "seeds": seeds, "T": T, "M": M,
                     "labels": "deterministic regret labels, dense pairs", "points": {}}
    rows = []
    by = {(name, lam, variant): res[key] for name, lam, variant, key in cells}
    for family, knob, name in points:
        entry = {"family": family, "knob": knob, "methods": {}, "ppl_minus_cpl": {}}
        mm = None
        for lam, vs in variants.items():
            cpl = by[(name, lam, "cpl")]
            mm = cpl["mismatch"]
            for variant in vs:
                r = by[(name, lam, variant)]
                entry["methods"][f"{variant}@{lam:g}"] = {
                    k: dict(zip(("mean", "ci95"), t_interval(r[k]), strict=True)) for k in METRICS}
                if variant == "cpl":
                    continue
                diff = {k: dict(zip(("mean", "ci95"), t_interval(r[k] - cpl[k]), strict=True))
                        | {"per_seed": (r[k] - cpl[k]).tolist()} for k in METRICS}
                entry["ppl_minus_cpl"][f"{variant}@{lam:g}"] = diff
                rows.append({"point": name, "family": family, "knob": knob, "lam": lam,
                             "variant": variant,
                             "mismatch_mean": float(mm.mean()),
                             **{f"delta_{k}_{s}": diff[k][s] for k in METRICS
                                for s in ("mean", "ci95")}})
        entry["mismatch"] = dict(zip(("mean", "ci95"), t_interval(mm), strict=True))
        results["points"][name] = entry
    write_csv(out / "metrics.csv", rows)
    results["table_md"] = _table(results, variants)
    write_text(out / "table.md", results["table_md"])
    _figure(results, variants, out)
    write_json(out / "results.json", results)
    return results


def _pm(c: dict, digits: int = 3) -> str:
    return f"{c['mean']:+.{digits}f} ± {c['ci95']:.{digits}f}"


def _table(results: dict, variants: dict) -> str:
    from scipy.stats import spearmanr

    cols = [f"{v}@{lam:g}" for lam, vs in variants.items() for v in vs if v != "cpl"]
    names = {c: f"{VARIANT_LABELS[c.split('@')[0]]}, λ={c.split('@')[1]}" for c in cols}
    refs = [f"cpl@{lam:g}" for lam in variants]
    lines = [f"# PPL − CPL against the likelihood-mismatch rate ({len(results['seeds'])} "
             f"seeds, {results['labels']}, T = {results['T']} (fork: 2), M = {results['M']})",
             "", "Paired per-seed differences PPL − CPL at the same λ, mean ± 95 % t-interval; "
             "CPL's own value for reference. Mismatch: the fraction of comparisons on which "
             "CPL's logit at π* disagrees with the label. Last row: Spearman's rank "
             "correlation of the difference with the mismatch rate over the points.", ""]
    pts = sorted(results["points"].items(), key=lambda kv: kv[1]["mismatch"]["mean"])
    for key, title in (("normalized_soft_return", "Δ normalised soft return (> 0: PPL better)"),
                       ("kl_star", "Δ KL(π* ‖ π̂) (< 0: PPL closer to π*)")):
        lines += [f"## {title}", "",
                  "| point | mismatch | " + " | ".join(f"CPL λ={r.split('@')[1]}" for r in refs)
                  + " | " + " | ".join(names[c] for c in cols) + " |",
                  "|---|---|" + "---|" * (len(refs) + len(cols))]
        for name, e in pts:
            lines.append(f"| {name} | {e['mismatch']['mean']:.3f} | "
                         + " | ".join(f"{e['methods'][r][key]['mean']:.3f} ± "
                                      f"{e['methods'][r][key]['ci95']:.3f}" for r in refs)
                         + " | " + " | ".join(_pm(e["ppl_minus_cpl"][c][key]) for c in cols)
                         + " |")
        x = [e["mismatch"]["mean"] for _, e in pts]
        rho = []
        for c in cols:
            y = [e["ppl_minus_cpl"][c][key]["mean"] for _, e in pts]
            rho.append(f"{spearmanr(x, y)[0]:+.2f}" if len(pts) >= 3 else "–")
        lines += ["| Spearman ρ(mismatch, Δ) | | " + " | " * len(refs) + " | ".join(rho) + " |",
                  ""]
    return "\n".join(lines) + "\n"


def _figure(results: dict, variants: dict, out: Path) -> None:
    """ppl_minus_cpl_vs_mismatch.png: PPL - CPL against the measured mismatch rate.

    A difference can have either sign, so the table's symmetric 95 % t-interval of the mean
    is the right bar here and the figure uses it too (the legend says so). Constrained layout
    and a suptitle replace tight_layout and a loose fig.text, which overlapped the panels;
    the title carries the preset and the seeds."""
    plt = pyplot()

    cols = [f"{v}@{lam:g}" for lam, vs in variants.items() for v in vs if v != "cpl"]
    panels = [("practical PPL", [c for c in cols if not c.startswith("ppl-exact")]),
              ("PPL-exact (regret model)", [c for c in cols if c.startswith("ppl-exact")])]
    panels = [pn for pn in panels if pn[1]]
    fig, axes = plt.subplots(2, len(panels), figsize=(6.5 * len(panels), 7), squeeze=False,
                             layout="constrained")
    markers = {"eps-mix": "o", "state-local": "s", "downstream": "^", "fork": "D"}
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for row, (key, ylabel) in enumerate((("normalized_soft_return", "Δ normalised soft return"),
                                         ("kl_star", "Δ KL(π* ‖ π̂)"))):
        for col, (title, series) in enumerate(panels):
            ax = axes[row][col]
            for i, c in enumerate(series):
                label = f"{VARIANT_LABELS[c.split('@')[0]]}, λ={c.split('@')[1]}"
                for fam, mk in markers.items():
                    pts = [e for e in results["points"].values() if e["family"] == fam]
                    if not pts:
                        continue
                    x = [e["mismatch"]["mean"] for e in pts]
                    y = [e["ppl_minus_cpl"][c][key]["mean"] for e in pts]
                    err = [e["ppl_minus_cpl"][c][key]["ci95"] for e in pts]
                    ax.errorbar(x, y, yerr=err, fmt=mk, color=colors[i % len(colors)],
                                alpha=0.85, ms=5, capsize=2, label=label)
                    label = None
            ax.axhline(0, color="k", lw=0.6)
            ax.set_xlabel("mismatch rate (CPL at π* vs label)")
            ax.set_ylabel(f"{ylabel}, PPL − CPL")
            ax.set_xlim(left=0)
            if row == 0:
                ax.set_title(title)
                ax.legend(fontsize=7, title="bars: 95% t-interval of the mean",
                          title_fontsize=7)
    fig.suptitle(f"PPL − CPL against the mismatch rate; preset {results['preset']}, "
                 f"{n_seeds(len(results['seeds']))}\n"
                 "markers: ○ eps-mix  □ state-local  △ downstream  ◇ fork", fontsize=10)
    save_figure(fig, out / "ppl_minus_cpl_vs_mismatch.png")
    plt.close(fig)
