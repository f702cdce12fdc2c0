"""``reproduce ppl-tabular``: chapter 5's claims on exact MaxEnt MDPs (a Table 5.2-shaped study).

Ground truth. For each MDP (a random discounted MDP and a slippery gridworld with traps) the
alpha-optimal pi* is computed by soft value iteration (alpha = 0.1, Table C.3's temperature).
Behaviour policies of graded quality mix pi* with the worst deterministic policy
(argmin_a Q*(s, a)): pi_eps = (1 - eps) pi* + eps pi_worst, eps = 0.2 ("good"), 0.5
("medium"), 0.8 ("poor"). Homogeneous data come from "medium" alone; heterogeneous data half
from "good" and half from "poor" (the spirit of §5.3.1's 20 % / 50 %-success mix, with the same
average eps).

Data. Each segment (length T) starts after a random burn-in of 0..2T steps from the start
state and carries its behaviour policy's action distribution at every visited state (the
policy label). Labels come from the regret-based model of §5.2.2: segment score
-sum_t Reg^{pi_b}(s_t, a_t) with Reg = V*(s) - Q^{pi_b}(s, a) (Eq. 5.2, soft, exact), either
deterministic (ties 1/2; what the dissertation's MetaWorld labels are) or the Bradley-Terry
probability sigma(score_1 - score_2) itself ("bt-soft"), under which the regret model is
correctly specified. Dense: M segments, pairs drawn on the fly; sparse: 8M
segments in a random perfect matching (each compared once), as CPL's 2.5k dense / 20k sparse.
Every method of a cell trains on the same data (seeded by MDP, data kind, pairing and seed),
and each seed's dataset is written to ``OUT/datasets/`` in the documented npz format.

Metrics, exact: the MaxEnt (soft, alpha = 0.1) return of the learned policy normalised so
that uniform = 0 and pi* = 1 (pi* maximises it, so it is at most 1); the same for the
entropy-free return (which a policy more deterministic than pi* can push above 1);
KL(pi* || pi-hat) averaged over pi*'s discounted state occupancy; and the mass pi-hat puts on
pi_worst's action there (CPL's likelihood mismatch shows up as mass learned from what a poor
behaviour policy happened to do in preferred segments). Mean and 95 % t-intervals over seeds.
Ablations on heterogeneous dense data: PPL's look-ahead L, and label noise (flip probability).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import stats

from distalign.envs.finite import (
    DiscountedMDP,
    gridworld,
    policy_return,
    random_discounted_mdp,
    soft_policy_evaluation,
    soft_value_iteration,
)
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.io import save_figure, write_config, write_csv, write_json, write_text
from distalign.preference.tabular import StackedData, TabularConfig, train_tabular

METHODS = ("bc", "sft", "cpl", "dpo", "ppl", "ppl-det", "ppl-exact")
LABELS = {"bc": "BC", "sft": "SFT", "cpl": "CPL(λ)", "dpo": "DPO", "ppl": "PPL(λ, L)",
          "ppl-det": "PPL-deterministic", "ppl-exact": "PPL-exact (regret model)"}
BEHAVIOURS = {"good": 0.2, "medium": 0.5, "poor": 0.8}
KINDS = {"homogeneous": (("medium", 1.0),), "heterogeneous": (("good", 0.5), ("poor", 0.5))}
RULES = ("deterministic", "bt-soft")  # hard regret labels (the MetaWorld protocol) or P itself
ALPHA = 0.1

PRESETS = {
    "smoke": {"seeds": 2, "T": 6, "M": 48, "steps": 150, "lookaheads": (0, 2),
              "noise": (0.0, 0.2), "mdps": {
                  "random": {"kind": "random", "S": 8, "A": 3, "gamma": 0.9},
                  "gridworld": {"kind": "gridworld", "n": 3, "gamma": 0.9, "slip": 0.2}}},
    "quick": {"seeds": 5, "T": 16, "M": 256, "steps": 1500, "lookaheads": (0, 1, 2, 4, 8),
              "noise": (0.0, 0.1, 0.2, 0.3), "mdps": {
                  "random": {"kind": "random", "S": 20, "A": 4, "gamma": 0.9},
                  "gridworld": {"kind": "gridworld", "n": 5, "gamma": 0.9, "slip": 0.2}}},
    "paper": {"seeds": 10, "T": 32, "M": 1024, "steps": 4000, "lookaheads": (0, 1, 2, 4, 8, 16),
              "noise": (0.0, 0.1, 0.2, 0.3, 0.4), "mdps": {
                  "random": {"kind": "random", "S": 50, "A": 5, "gamma": 0.95},
                  "gridworld": {"kind": "gridworld", "n": 8, "gamma": 0.95, "slip": 0.2}}},
}
MDP_SEED = 0


def build_mdp(spec: dict) -> DiscountedMDP:
    rng = np.random.default_rng(MDP_SEED)
    if spec["kind"] == "random":
        return random_discounted_mdp(spec["S"], spec["A"], spec["gamma"], rng)
    return gridworld(n=spec["n"], gamma=spec["gamma"], slip=spec["slip"], rng=rng)


def ground_truth(mdp: DiscountedMDP) -> dict:
    Q, V, pi_star = soft_value_iteration(mdp, ALPHA)
    worst = np.eye(mdp.A)[Q.argmin(-1)]
    behaviours = {name: (1 - eps) * pi_star + eps * worst for name, eps in BEHAVIOURS.items()}
    reg = {name: V[:, None] - soft_policy_evaluation(mdp, pi, ALPHA)[0]
           for name, pi in behaviours.items()}
    P_star = np.einsum("sa,sat->st", pi_star, mdp.P)
    occ = (1 - mdp.gamma) * np.linalg.solve((np.eye(mdp.S) - mdp.gamma * P_star).T, mdp.init)
    return {"pi_star": pi_star, "worst": worst, "behaviours": behaviours, "regret": reg,
            "occupancy": occ, "J_star": policy_return(mdp, pi_star),
            "J_unif": policy_return(mdp, np.full((mdp.S, mdp.A), 1.0 / mdp.A)),
            "Js_star": float(mdp.init @ V),
            "Js_unif": float(mdp.init @ soft_policy_evaluation(
                mdp, np.full((mdp.S, mdp.A), 1.0 / mdp.A), ALPHA)[1])}


def sample_segments(mdp: DiscountedMDP, gt: dict, kind: str, n: int, T: int,
                    rng: np.random.Generator) -> dict:
    """n segments of length T from the data kind's behaviour mix, all rolled in parallel."""
    names = [name for name, _ in KINDS[kind]]
    shares = np.array([w for _, w in KINDS[kind]])
    counts = np.floor(shares * n).astype(int)
    counts[0] += n - counts.sum()
    bid = np.repeat(np.arange(len(names)), counts)
    pis = np.stack([gt["behaviours"][nm] for nm in names])  # (K, S, A)
    cP = np.cumsum(mdp.P, -1)
    s = np.zeros(n, dtype=np.int64)
    burn = rng.integers(0, 2 * T + 1, size=n)

    def act(states):
        c = np.cumsum(pis[bid, states], -1)
        return np.minimum((rng.random(n)[:, None] > c).sum(-1), mdp.A - 1)

    def step(states, actions):
        return np.minimum((rng.random(n)[:, None] > cP[states, actions]).sum(-1), mdp.S - 1)

    for t in range(2 * T):
        a = act(s)
        s = np.where(t < burn, step(s, a), s)
    obs, actions = np.empty((n, T), np.int64), np.empty((n, T), np.int64)
    for t in range(T):
        obs[:, t] = s
        actions[:, t] = act(s)
        s = step(s, actions[:, t])
    regs = np.stack([gt["regret"][nm] for nm in names])
    score = -regs[bid[:, None], obs, actions].sum(-1)
    return {"obs": obs, "actions": actions, "label_probs": pis[bid[:, None], obs],
            "behaviour_id": bid, "behaviour_names": names, "score": score,
            "step_regret": regs[bid[:, None], obs, actions]}


def make_data(mdp_spec: dict, kind: str, pairing: str, seeds: list[int], T: int, M: int,
              flip: float, out: Path | None, label_rule: str = "deterministic"
              ) -> tuple[StackedData, list[dict]]:
    from distalign.preference.data import (
        PreferenceSet,
        SegmentSet,
        label_pairs,
        save_dataset,
        sparse_pairs,
    )

    mdp = build_mdp(mdp_spec)
    gt = ground_truth(mdp)
    per_seed, obs, act, lab, pairs, scores = [], [], [], [], [], []
    for seed in seeds:
        rng = np.random.default_rng([seed, hash_key(mdp_spec, kind, pairing)])
        n = M if pairing == "dense" else 8 * M
        seg = sample_segments(mdp, gt, kind, n, T, rng)
        obs.append(seg["obs"])
        act.append(seg["actions"])
        lab.append(seg["label_probs"])
        scores.append(seg["score"])
        if pairing == "sparse":
            first, second = sparse_pairs(n, rng)
            s1, s2 = seg["score"][first], seg["score"][second]
            y = label_pairs(s1, s2, kind=label_rule)
            if flip > 0:
                y = np.where(rng.random(y.size) < flip, 1.0 - y, y)
            swap = y < 0.5
            first, second = np.where(swap, second, first), np.where(swap, first, second)
            y = np.where(swap, 1.0 - y, y)
            pairs.append((first, second, y))
        per_seed.append(seg)
        if out is not None:
            segments = SegmentSet(obs=seg["obs"], actions=seg["actions"],
                                  label_kind="categorical", label_probs=seg["label_probs"],
                                  behaviour_id=seg["behaviour_id"],
                                  behaviour_names=tuple(seg["behaviour_names"]),
                                  scores={"regret": seg["step_regret"]})
            pset = PreferenceSet(*pairs[-1]) if pairing == "sparse" else None
            save_dataset(out / f"{mdp_spec['kind']}_{kind}_{pairing}_seed{seed}.npz",
                         segments, pset, meta={"mdp": mdp_spec, "kind": kind, "T": T,
                                               "pairing": pairing, "flip": flip,
                                               "alpha": ALPHA, "behaviours": BEHAVIOURS})
    names = [name for name, _ in KINDS[kind]]
    data = StackedData(np.stack(obs), np.stack(act), np.stack(lab),
                       pairs=(tuple(np.stack(x) for x in zip(*pairs, strict=True))
                              if pairing == "sparse" else None),
                       scores=np.stack(scores) if pairing == "dense" else None, flip=flip,
                       behaviour_id=np.stack([seg["behaviour_id"] for seg in per_seed]),
                       behaviours=np.stack([gt["behaviours"][nm] for nm in names]),
                       P=mdp.P, gamma=mdp.gamma, label_rule=label_rule)
    return data, per_seed


def hash_key(*parts) -> int:
    """A stable (not Python-hash-randomised) integer key for seeding."""
    import hashlib
    import json

    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return int(hashlib.sha256(blob).hexdigest()[:8], 16)


def evaluate(mdp: DiscountedMDP, gt: dict, pis: np.ndarray) -> dict[str, np.ndarray]:
    """Exact metrics of R learned policies (R, S, A)."""
    J = np.array([policy_return(mdp, p) for p in pis])
    norm = (J - gt["J_unif"]) / (gt["J_star"] - gt["J_unif"])
    Js = np.array([mdp.init @ soft_policy_evaluation(mdp, p, ALPHA)[1] for p in pis])
    soft = (Js - gt["Js_unif"]) / (gt["Js_star"] - gt["Js_unif"])
    ps = gt["pi_star"]
    kl = np.array([gt["occupancy"] @ (ps * (np.log(ps) - np.log(np.maximum(p, 1e-300))))
                  .sum(-1) for p in pis])
    bad = np.array([gt["occupancy"] @ (p * gt["worst"]).sum(-1) for p in pis])
    return {"normalized_soft_return": soft, "normalized_return": norm, "kl_star": kl,
            "worst_action_mass": bad}


def cell_job(mdp_spec: dict, kind: str, pairing: str, method: str, cfg: dict, seeds: list[int],
             T: int, M: int, flip: float, dataset_dir: str | None,
             label_rule: str = "deterministic") -> dict[str, np.ndarray]:
    import torch

    torch.set_num_threads(1)
    mdp = build_mdp(mdp_spec)
    gt = ground_truth(mdp)
    data, _ = make_data(mdp_spec, kind, pairing, seeds, T, M, flip,
                        Path(dataset_dir) if dataset_dir else None, label_rule)
    pis = train_tabular(TabularConfig(method=method, **cfg), data, mdp.S, mdp.A,
                        seed=hash_key(mdp_spec, kind, pairing, method, seeds))
    return evaluate(mdp, gt, pis)


def _ci(x: np.ndarray) -> tuple[float, float]:
    if x.size < 2:
        return float(x.mean()), 0.0
    return float(x.mean()), float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1)
                                  / np.sqrt(x.size))


def run_ppl_tabular(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                    overrides: dict | None = None) -> dict:
    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    seeds, T, M = list(range(int(p["seeds"]))), int(p["T"]), int(p["M"])
    base = {"steps": int(p["steps"])}
    lookahead = min(4, T - 1)
    jobs, cells = [], []

    def add(tag, mname, spec, kind, pairing, method, cfg, flip=0.0, save=False,
            rule="deterministic"):
        key = f"{tag}__{rule}__{mname}__{kind}__{pairing}__{method}".replace(".", "p")
        ddir = str(out / "datasets" / rule) if save else None
        jobs.append(Job(key, cell_job, dict(mdp_spec=spec, kind=kind, pairing=pairing,
                                            method=method, cfg=cfg, seeds=seeds, T=T, M=M,
                                            flip=flip, dataset_dir=ddir, label_rule=rule)))
        cells.append((tag, rule, mname, kind, pairing, method, cfg, flip, key))

    for mname, spec in p["mdps"].items():
        for rule in RULES:
            for kind in KINDS:
                for pairing in ("dense", "sparse"):
                    for i, method in enumerate(METHODS):
                        add("main", mname, spec, kind, pairing, method,
                            {**base, "lookahead": lookahead}, save=(i == 0), rule=rule)
            for method in ("cpl", "ppl", "ppl-exact"):
                add("lam1", mname, spec, "heterogeneous", "dense", method,
                    {**base, "lookahead": lookahead, "lam": 1.0}, rule=rule)
            for lam in (0.5, 1.0):  # PPL with the regret's own weights gamma^l, L = T - 1
                add(f"disc{lam}", mname, spec, "heterogeneous", "dense", "ppl",
                    {**base, "lookahead": T - 1, "lam": lam, "discounted": True}, rule=rule)
        for L in p["lookaheads"]:
            if L < T:
                add(f"L{L}", mname, spec, "heterogeneous", "dense", "ppl",
                    {**base, "lookahead": int(L)})
        for flip in p["noise"]:
            for method in ("cpl", "ppl", "ppl-det", "ppl-exact"):
                add(f"noise{flip}", mname, spec, "heterogeneous", "dense", method,
                    {**base, "lookahead": lookahead}, flip=float(flip))
    write_config(out, {"study": "ppl-tabular", "preset": preset, **p, "alpha": ALPHA,
                       "behaviours": BEHAVIOURS, "kinds": KINDS, "lookahead": lookahead,
                       "training": TabularConfig(**base).__dict__, "mdp_seed": MDP_SEED})
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "ppl-tabular")

    results: dict = {"preset": preset, "seeds": seeds, "T": T, "M": M, "lookahead": lookahead,
                     "metric": "normalised exact MaxEnt return (uniform 0, pi* 1), mean ± 95% "
                               "t-CI",
                     "mdps": {}}
    rows = []
    for tag, rule, mname, kind, pairing, method, cfg, flip, key in cells:
        entry = results["mdps"].setdefault(mname, {"main": {}, "lookahead": {}, "noise": {},
                                                   "lambda1": {}})
        r = res[key]
        cell = {k: dict(zip(("mean", "ci95"), _ci(r[k]), strict=True)) | {"per_seed": r[k].tolist()}
                for k in ("normalized_soft_return", "normalized_return", "kl_star",
                          "worst_action_mass")}
        if tag == "main":
            entry["main"].setdefault(rule, {}).setdefault(kind, {}).setdefault(
                pairing, {})[method] = cell
        elif tag == "lam1":
            entry["lambda1"].setdefault(rule, {})[method] = cell
        elif tag.startswith("disc"):
            entry.setdefault("discounted", {}).setdefault(rule, {})[str(cfg["lam"])] = cell
        elif tag.startswith("L"):
            entry["lookahead"][str(cfg["lookahead"])] = cell
        else:
            entry["noise"].setdefault(method, {})[str(flip)] = cell
        rows.append({"study": tag, "labels": rule, "mdp": mname, "kind": kind,
                     "pairing": pairing,
                     "method": method, "lookahead": cfg["lookahead"], "flip": flip,
                     **{f"{k}_mean": cell[k]["mean"] for k in cell},
                     **{f"{k}_ci95": cell[k]["ci95"] for k in cell}})
    write_csv(out / "metrics.csv", rows)
    results["table_md"] = _table(results, p)
    write_text(out / "table.md", results["table_md"])
    _figure(results, out)
    write_json(out / "results.json", results)
    return results


def _fmt(cell: dict, key: str = "normalized_soft_return") -> str:
    return f"{cell[key]['mean']:.3f} ± {cell[key]['ci95']:.3f}"


def _table(results: dict, p: dict) -> str:
    lines = [f"# PPL on exact MaxEnt MDPs ({len(results['seeds'])} seeds, T = {results['T']}, "
             f"dense M = {results['M']}, sparse {8 * results['M']} segments, "
             f"L = {results['lookahead']})", "", results["metric"] + ".", ""]
    cols = [(k, pr) for k in KINDS for pr in ("dense", "sparse")]
    for mname, entry in results["mdps"].items():
        for rule in RULES:
            for key, title in (("normalized_soft_return", "normalised MaxEnt (soft) return"),
                               ("normalized_return", "normalised return (entropy-free)"),
                               ("kl_star", "KL(pi* || pi-hat), pi*-occupancy weighted"),
                               ("worst_action_mass", "mass on the worst behaviour's action")):
                lines += [f"## {mname}, {rule} labels: {title}", "",
                          "| method | " + " | ".join(f"{k} {pr}" for k, pr in cols) + " |",
                          "|---|" + "---|" * len(cols)]
                for method in METHODS:
                    lines.append(f"| {LABELS[method]} | " + " | ".join(
                        _fmt(entry["main"][rule][k][pr][method], key) for k, pr in cols)
                        + " |")
                lines.append("")
            lines += [f"## {mname}, {rule} labels: lambda 0.5 vs 1 (heterogeneous dense), "
                      "normalised soft return / KL", "", "| method | λ = 0.5 | λ = 1 |",
                      "|---|---|---|"]
            for method, cell in entry["lambda1"][rule].items():
                half = entry["main"][rule]["heterogeneous"]["dense"][method]
                lines.append(f"| {LABELS[method]} | {_fmt(half)} / {_fmt(half, 'kl_star')} | "
                             f"{_fmt(cell)} / {_fmt(cell, 'kl_star')} |")
            disc = entry.get("discounted", {}).get(rule, {})
            if disc:
                lines.append(f"| PPL, look-ahead weights γ^l, L = T−1 | "
                             f"{_fmt(disc['0.5'])} / {_fmt(disc['0.5'], 'kl_star')} | "
                             f"{_fmt(disc['1.0'])} / {_fmt(disc['1.0'], 'kl_star')} |")
            lines.append("")
        lines += [f"## {mname}: PPL look-ahead L (heterogeneous dense, deterministic labels), "
                  "normalised soft return",
                  "",
                  "| L | " + " | ".join(entry["lookahead"]) + " |",
                  "|---|" + "---|" * len(entry["lookahead"]),
                  "| PPL | " + " | ".join(_fmt(c) for c in entry["lookahead"].values()) + " |",
                  "", f"## {mname}: label noise (heterogeneous dense, deterministic labels "
                  "flipped), normalised soft return",
                  ""]
        flips = list(next(iter(entry["noise"].values())))
        lines += ["| method | " + " | ".join(f"flip {f}" for f in flips) + " |",
                  "|---|" + "---|" * len(flips)]
        for method, by in entry["noise"].items():
            lines.append(f"| {LABELS[method]} | " + " | ".join(_fmt(by[f]) for f in flips)
                         + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def _figure(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["mdps"])
    fig, axes = plt.subplots(len(RULES), len(names), figsize=(6 * len(names), 3.4 * len(RULES)),
                             squeeze=False)
    cols = [(k, pr) for k in KINDS for pr in ("dense", "sparse")]
    width = 0.8 / len(METHODS)
    for row, rule in enumerate(RULES):
        for ax, mname in zip(axes[row], names, strict=True):
            main = results["mdps"][mname]["main"][rule]
            for i, method in enumerate(METHODS):
                m = [main[k][pr][method]["normalized_soft_return"]["mean"] for k, pr in cols]
                e = [main[k][pr][method]["normalized_soft_return"]["ci95"] for k, pr in cols]
                ax.bar(np.arange(len(cols)) + i * width, m, width, yerr=e, label=LABELS[method])
            ax.set_xticks(np.arange(len(cols)) + 0.4 - width / 2)
            ax.set_xticklabels([f"{k[:6]}.\n{pr}" for k, pr in cols])
            ax.set_ylabel("normalised soft return (π* = 1)")
            ax.set_title(f"{mname}, {rule} labels")
            ax.axhline(0, color="k", lw=0.5)
            ax.set_ylim(bottom=max(-1.0, ax.get_ylim()[0]))
    axes[0][0].legend(fontsize=7)
    save_figure(fig, out / "table5_2_tabular.png")
    plt.close(fig)
