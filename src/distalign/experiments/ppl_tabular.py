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

Variants. The PPL family is trained with both readings of lam (``contrast``: ``literal``, lam
on the whole less-preferred score as App. C.3 prints it; ``symmetric``, lam on the likelihood
only; docs/algorithms/preference-contrast.md), and the main table has a lam = 1 column, where
the two coincide. Soft labels with lam != 1 use CPL's biased cross-entropy.

Mismatch. Every cell also reports the likelihood-mismatch rate of its data: the fraction of
comparisons on which CPL's logit at pi_psi = pi* disagrees with the label
(:func:`~distalign.preference.tabular.mismatch_rate`). The eps behaviours above create almost
none. The grid crosses the label model (``regret``, or ``advantage`` = CPL's own model,
sum_t alpha log pi*, whose mismatch is 0) with behaviour designs that create it
(:func:`design_behaviours`, :mod:`distalign.envs.mismatch`: suboptimal only in some states,
suboptimal only downstream of the segments, and Fig. 5.3's fork), the contrast, lam in
{0.5, 1} and dense / sparse pairs; ``reproduce ppl-mismatch`` sweeps the designs.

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

from distalign.envs.finite import (
    DiscountedMDP,
    gridworld,
    policy_return,
    random_discounted_mdp,
    soft_policy_evaluation,
    soft_value_iteration,
)
from distalign.envs.mismatch import (
    fork_mdp,
    layer_behaviour,
    local_behaviour,
    ring_mdp,
    state_masks,
)
from distalign.errors import require
from distalign.experiments.common import Job, check_preset, default_workers, run_jobs
from distalign.experiments.figures import bootstrap_mean_ci, n_seeds, pyplot
from distalign.experiments.stats import t_interval
from distalign.io import save_figure, write_config, write_csv, write_json, write_text
from distalign.preference.tabular import StackedData, TabularConfig, mismatch_rate, train_tabular

METHODS = ("bc", "sft", "cpl", "dpo", "ppl", "ppl-det", "ppl-exact")
LABELS = {"bc": "BC", "sft": "SFT", "cpl": "CPL(λ)", "dpo": "DPO", "ppl": "PPL(λ, L)",
          "ppl-det": "PPL-deterministic", "ppl-exact": "PPL-exact (regret model)"}
#: table variants: name -> (method, contrast); "-sym" puts lam on the likelihood only
VARIANTS = {"bc": ("bc", "literal"), "sft": ("sft", "literal"), "cpl": ("cpl", "literal"),
            "dpo": ("dpo", "literal"), "ppl": ("ppl", "literal"),
            "ppl-sym": ("ppl", "symmetric"), "ppl-det": ("ppl-det", "literal"),
            "ppl-det-sym": ("ppl-det", "symmetric"), "ppl-exact": ("ppl-exact", "literal"),
            "ppl-exact-sym": ("ppl-exact", "symmetric")}
VARIANT_LABELS = {"bc": "BC", "sft": "SFT", "cpl": "CPL(λ)", "dpo": "DPO",
                  "ppl": "PPL(λ, L), literal", "ppl-sym": "PPL(λ, L), symmetric",
                  "ppl-det": "PPL-deterministic, literal",
                  "ppl-det-sym": "PPL-deterministic, symmetric",
                  "ppl-exact": "PPL-exact, literal", "ppl-exact-sym": "PPL-exact, symmetric"}
LAMBDA_FREE = ("bc", "sft", "dpo")  # variants whose training does not involve lam
#: the main table's rows (PPL-deterministic with the symmetric contrast: only on request)
MAIN_VARIANTS = ("bc", "sft", "cpl", "dpo", "ppl", "ppl-sym", "ppl-det", "ppl-exact",
                 "ppl-exact-sym")
BEHAVIOURS = {"good": 0.2, "medium": 0.5, "poor": 0.8}
#: a data kind is a behaviour design: a family and its parameters (equal shares of segments)
KINDS = {"homogeneous": {"family": "eps", "eps": {"medium": 0.5}},
         "heterogeneous": {"family": "eps", "eps": {"good": 0.2, "poor": 0.8}}}
FAMILIES = ("eps", "state-local", "downstream", "fork")
RULES = ("deterministic", "bt-soft")  # hard regret labels (the MetaWorld protocol) or P itself
LABEL_MODELS = ("regret", "advantage")  # -sum Reg (§5.2.2) or sum A* = alpha sum log pi* (CPL)
ALPHA = 0.1
DOWNSTREAM_EPS = (1 / 3, 2 / 3, 1.0)


def grid_designs(T: int) -> dict[str, dict]:
    """The grid's behaviour designs (one setting of each family; ``reproduce ppl-mismatch``
    sweeps them). Each is (MDP spec, behaviour design, segment start, segment length)."""
    return {
        "eps-mix": {"mdp": {"kind": "random", "S": 20, "A": 4, "gamma": 0.9},
                    "design": KINDS["heterogeneous"], "T": T},
        "state-local": {"mdp": {"kind": "random", "S": 20, "A": 4, "gamma": 0.9},
                        "design": {"family": "state-local", "fraction": 0.25, "n": 3}, "T": T},
        "downstream": {"mdp": {"kind": "ring", "layers": 2 * T, "width": 4, "A": 4,
                               "gamma": 0.9},
                       "design": {"family": "downstream", "from_layer": T,
                                  "eps": list(DOWNSTREAM_EPS), "start": "episode"}, "T": T},
        "fork": {"mdp": {"kind": "fork", "noise": 0.4, "tail": 1, "gamma": 0.9},
                 "design": {"family": "fork"}, "T": 2},
    }


PRESETS = {
    "smoke": {"seeds": 2, "T": 6, "M": 48, "steps": 150, "lookaheads": (0, 2),
              "noise": (0.0, 0.2), "grid_seeds": 2, "grid_pairings": ("dense",), "grid_steps": 40,
              "mdps": {
                  "random": {"kind": "random", "S": 8, "A": 3, "gamma": 0.9}}},
    "quick": {"seeds": 5, "T": 16, "M": 256, "steps": 1500, "lookaheads": (0, 1, 2, 4, 8),
              "noise": (0.0, 0.1, 0.2, 0.3), "grid_seeds": 5, "mdps": {
                  "random": {"kind": "random", "S": 20, "A": 4, "gamma": 0.9},
                  "gridworld": {"kind": "gridworld", "n": 5, "gamma": 0.9, "slip": 0.2}}},
    # quick's settings on what the contrast and the grid change: CPL and the PPL family on the
    # random MDP's heterogeneous dense data with its lam = 1 column, and the grid (advantage
    # labels dense only); no BC / SFT / DPO, gridworld, homogeneous kind, main-table sparse
    # pairs or L / noise / gamma^l ablations. What finishes in about 90 minutes on a busy
    # 2-core machine
    "quick-core": {"seeds": 5, "T": 16, "M": 256, "steps": 1500, "grid_seeds": 5,
                   "grid_pairings": {"regret": ("dense", "sparse"), "advantage": ("dense",)},
                   "main_kinds": ("heterogeneous",), "main_pairings": ("dense",),
                   "ablations": False,
                   "main_variants": ("cpl", "ppl", "ppl-sym", "ppl-exact", "ppl-exact-sym"),
                   "mdps": {"random": {"kind": "random", "S": 20, "A": 4, "gamma": 0.9}}},
    "paper": {"seeds": 10, "T": 32, "M": 1024, "steps": 4000, "lookaheads": (0, 1, 2, 4, 8, 16),
              "noise": (0.0, 0.1, 0.2, 0.3, 0.4), "grid_seeds": 10, "mdps": {
                  "random": {"kind": "random", "S": 50, "A": 5, "gamma": 0.95},
                  "gridworld": {"kind": "gridworld", "n": 8, "gamma": 0.95, "slip": 0.2}}},
}
MDP_SEED = 0


def build_mdp(spec: dict) -> DiscountedMDP:
    rng = np.random.default_rng(MDP_SEED)
    if spec["kind"] == "random":
        return random_discounted_mdp(spec["S"], spec["A"], spec["gamma"], rng)
    if spec["kind"] == "ring":
        return ring_mdp(spec["layers"], spec["width"], spec["A"], spec["gamma"], rng)
    if spec["kind"] == "fork":
        return fork_mdp(spec["noise"], spec.get("tail", 1), spec["gamma"])
    return gridworld(n=spec["n"], gamma=spec["gamma"], slip=spec["slip"], rng=rng)


def design_of(kind: str | dict) -> dict:
    """A data kind by name (:data:`KINDS`) or a behaviour design given as a dict."""
    if isinstance(kind, dict):
        require(kind.get("family") in FAMILIES,
                f"unknown behaviour family {kind.get('family')!r}; choose from "
                f"{', '.join(FAMILIES)}")
        return kind
    require(kind in KINDS, f"unknown data kind {kind!r}; choose from {', '.join(KINDS)}")
    return KINDS[kind]


def design_behaviours(mdp: DiscountedMDP, pi_star: np.ndarray, worst: np.ndarray,
                      design: dict) -> dict[str, np.ndarray]:
    """The behaviour policies (name -> (S, A)) of a design, each generating an equal share
    of the segments.

    * ``eps``: (1 - eps) pi* + eps worst everywhere, one policy per named eps (the original
      testbed; its suboptimality shows in every state, so it creates little mismatch);
    * ``state-local``: pi* and ``n`` policies that are worst in a random ``fraction`` of the
      states (drawn once from the MDP seed) and optimal elsewhere;
    * ``downstream`` (ring MDP): pi* and policies that are pi* before layer ``from_layer``
      and mix in the worst action with each ``eps`` from there on;
    * ``fork`` (Fig. 5.3): pi* and a policy that is worst in the precise branch only.
    """
    fam = design["family"]
    if fam == "eps":
        return {name: (1 - eps) * pi_star + eps * worst for name, eps in design["eps"].items()}
    if fam == "state-local":
        masks = state_masks(mdp.S, float(design["fraction"]), int(design["n"]),
                            np.random.default_rng([MDP_SEED, 1]))
        return {"optimal": pi_star, **{f"local{i}": local_behaviour(pi_star, worst, m)
                                       for i, m in enumerate(masks)}}
    if fam == "downstream":
        return {"optimal": pi_star, **{
            f"late{eps:.2f}": layer_behaviour(mdp, pi_star, worst, int(design["from_layer"]),
                                              float(eps)) for eps in design["eps"]}}
    require(fam == "fork" and mdp.name == "fork", "the fork design needs the fork MDP")
    mask = np.zeros(mdp.S, dtype=bool)
    mask[mdp.info["precise"]] = True
    return {"optimal": pi_star, "imprecise": local_behaviour(pi_star, worst, mask)}


def ground_truth(mdp: DiscountedMDP, design: dict | None = None) -> dict:
    """pi*, the worst policy, the metrics' references and the behaviours of ``design`` with
    their exact soft regrets (Eq. 5.2); without a design, the three eps behaviours of
    :data:`BEHAVIOURS` that the homogeneous and heterogeneous kinds draw from."""
    Q, V, pi_star = soft_value_iteration(mdp, ALPHA)
    worst = np.eye(mdp.A)[Q.argmin(-1)]
    behaviours = design_behaviours(mdp, pi_star, worst,
                                   design or {"family": "eps", "eps": BEHAVIOURS})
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


_GT_MEMO: dict[int, dict] = {}


def _ground_truth_of(mdp_spec: dict, kind: str | dict) -> dict:
    """:func:`ground_truth` of a spec and a behaviour kind, computed once per process: every
    cell job of one MDP and kind needs the same exact solution (read-only)."""
    key = hash_key(mdp_spec, kind)
    if key not in _GT_MEMO:
        if len(_GT_MEMO) >= 64:
            _GT_MEMO.clear()
        design = design_of(kind)
        _GT_MEMO[key] = ground_truth(build_mdp(mdp_spec),
                                     None if design["family"] == "eps" else design)
    return _GT_MEMO[key]


def _behaviour_names(gt: dict, design: dict) -> list[str]:
    if design["family"] == "eps":
        return list(design["eps"])
    return list(gt["behaviours"])


def sample_segments(mdp: DiscountedMDP, gt: dict, kind: str | dict, n: int, T: int,
                    rng: np.random.Generator, label_model: str = "regret") -> dict:
    """n segments of length T from the data kind's behaviour mix, all rolled in parallel.

    Segments start after a random burn-in of 0..2T steps from the start state, or at the
    start state itself for designs with ``"start": "episode"`` (the downstream design, whose
    behaviours differ only deeper in the ring). ``score`` is the per-segment score of the
    label model: -sum_t Reg^{pi_b}(s_t, a_t) (``regret``, §5.2.2) or sum_t alpha log
    pi*(a_t|s_t) (``advantage``, the optimal advantage CPL assumes, §5.1.1)."""
    require(label_model in LABEL_MODELS,
            f"unknown label model {label_model!r}; choose from {', '.join(LABEL_MODELS)}")
    design = design_of(kind)
    names = _behaviour_names(gt, design)
    counts = np.full(len(names), n // len(names))
    counts[0] += n - counts.sum()
    bid = np.repeat(np.arange(len(names)), counts)
    pis = np.stack([gt["behaviours"][nm] for nm in names])  # (K, S, A)
    cP = np.cumsum(mdp.P, -1)
    if np.count_nonzero(mdp.init) == 1:  # a start state (no draw: keeps the seeds' streams)
        s = np.full(n, int(np.argmax(mdp.init)), dtype=np.int64)
    else:
        s = np.minimum((rng.random(n)[:, None] > np.cumsum(mdp.init)).sum(-1), mdp.S - 1)
    episode = design.get("start", "random") == "episode"
    burn = np.zeros(n, dtype=np.int64) if episode else rng.integers(0, 2 * T + 1, size=n)

    def act(states):
        c = np.cumsum(pis[bid, states], -1)
        return np.minimum((rng.random(n)[:, None] > c).sum(-1), mdp.A - 1)

    def step(states, actions):
        return np.minimum((rng.random(n)[:, None] > cP[states, actions]).sum(-1), mdp.S - 1)

    for t in range(0 if episode else 2 * T):
        a = act(s)
        s = np.where(t < burn, step(s, a), s)
    obs, actions = np.empty((n, T), np.int64), np.empty((n, T), np.int64)
    for t in range(T):
        obs[:, t] = s
        actions[:, t] = act(s)
        s = step(s, actions[:, t])
    regs = np.stack([gt["regret"][nm] for nm in names])
    step_regret = regs[bid[:, None], obs, actions]
    step_adv = ALPHA * np.log(gt["pi_star"])[obs, actions]
    score = -step_regret.sum(-1) if label_model == "regret" else step_adv.sum(-1)
    return {"obs": obs, "actions": actions, "label_probs": pis[bid[:, None], obs],
            "behaviour_id": bid, "behaviour_names": names, "score": score,
            "step_regret": step_regret, "step_advantage": step_adv}


def make_data(mdp_spec: dict, kind: str | dict, pairing: str, seeds: list[int], T: int, M: int,
              flip: float, out: Path | None, label_rule: str = "deterministic",
              label_model: str = "regret") -> tuple[StackedData, list[dict]]:
    """Every seed's dataset stacked for :func:`train_tabular`. The segments depend on the MDP,
    the kind, the pairing and the seed but not on the label rule or model, so the same
    segments are labelled by regret and by advantage."""
    from distalign.preference.data import (
        PreferenceSet,
        SegmentSet,
        label_pairs,
        save_dataset,
        sparse_pairs,
    )

    mdp = build_mdp(mdp_spec)
    design = design_of(kind)
    gt = _ground_truth_of(mdp_spec, kind)
    per_seed, obs, act, lab, pairs, scores = [], [], [], [], [], []
    for seed in seeds:
        rng = np.random.default_rng([seed, hash_key(mdp_spec, kind, pairing)])
        n = M if pairing == "dense" else 8 * M
        seg = sample_segments(mdp, gt, design, n, T, rng, label_model)
        obs.append(seg["obs"])
        act.append(seg["actions"])
        lab.append(seg["label_probs"])
        scores.append(seg["score"])
        if pairing == "sparse":
            first, second = sparse_pairs(n, rng)
            s1, s2 = seg["score"][first], seg["score"][second]
            y = label_pairs(s1, s2, kind=label_rule)
            seg["clean_pairs"] = (first, second, y)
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
                                  scores={"regret": seg["step_regret"],
                                          "advantage": seg["step_advantage"]})
            pset = PreferenceSet(*pairs[-1]) if pairing == "sparse" else None
            name = kind if isinstance(kind, str) else design["family"]
            save_dataset(out / f"{mdp_spec['kind']}_{name}_{pairing}_seed{seed}.npz",
                         segments, pset, meta={"mdp": mdp_spec, "kind": kind, "T": T,
                                               "pairing": pairing, "flip": flip,
                                               "alpha": ALPHA, "behaviours": BEHAVIOURS,
                                               "label_model": label_model})
    names = per_seed[0]["behaviour_names"]
    data = StackedData(np.stack(obs), np.stack(act), np.stack(lab),
                       pairs=(tuple(np.stack(x) for x in zip(*pairs, strict=True))
                              if pairing == "sparse" else None),
                       scores=np.stack(scores) if pairing == "dense" else None, flip=flip,
                       behaviour_id=np.stack([seg["behaviour_id"] for seg in per_seed]),
                       behaviours=np.stack([gt["behaviours"][nm] for nm in names]),
                       P=mdp.P, gamma=mdp.gamma, label_rule=label_rule)
    return data, per_seed


def dataset_mismatch(gt: dict, seg: dict, label_rule: str = "deterministic") -> float:
    """The likelihood-mismatch rate of one seed's dataset: the fraction of its comparisons on
    which CPL's logit at pi_psi = pi* disagrees with the (noise-free) label
    (:func:`~distalign.preference.tabular.mismatch_rate`). Dense data: all M(M-1)/2 pairs;
    sparse data: its matching."""
    from distalign.preference.data import label_pairs

    if "clean_pairs" in seg:
        first, second, y = seg["clean_pairs"]
    else:
        first, second = np.triu_indices(seg["obs"].shape[0], k=1)
        y = label_pairs(seg["score"][first], seg["score"][second], kind=label_rule)
    return mismatch_rate(gt["pi_star"], seg["obs"], seg["actions"], first, second, y)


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


def cell_job(mdp_spec: dict, kind: str | dict, pairing: str, method: str, cfg: dict,
             seeds: list[int], T: int, M: int, flip: float, dataset_dir: str | None,
             label_rule: str = "deterministic", label_model: str = "regret"
             ) -> dict[str, np.ndarray]:
    import torch

    torch.set_num_threads(1)
    mdp = build_mdp(mdp_spec)
    gt = _ground_truth_of(mdp_spec, kind)
    data, per_seed = make_data(mdp_spec, kind, pairing, seeds, T, M, flip,
                               Path(dataset_dir) if dataset_dir else None, label_rule,
                               label_model)
    # one minibatch seed per run, from its own seed (docs/seeds.md)
    pis = train_tabular(TabularConfig(method=method, **cfg), data, mdp.S, mdp.A,
                        seed=[hash_key(mdp_spec, kind, pairing, method, s) for s in seeds])
    return {**evaluate(mdp, gt, pis),
            "mismatch": np.array([dataset_mismatch(gt, seg, label_rule) for seg in per_seed])}


def _cell(r: dict[str, np.ndarray]) -> dict:
    keys = ("normalized_soft_return", "normalized_return", "kl_star", "worst_action_mass",
            "mismatch")
    return {k: dict(zip(("mean", "ci95"), t_interval(r[k]), strict=True))
            | {"per_seed": r[k].tolist()} for k in keys if k in r}


def _variant_cfg(variant: str, base: dict) -> tuple[str, dict]:
    method, contrast = VARIANTS[variant]
    return method, {**base, "contrast": contrast}


#: the grid's variants at lam = 0.5 and lam = 1 (the contrast does not matter at lam = 1)
GRID_VARIANTS = {0.5: ("cpl", "ppl", "ppl-sym"), 1.0: ("cpl", "ppl")}


def run_ppl_tabular(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                    overrides: dict | None = None) -> dict:
    p = check_preset(preset, PRESETS)
    p.update(overrides or {})
    out = Path(out)
    seeds, T, M = list(range(int(p["seeds"]))), int(p["T"]), int(p["M"])
    grid_seeds = list(range(int(p.get("grid_seeds", p["seeds"]))))
    grid_pairings = p.get("grid_pairings", ("dense", "sparse"))  # or label model -> pairings
    if not isinstance(grid_pairings, dict):
        grid_pairings = {model: tuple(grid_pairings) for model in LABEL_MODELS}
    main_pairings = tuple(p.get("main_pairings", ("dense", "sparse")))
    grid_base = {"steps": int(p.get("grid_steps", p["steps"]))}
    main_kinds = tuple(p.get("main_kinds", KINDS))
    main_variants = tuple(p.get("main_variants", MAIN_VARIANTS))
    ablations = bool(p.get("ablations", True))
    base = {"steps": int(p["steps"])}
    lookahead = min(4, T - 1)
    jobs, cells = [], []

    def add(tag, mname, spec, kind, pairing, variant, cfg, flip=0.0, save=False,
            rule="deterministic", model="regret", run_seeds=None, seg_T=None):
        method, cfg = _variant_cfg(variant, cfg)
        name = kind if isinstance(kind, str) else "design"
        key = (f"{tag}__{rule}__{model}__{mname}__{name}__{pairing}__{variant}"
               .replace(".", "p"))
        if model == "regret":  # the keys the study had before label models existed
            key = f"{tag}__{rule}__{mname}__{name}__{pairing}__{variant}".replace(".", "p")
        ddir = str(out / "datasets" / rule) if save else None
        jobs.append(Job(key, cell_job, dict(mdp_spec=spec, kind=kind, pairing=pairing,
                                            method=method, cfg=cfg,
                                            seeds=run_seeds or seeds, T=seg_T or T, M=M,
                                            flip=flip, dataset_dir=ddir, label_rule=rule,
                                            label_model=model),
                            files=("dataset_dir",)))
        cells.append((tag, rule, model, mname, kind, pairing, variant, cfg, flip, key))

    designs = grid_designs(T)  # the grid first: the part of quick-core that matters most
    for dname, d in designs.items():  # label model x design x contrast x lam x pairing
        for model in LABEL_MODELS:
            for pairing in grid_pairings[model]:
                for lam, variants in GRID_VARIANTS.items():
                    for variant in variants:
                        add(f"grid{lam}", dname, d["mdp"], d["design"], pairing, variant,
                            {**grid_base, "lookahead": min(4, d["T"] - 1), "lam": lam},
                            model=model, run_seeds=grid_seeds, seg_T=d["T"])
    for mname, spec in p["mdps"].items():
        for rule in RULES:
            for kind in main_kinds:
                for pairing in main_pairings:
                    for i, variant in enumerate(main_variants):
                        add("main", mname, spec, kind, pairing, variant,
                            {**base, "lookahead": lookahead}, save=(i == 0), rule=rule)
            for variant in main_variants:  # the lam = 1 column; both contrasts are one there
                if variant not in LAMBDA_FREE and VARIANTS[variant][1] == "literal":
                    add("lam1", mname, spec, "heterogeneous", "dense", variant,
                        {**base, "lookahead": lookahead, "lam": 1.0}, rule=rule)
            if not ablations:
                continue
            for lam in (0.5, 1.0):  # PPL with the regret's own weights gamma^l, L = T - 1
                add(f"disc{lam}", mname, spec, "heterogeneous", "dense", "ppl",
                    {**base, "lookahead": T - 1, "lam": lam, "discounted": True}, rule=rule)
        if not ablations:
            continue
        for L in p["lookaheads"]:
            if L < T:
                add(f"L{L}", mname, spec, "heterogeneous", "dense", "ppl",
                    {**base, "lookahead": int(L)})
        for flip in p["noise"]:
            for variant in ("cpl", "ppl", "ppl-det", "ppl-exact"):
                add(f"noise{flip}", mname, spec, "heterogeneous", "dense", variant,
                    {**base, "lookahead": lookahead}, flip=float(flip))
    write_config(out, {"study": "ppl-tabular", "preset": preset, **p, "alpha": ALPHA,
                       "behaviours": BEHAVIOURS, "kinds": KINDS, "lookahead": lookahead,
                       "grid_designs": designs,
                       "training": TabularConfig(**base).__dict__, "mdp_seed": MDP_SEED})
    res = run_jobs(jobs, out, workers or default_workers(), not quiet, "ppl-tabular")

    results: dict = {"preset": preset, "seeds": seeds, "T": T, "M": M, "lookahead": lookahead,
                     "metric": "normalised exact MaxEnt return (uniform 0, pi* 1), mean ± 95% "
                               "t-CI",
                     "mdps": {}, "grid": {}}
    rows = []
    for tag, rule, model, mname, kind, pairing, variant, cfg, flip, key in cells:
        cell = _cell(res[key])
        if tag.startswith("grid"):
            results["grid"].setdefault(mname, {}).setdefault(model, {}).setdefault(
                pairing, {}).setdefault(str(cfg["lam"]), {})[variant] = cell
        else:
            entry = results["mdps"].setdefault(mname, {"main": {}, "lookahead": {},
                                                       "noise": {}, "lambda1": {}})
            if tag == "main":
                entry["main"].setdefault(rule, {}).setdefault(kind, {}).setdefault(
                    pairing, {})[variant] = cell
            elif tag == "lam1":
                entry["lambda1"].setdefault(rule, {})[variant] = cell
            elif tag.startswith("disc"):
                entry.setdefault("discounted", {}).setdefault(rule, {})[str(cfg["lam"])] = cell
            elif tag.startswith("L"):
                entry["lookahead"][str(cfg["lookahead"])] = cell
            else:
                entry["noise"].setdefault(variant, {})[str(flip)] = cell
        rows.append({"study": tag, "labels": rule, "label_model": model, "mdp": mname,
                     "kind": kind if isinstance(kind, str) else kind["family"],
                     "pairing": pairing, "variant": variant, "method": VARIANTS[variant][0],
                     "contrast": cfg["contrast"], "lam": cfg.get("lam", 0.5),
                     "lookahead": cfg["lookahead"], "flip": flip,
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
             f"L = {results['lookahead']}, λ = 0.5 unless a column says λ = 1)", "",
             results["metric"] + ".", ""]
    for mname, entry in results["mdps"].items():
        for rule in RULES:
            lam1 = entry["lambda1"][rule]
            cols = [(k, pr) for k in KINDS for pr in ("dense", "sparse")
                    if pr in entry["main"][rule].get(k, {})]
            for key, title in (("normalized_soft_return", "normalised MaxEnt (soft) return"),
                               ("normalized_return", "normalised return (entropy-free)"),
                               ("kl_star", "KL(pi* || pi-hat), pi*-occupancy weighted"),
                               ("worst_action_mass", "mass on the worst behaviour's action")):
                lines += [f"## {mname}, {rule} labels: {title}", "",
                          "| method | " + " | ".join(f"{k} {pr}" for k, pr in cols)
                          + " | heterogeneous dense, λ = 1 |",
                          "|---|" + "---|" * (len(cols) + 1)]
                first = entry["main"][rule][cols[0][0]][cols[0][1]]
                for variant in [v for v in MAIN_VARIANTS if v in first]:
                    one = lam1.get(variant) or lam1.get(variant.removesuffix("-sym"))
                    lines.append(f"| {VARIANT_LABELS[variant]} | " + " | ".join(
                        _fmt(entry["main"][rule][k][pr][variant], key) for k, pr in cols)
                        + f" | {_fmt(one, key) if one else '(no λ)'} |")
                lines.append("")
            mm = entry["main"][rule]
            lines += ["mismatch rate of these data (CPL's logit at π* against the label): "
                      + ", ".join(f"{k} {pr} {mm[k][pr]['cpl']['mismatch']['mean']:.3f}"
                                  for k, pr in cols)
                      + "; at λ = 1 the symmetric contrast is the literal one", ""]
            disc = entry.get("discounted", {}).get(rule, {})
            if disc:
                lines += [f"## {mname}, {rule} labels: PPL with look-ahead weights γ^l, "
                          "L = T−1 (heterogeneous dense), normalised soft return / KL", "",
                          "| λ = 0.5 | λ = 1 |", "|---|---|",
                          f"| {_fmt(disc['0.5'])} / {_fmt(disc['0.5'], 'kl_star')} | "
                          f"{_fmt(disc['1.0'])} / {_fmt(disc['1.0'], 'kl_star')} |", ""]
        if not entry["lookahead"]:
            continue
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
        for variant, by in entry["noise"].items():
            lines.append(f"| {VARIANT_LABELS[variant]} | "
                         + " | ".join(_fmt(by[f]) for f in flips) + " |")
        lines.append("")
    lines += _grid_table(results["grid"])
    return "\n".join(lines) + "\n"


def _grid_table(grid: dict) -> list[str]:
    cols = [(lam, v) for lam, vs in GRID_VARIANTS.items() for v in vs]
    head = " | ".join(f"{VARIANT_LABELS[v]} λ={lam:g}" for lam, v in cols)
    lines = []
    for key, title in (("normalized_soft_return", "normalised soft return"),
                       ("kl_star", "KL(pi* || pi-hat)")):
        lines += [f"## Grid: label model × behaviour design × contrast × λ × pairing "
                  f"(deterministic labels), {title}", "",
                  f"| design | labels | pairing | mismatch | {head} |",
                  "|---|---|---|---|" + "---|" * len(cols)]
        for dname, by_model in grid.items():
            for model, by_pairing in by_model.items():
                for pairing, by_lam in by_pairing.items():
                    mm = by_lam["0.5"]["cpl"]["mismatch"]["mean"]
                    lines.append(f"| {dname} | {model} | {pairing} | {mm:.3f} | " + " | ".join(
                        _fmt(by_lam[str(lam)][v], key) for lam, v in cols) + " |")
        lines.append("")
    return lines


def _figure(results: dict, out: Path) -> None:
    """table5_2_tabular.png: Table 5.2's main cells as bars, one panel per MDP and label rule.

    Error bars are a bootstrap interval of the mean over seeds, from the per-seed values, not
    the table's symmetric t-interval: the normalised soft return is at most 1 (pi* = 1) and a
    symmetric bar around a mean near 1 would claim returns above the optimum. The title says
    preset and seeds, so a smoke figure is not read as Table 5.2."""
    plt = pyplot()
    names = list(results["mdps"])
    n = len(results["seeds"])
    fig, axes = plt.subplots(len(RULES), len(names), figsize=(7 * len(names), 3.6 * len(RULES)),
                             squeeze=False, layout="constrained")
    for row, rule in enumerate(RULES):
        for ax, mname in zip(axes[row], names, strict=True):
            main = results["mdps"][mname]["main"][rule]
            cols = [(k, pr) for k in KINDS if k in main for pr in ("dense", "sparse")
                    if pr in main[k]]
            shown = [v for v in MAIN_VARIANTS if v in main[cols[0][0]][cols[0][1]]]
            width = 0.8 / len(shown)
            for i, variant in enumerate(shown):
                cells = [main[k][pr][variant]["normalized_soft_return"] for k, pr in cols]
                m = np.array([c["mean"] for c in cells])
                ci = [bootstrap_mean_ci(np.asarray(c["per_seed"])) for c in cells]
                err = np.array([[mi - lo for mi, (lo, _) in zip(m, ci, strict=True)],
                                [hi - mi for mi, (_, hi) in zip(m, ci, strict=True)]])
                ax.bar(np.arange(len(cols)) + i * width, m, width,
                       yerr=np.maximum(err, 0.0) if n > 1 else None,
                       label=VARIANT_LABELS[variant])
            ax.set_xticks(np.arange(len(cols)) + 0.4 - width / 2)
            ax.set_xticklabels([f"{k[:6]}.\n{pr}" for k, pr in cols])
            ax.set_ylabel("normalised soft return (π* = 1)")
            ax.set_title(f"{mname}, {rule} labels")
            ax.axhline(0, color="k", lw=0.5)
            ax.axhline(1, color="k", lw=0.5, ls=":")
            ax.set_ylim(bottom=max(-1.0, ax.get_ylim()[0]))
    # one legend below the panels, where it covers no bar
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 5),
               fontsize=7, title="error bars: 95% bootstrap CI of the mean" if n > 1 else None,
               title_fontsize=7)
    fig.suptitle(f"Table 5.2, tabular PPL: preset {results['preset']}, {n_seeds(n)}",
                 fontsize=11)
    save_figure(fig, out / "table5_2_tabular.png")
    plt.close(fig)
