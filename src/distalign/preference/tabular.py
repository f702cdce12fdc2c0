"""Tabular softmax policies trained by every preference loss, vectorised over seeds.

A policy is a logit table theta[r, s, a] for R independent runs (seeds); one Adam step updates
all runs, each on its own dataset (the datasets are stacked along the run axis; the losses are
summed over runs, so the runs' gradients do not interact). The learning rules are the pure
functions of :mod:`distalign.preference.losses`; this module only gathers log-probabilities
and KL terms from the table and draws minibatches.

Methods (App. C.3): ``bc`` (all segments), ``sft`` (preferred segments), ``cpl`` (CPL(lambda),
Eq. 5.1), ``dpo`` (reference = the behaviour-cloning policy of the run's segments, add-one
smoothed), ``ppl`` (PPL(lambda, L), exact categorical KL from the policy labels) and
``ppl-det`` (deterministic pseudo-labels, Alg. 4 lines 4-5); and, only possible on an exact
testbed, ``ppl-exact``: the regret model itself (:func:`~distalign.preference.losses.
regret_logits`), with the sequential KL D-bar(pi_b || pi_psi) of Thm 5.2.4 solved exactly (and
differentiably) from the dynamics for every behaviour policy.

``contrast`` says where lam sits in the PPL family (``literal``: on the whole less-preferred
score, App. C.3; ``symmetric``: on the likelihood only). With lam != 1 and a soft label
(y < 1, e.g. Bradley-Terry probabilities or ties) the loss is CPL's biased cross-entropy: the
logit is also computed with the two segments swapped (see
:func:`~distalign.preference.losses.preference_loss`); hard labels, preferred first, train
exactly as before.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from distalign.errors import require
from distalign.preference import losses as L
from distalign.preference.data import label_pairs
from distalign.streams import TABULAR, numpy_generator
from distalign.validation import check_config

METHODS = ("bc", "sft", "cpl", "dpo", "ppl", "ppl-det", "ppl-exact")


@dataclass(frozen=True)
class TabularConfig:
    """Training hyperparameters of the tabular testbed (defaults: Table C.3 where it speaks)."""

    method: str = field(default="ppl", metadata={"help": "one of " + ", ".join(METHODS)})
    steps: int = 1500
    batch: int = 64
    lr: float = 0.05
    alpha: float = 0.1  # temperature (Table C.3)
    lam: float = 0.5  # asymmetric regulariser (Table C.3)
    lookahead: int = 4  # L of the contrastive KL
    boundary: str = "zero"
    dpo_beta: float = 0.1
    discounted: bool = False  # ppl: weights gamma^l (the data's gamma) instead of 1/L
    contrast: str = field(default="literal",
                          metadata={"help": "where lam sits in PPL: " + ", ".join(L.CONTRASTS)})

    def __post_init__(self) -> None:
        check_config(self)
        require(self.method in METHODS,
                f"unknown method {self.method!r}; choose from {', '.join(METHODS)}")
        require(self.steps >= 1 and self.batch >= 1, "steps and batch must be >= 1")
        require(self.lr > 0 and self.alpha > 0 and self.dpo_beta > 0,
                "lr, alpha and dpo_beta must be > 0")
        require(self.lam >= 0, f"lam must be >= 0, got {self.lam}")
        require(self.lookahead >= 0, f"lookahead L must be >= 0, got {self.lookahead}")
        require(self.contrast in L.CONTRASTS,
                f"unknown contrast {self.contrast!r}; choose from {', '.join(L.CONTRASTS)}")

    def replace(self, **kw) -> TabularConfig:
        return dataclasses.replace(self, **kw)


@dataclass
class StackedData:
    """R runs' datasets with equal shapes: segments (R, M, T), labels (R, M, T, A), and either
    fixed pairs (sparse: first/second/label (R, P)) or per-segment scores for on-the-fly dense
    pairs (scores (R, M) with a labelling rule)."""

    obs: np.ndarray  # (R, M, T) int
    actions: np.ndarray  # (R, M, T) int
    label_probs: np.ndarray  # (R, M, T, A)
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # sparse
    scores: np.ndarray | None = None  # dense: (R, M) segment scores (higher preferred)
    flip: float = 0.0  # dense: probability of a flipped label (label noise)
    label_rule: str = "deterministic"  # dense: or "bt-soft": y = sigma(score_i - score_j)
    # only for ppl-exact: which behaviour policy made each segment, those policies, the model
    behaviour_id: np.ndarray | None = None  # (R, M)
    behaviours: np.ndarray | None = None  # (K, S, A)
    P: np.ndarray | None = None  # (S, A, S)
    gamma: float = 0.0


def sequential_kl_table(P: torch.Tensor, gamma: float, behaviours: torch.Tensor,
                        inv: torch.Tensor, logp: torch.Tensor) -> torch.Tensor:
    """D-bar(pi_k || pi_psi; s, a) for every run, behaviour k, s, a: (R, K, S, A).

    Thm 5.2.4's series solved as in ``envs.finite.sequential_kl`` (d = (I - gamma P_k)^-1 KL_k,
    D-bar = gamma P d) but in torch, so that gradients reach pi_psi = softmax(theta);
    ``inv`` = (I - gamma P_k)^-1 (K, S, S) does not depend on pi_psi and is precomputed."""
    ent = torch.where(behaviours > 0, behaviours * torch.log(behaviours.clamp_min(1e-300)),
                      torch.zeros_like(behaviours)).sum(-1)  # (K, S)
    kl = ent[None] - torch.einsum("ksa,rsa->rks", behaviours, logp)
    d = torch.einsum("kst,rkt->rks", inv, kl)
    return gamma * torch.einsum("sat,rkt->rksa", P, d)


def mismatch_rate(pi_star: np.ndarray, obs: np.ndarray, actions: np.ndarray,
                  first: np.ndarray, second: np.ndarray, labels: np.ndarray) -> float:
    """The likelihood-mismatch rate of a labelled dataset (§5.2.1, Fig. 5.3): the fraction of
    its comparisons on which CPL's logit with pi_psi = pi*, sum_t log pi*(a_t|s_t) of the
    first segment minus that of the second (Eq. 5.1 at lam = 1), disagrees in sign with the
    label y - 1/2. Pairs labelled 1/2 carry no preference and are left out; a logit of
    exactly 0 counts as half a disagreement. It is 0 when the labels come from CPL's own
    model (the optimal advantage) and measures how often regret labels contradict it: CPL's
    minimiser can be pi* only when it is ~0. lam is a regulariser, not part of the
    preference model, so it is not used here.

    Args:
        pi_star: (S, A) the alpha-optimal policy.
        obs, actions: (M, T) the segments.
        first, second, labels: (P,) pairs of segment indices and P(first preferred).
    """
    import torch

    lp = torch.as_tensor(np.log(np.asarray(pi_star, dtype=np.float64))[obs, actions])
    first, second = np.asarray(first), np.asarray(second)
    y = np.asarray(labels, dtype=np.float64)
    require(first.shape == second.shape == y.shape and y.ndim == 1,
            "first, second and labels must be three (P,) arrays")
    logit = L.cpl_logits(lp[first], lp[second], lam=1.0).numpy()
    keep = y != 0.5
    if not keep.any():
        return 0.0
    agree = np.sign(logit[keep]) * np.sign(y[keep] - 0.5)
    return float(np.mean(np.where(agree < 0, 1.0, np.where(agree == 0, 0.5, 0.0))))


def bc_reference(obs: np.ndarray, actions: np.ndarray, S: int, A: int) -> np.ndarray:
    """Behaviour cloning by counting, add-one smoothed: the DPO reference policy (R, S, A)."""
    R = obs.shape[0]
    counts = np.ones((R, S, A))
    for r in range(R):
        np.add.at(counts[r], (obs[r].ravel(), actions[r].ravel()), 1.0)
    return counts / counts.sum(-1, keepdims=True)


def _each(rngs: list[np.random.Generator], draw) -> np.ndarray:
    """``draw(g)`` from every run's own generator, stacked: row r never depends on the other
    runs (docs/seeds.md)."""
    return np.stack([draw(g) for g in rngs])


def _run_rngs(seed: int | Sequence[int], R: int) -> list[np.random.Generator]:
    """One minibatch stream per run: run r's from ``seed[r]`` alone (stream (TABULAR,) of
    distalign.streams), or, for one int seed, stream (TABULAR, r) of it."""
    if isinstance(seed, int | np.integer):
        return [numpy_generator(int(seed), TABULAR, r) for r in range(R)]
    require(len(seed) == R, f"need one seed per run: got {len(seed)} seeds for {R} runs")
    return [numpy_generator(int(s), TABULAR) for s in seed]


def _draw_pairs(data: StackedData, rngs: list[np.random.Generator], batch: int):
    """(first, second, y) of shape (R, B): fixed sparse pairs resampled, or dense pairs drawn
    uniformly (i != j) and labelled by the scores (deterministically, ties 1/2, or by the
    Bradley-Terry probability), with labels flipped w.p. ``flip``; the more-likely-preferred
    segment is put first (CPL/PPL are asymmetric). Row r is drawn from ``rngs[r]``."""
    R, M = data.obs.shape[:2]
    if data.pairs is not None:
        first, second, y = data.pairs
        idx = _each(rngs, lambda g: g.integers(0, first.shape[1], size=batch))
        take = np.take_along_axis
        return take(first, idx, 1), take(second, idx, 1), take(y, idx, 1)
    i = _each(rngs, lambda g: g.integers(0, M, size=batch))
    j = (i + _each(rngs, lambda g: g.integers(1, M, size=batch))) % M
    si, sj = np.take_along_axis(data.scores, i, 1), np.take_along_axis(data.scores, j, 1)
    y = label_pairs(si.ravel(), sj.ravel(), kind=data.label_rule).reshape(si.shape)
    if data.flip > 0:
        flip = _each(rngs, lambda g: g.random(batch)) < data.flip
        y = np.where(flip, 1.0 - y, y)
    swap = y < 0.5
    first, second = np.where(swap, j, i), np.where(swap, i, j)
    return first, second, np.where(swap, 1.0 - y, y)


def train_tabular(cfg: TabularConfig, data: StackedData, S: int, A: int,
                  seed: int | Sequence[int]) -> np.ndarray:
    """Train R tabular policies with one method; returns their action probabilities (R, S, A).

    ``seed``: one per run (run r's minibatches come from ``seed[r]`` alone, so run r is what
    training its dataset alone with that seed gives), or one int for the batch (run r then
    draws from stream r of it). Nothing else is random (theta starts at zero)."""
    R, M, T = data.obs.shape
    rngs = _run_rngs(seed, R)
    theta = torch.zeros((R, S, A), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([theta], lr=cfg.lr)
    obs = torch.as_tensor(data.obs)
    act = torch.as_tensor(data.actions)
    labels = torch.as_tensor(data.label_probs, dtype=torch.float64)
    runs = torch.arange(R)[:, None, None]
    ref = None
    if cfg.method == "dpo":
        ref = torch.as_tensor(np.log(bc_reference(data.obs, data.actions, S, A)))
    exact = None
    if cfg.method == "ppl-exact":
        require(data.behaviours is not None and data.P is not None
                and data.behaviour_id is not None,
                "ppl-exact needs the behaviour policies, their segment ids and the dynamics")
        Pk = np.einsum("ksa,sat->kst", data.behaviours, data.P)
        inv = np.linalg.inv(np.eye(S)[None] - data.gamma * Pk)
        exact = (torch.as_tensor(data.P), torch.as_tensor(data.behaviours),
                 torch.as_tensor(inv), torch.as_tensor(data.behaviour_id))
    for _ in range(cfg.steps):
        logp_all = torch.log_softmax(theta, -1)  # (R, S, A)
        if cfg.method == "bc":
            m = torch.as_tensor(_each(rngs, lambda g: g.integers(0, M, size=cfg.batch)))
            o, a = obs[runs[..., 0], m], act[runs[..., 0], m]  # (R, B, T)
            lp = logp_all[runs, o, a]
            loss = L.bc_loss(lp.reshape(-1, T))
        else:
            f, s2, y = (torch.as_tensor(x) for x in _draw_pairs(data, rngs, cfg.batch))
            rr = runs[..., 0]
            o1, a1, o2, a2 = obs[rr, f], act[rr, f], obs[rr, s2], act[rr, s2]
            lp1, lp2 = logp_all[runs, o1, a1], logp_all[runs, o2, a2]  # (R, B, T)
            if cfg.method == "sft":
                loss = L.sft_loss(torch.where((y >= 0.5)[..., None], lp1, lp2).reshape(-1, T))
            else:
                one = (o1, a1, lp1, labels[rr, f], f)
                two = (o2, a2, lp2, labels[rr, s2], s2)
                seq = None
                if exact is not None:  # D-bar(pi_k || pi_psi; s, a) for every k: (R, K, S, A)
                    Pt, beh, inv, bid = exact
                    seq = (sequential_kl_table(Pt, data.gamma, beh, inv, logp_all), bid)
                logits = _pair_logits(cfg, logp_all, one, two, ref, runs, data, seq)
                reverse = None
                if (cfg.lam != 1.0 and cfg.method != "dpo"
                        and bool((y < 1).any())):  # CPL's biased BCE for soft labels
                    reverse = _pair_logits(cfg, logp_all, two, one, ref, runs, data, seq)
                loss = L.preference_loss(logits, y.reshape(-1).double(),
                                         reverse_logits=reverse)
        opt.zero_grad()
        (loss * R).backward()  # mean over runs -> sum: each run keeps its own step size
        opt.step()
    with torch.no_grad():
        return torch.softmax(theta, -1).numpy()


def _pair_logits(cfg: TabularConfig, logp_all, first, second, ref, runs, data, seq
                 ) -> torch.Tensor:
    """(R * B,) preference logits S(first) - lam S(second) of the pair method, each side given
    as (obs, act, logp, label probs, segment index); ``seq`` = (D-bar table, behaviour ids)
    for ppl-exact."""
    (o1, a1, lp1, lab1, i1), (o2, a2, lp2, lab2, i2) = first, second
    R, B, T = lp1.shape

    def flat(x):
        return x.reshape(R * B, T)

    if cfg.method == "ppl-exact":
        D, bid = seq
        rr = runs[..., 0]
        d1 = D[runs, bid[rr, i1][..., None], o1, a1]
        d2 = D[runs, bid[rr, i2][..., None], o2, a2]
        return L.regret_logits(flat(lp1), flat(lp2), flat(d1), flat(d2), lam=cfg.lam,
                               alpha=cfg.alpha, contrast=cfg.contrast)
    if cfg.method == "cpl":
        return L.cpl_logits(flat(lp1), flat(lp2), lam=cfg.lam, alpha=cfg.alpha)
    if cfg.method == "ppl-det":
        return L.ppl_deterministic_logits(flat(lp1), flat(lp2), lam=cfg.lam, L=cfg.lookahead,
                                          alpha=cfg.alpha, boundary=cfg.boundary,
                                          contrast=cfg.contrast)
    if cfg.method == "dpo":
        return L.dpo_logits(flat(lp1), flat(lp2), flat(ref[runs, o1, a1]),
                            flat(ref[runs, o2, a2]), beta=cfg.dpo_beta)
    # ppl: the exact KL(pi_label(.|s_t) || pi_psi(.|s_t)) at every visited state
    kl1 = L.categorical_kl(lab1, logp_all[runs, o1])
    kl2 = L.categorical_kl(lab2, logp_all[runs, o2])
    return L.ppl_logits(flat(lp1), flat(lp2), flat(kl1), flat(kl2), lam=cfg.lam,
                        L=cfg.lookahead, alpha=cfg.alpha, boundary=cfg.boundary,
                        discount=data.gamma if cfg.discounted else None,
                        contrast=cfg.contrast)
