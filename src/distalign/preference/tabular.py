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
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from distalign.errors import require
from distalign.preference import losses as L
from distalign.preference.data import label_pairs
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

    def __post_init__(self) -> None:
        check_config(self)
        require(self.method in METHODS,
                f"unknown method {self.method!r}; choose from {', '.join(METHODS)}")
        require(self.steps >= 1 and self.batch >= 1, "steps and batch must be >= 1")
        require(self.lr > 0 and self.alpha > 0 and self.dpo_beta > 0,
                "lr, alpha and dpo_beta must be > 0")
        require(self.lam >= 0, f"lam must be >= 0, got {self.lam}")
        require(self.lookahead >= 0, f"lookahead L must be >= 0, got {self.lookahead}")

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


def bc_reference(obs: np.ndarray, actions: np.ndarray, S: int, A: int) -> np.ndarray:
    """Behaviour cloning by counting, add-one smoothed: the DPO reference policy (R, S, A)."""
    R = obs.shape[0]
    counts = np.ones((R, S, A))
    for r in range(R):
        np.add.at(counts[r], (obs[r].ravel(), actions[r].ravel()), 1.0)
    return counts / counts.sum(-1, keepdims=True)


def _draw_pairs(data: StackedData, rng: np.random.Generator, batch: int):
    """(first, second, y) of shape (R, B): fixed sparse pairs resampled, or dense pairs drawn
    uniformly (i != j) and labelled by the scores (deterministically, ties 1/2, or by the
    Bradley-Terry probability), with labels flipped w.p. ``flip``; the more-likely-preferred
    segment is put first (CPL/PPL are asymmetric)."""
    R, M = data.obs.shape[:2]
    if data.pairs is not None:
        first, second, y = data.pairs
        idx = rng.integers(0, first.shape[1], size=(R, batch))
        take = np.take_along_axis
        return take(first, idx, 1), take(second, idx, 1), take(y, idx, 1)
    i = rng.integers(0, M, size=(R, batch))
    j = (i + rng.integers(1, M, size=(R, batch))) % M
    si, sj = np.take_along_axis(data.scores, i, 1), np.take_along_axis(data.scores, j, 1)
    y = label_pairs(si.ravel(), sj.ravel(), kind=data.label_rule).reshape(si.shape)
    if data.flip > 0:
        flip = rng.random((R, batch)) < data.flip
        y = np.where(flip, 1.0 - y, y)
    swap = y < 0.5
    first, second = np.where(swap, j, i), np.where(swap, i, j)
    return first, second, np.where(swap, 1.0 - y, y)


def train_tabular(cfg: TabularConfig, data: StackedData, S: int, A: int, seed: int
                  ) -> np.ndarray:
    """Train R tabular policies with one method; returns their action probabilities (R, S, A)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    R, M, T = data.obs.shape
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
            m = torch.as_tensor(rng.integers(0, M, size=(R, cfg.batch)))
            o, a = obs[runs[..., 0], m], act[runs[..., 0], m]  # (R, B, T)
            lp = logp_all[runs, o, a]
            loss = L.bc_loss(lp.reshape(-1, T))
        else:
            f, s2, y = (torch.as_tensor(x) for x in _draw_pairs(data, rng, cfg.batch))
            rr = runs[..., 0]
            o1, a1, o2, a2 = obs[rr, f], act[rr, f], obs[rr, s2], act[rr, s2]
            lp1, lp2 = logp_all[runs, o1, a1], logp_all[runs, o2, a2]  # (R, B, T)
            if cfg.method == "sft":
                loss = L.sft_loss(torch.where((y >= 0.5)[..., None], lp1, lp2).reshape(-1, T))
            else:
                if exact is not None:
                    Pt, beh, inv, bid = exact
                    D = sequential_kl_table(Pt, data.gamma, beh, inv, logp_all)  # (R,K,S,A)
                    d1 = D[runs, bid[rr, f][..., None], o1, a1]
                    d2 = D[runs, bid[rr, s2][..., None], o2, a2]
                    logits = L.regret_logits(lp1.reshape(-1, T), lp2.reshape(-1, T),
                                             d1.reshape(-1, T), d2.reshape(-1, T),
                                             lam=cfg.lam, alpha=cfg.alpha)
                else:
                    logits = _logits(cfg, logp_all, (o1, a1, lp1), (o2, a2, lp2),
                                     (labels[rr, f], labels[rr, s2]), ref, runs,
                                     data.gamma if cfg.discounted else None)
                loss = L.preference_loss(logits.reshape(-1), y.reshape(-1).double())
        opt.zero_grad()
        (loss * R).backward()  # mean over runs -> sum: each run keeps its own step size
        opt.step()
    with torch.no_grad():
        return torch.softmax(theta, -1).numpy()


def _logits(cfg: TabularConfig, logp_all, first, second, label_pair, ref, runs, discount):
    """(R * B,) preference logits of the pair method for (first, second) = (obs, act, logp)."""
    (o1, a1, lp1), (o2, a2, lp2) = first, second
    R, B, T = lp1.shape

    def flat(x):
        return x.reshape(R * B, T)

    if cfg.method == "cpl":
        return L.cpl_logits(flat(lp1), flat(lp2), lam=cfg.lam, alpha=cfg.alpha)
    if cfg.method == "ppl-det":
        return L.ppl_deterministic_logits(flat(lp1), flat(lp2), lam=cfg.lam, L=cfg.lookahead,
                                          alpha=cfg.alpha, boundary=cfg.boundary)
    if cfg.method == "dpo":
        return L.dpo_logits(flat(lp1), flat(lp2), flat(ref[runs, o1, a1]),
                            flat(ref[runs, o2, a2]), beta=cfg.dpo_beta)
    # ppl: the exact KL(pi_label(.|s_t) || pi_psi(.|s_t)) at every visited state
    kl1 = L.categorical_kl(label_pair[0], logp_all[runs, o1])
    kl2 = L.categorical_kl(label_pair[1], logp_all[runs, o2])
    return L.ppl_logits(flat(lp1), flat(lp2), flat(kl1), flat(kl2), lam=cfg.lam,
                        L=cfg.lookahead, alpha=cfg.alpha, boundary=cfg.boundary,
                        discount=discount)
