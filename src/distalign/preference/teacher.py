"""A scripted preference teacher with B-Pref's noise models (Lee et al. 2021, "B-Pref").

Online preference learning (§5.3.4, App. C.4.5) asks a teacher to compare two segments. A
human is replaced by a script that sees a per-step score of each segment and answers like one
of B-Pref's simulated teachers:

* **oracle** (``beta = inf``): the segment with the larger score is preferred;
* **stochastic** (finite ``beta``): Bradley-Terry, P(first) = sigma(beta (S1 - S2)), and the
  answer is a Bernoulli draw of it;
* **mistake** (``eps_mistake``): after the rule above, each answer is flipped with this
  probability;
* **skip** (``skip``): a query is not answered when neither segment's (undiscounted) score
  exceeds ``skip * scale``. The teacher cannot tell two uninteresting segments apart;
* **equal** (``equal``): when |S1 - S2| < ``equal * scale`` the answer is "equally
  preferable", label 0.5;
* **myopic** (``gamma``): step t of a T-step segment is weighted gamma^(T-1-t) in the score
  used to decide, so late steps count more (B-Pref weights the recent past of a segment).

``scale`` is B-Pref's margin: the mean return of recent episodes times T / episode length,
i.e. the return of an average segment. The caller passes it, so thresholds track learning.

Conventions shared with :mod:`distalign.preference.data`: the answer is y = P(first
preferred) in {0, 0.5, 1} (B-Pref uses 1 for "second preferred" and -1 for "equal"; we map
them). The undiscounted sums decide skip and equal, as in B-Pref; the myopic weights apply to
the rule itself.

The per-step scores come from the caller. On MetaWorld they are the oracle labeler's
(``envs.metaworld.oracle_windows``): rewards (B-Pref's partial return) or the terms of CPL's
optimal-advantage sum, which telescope (only their sum is meaningful). A myopic gamma < 1 on
telescoped terms would weight V*(s_0) and V*(s_T) but not the advantages inside, which is not
a myopic teacher; :class:`ScriptedTeacher` therefore refuses gamma < 1 for scores marked
``telescoped``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.special import expit

from distalign.errors import require
from distalign.validation import ALLOW_INF, check_config


@dataclass(frozen=True)
class TeacherConfig:
    """B-Pref's teacher parameters (their ``teacher_beta``, ``teacher_gamma``,
    ``teacher_eps_mistake``, ``teacher_eps_skip``, ``teacher_eps_equal``). B-Pref encodes the
    oracle as ``beta <= 0``; here it is ``beta = inf``. Defaults: the oracle teacher that
    PEBBLE's MetaWorld runs and the dissertation use."""

    beta: float = field(default=math.inf, metadata={ALLOW_INF: True})  # inf: the oracle
    gamma: float = 1.0
    eps_mistake: float = 0.0
    skip: float = 0.0
    equal: float = 0.0

    def __post_init__(self) -> None:
        check_config(self, prefix="teacher ")
        require(isinstance(self.beta, int | float) and self.beta > 0,
                f"teacher beta must be > 0 (inf for the oracle), got {self.beta!r}")
        require(0.0 < self.gamma <= 1.0, f"teacher gamma must be in (0, 1], got {self.gamma!r}")
        require(0.0 <= self.eps_mistake <= 0.5,
                f"teacher eps_mistake must be in [0, 0.5], got {self.eps_mistake!r}")
        require(self.skip >= 0 and math.isfinite(self.skip),
                f"teacher skip threshold must be >= 0, got {self.skip!r}")
        require(self.equal >= 0 and math.isfinite(self.equal),
                f"teacher equal threshold must be >= 0, got {self.equal!r}")

    def replace(self, **kw) -> TeacherConfig:
        return dataclasses.replace(self, **kw)


class TeacherAnswers(NamedTuple):
    """Answers to B queries: ``kept`` (B,) bool (False: skipped) and ``label`` (B,) float64,
    P(first preferred) in {0, 0.5, 1}; skipped queries carry NaN."""

    kept: np.ndarray
    label: np.ndarray


def myopic_weights(T: int, gamma: float) -> np.ndarray:
    """B-Pref's myopic weights gamma^(T-1-t), t = 0..T-1: the last step has weight 1."""
    require(T >= 1, f"segment length must be >= 1, got {T}")
    return float(gamma) ** np.arange(T - 1, -1, -1, dtype=np.float64)


def teacher_answers(cfg: TeacherConfig, terms_first: np.ndarray, terms_second: np.ndarray,
                    rng: np.random.Generator, scale: float = 1.0,
                    telescoped: bool = False) -> TeacherAnswers:
    """Answer B queries from per-step scores (B, T) of their two segments (B-Pref teacher).

    Order of the rules (as B-Pref applies them): skip on the undiscounted sums, then the
    rational or Bradley-Terry answer on the myopically weighted sums, then mistakes, then
    "equal" on the undiscounted sums (an equal answer is never flipped)."""
    s1 = np.asarray(terms_first, dtype=np.float64)
    s2 = np.asarray(terms_second, dtype=np.float64)
    require(s1.ndim == 2 and s1.shape == s2.shape,
            f"per-step scores must be two (B, T) arrays of one shape, got {s1.shape} and "
            f"{s2.shape}")
    require(bool(np.isfinite(s1).all() and np.isfinite(s2).all()),
            "segment scores contain NaN or inf")
    require(math.isfinite(scale) and scale >= 0, f"scale must be finite and >= 0, got {scale}")
    require(not (telescoped and cfg.gamma < 1.0),
            "a myopic teacher (gamma < 1) needs per-step scores; optimal-advantage terms "
            "telescope (use the reward scorer or gamma = 1)")
    B, T = s1.shape
    sum1, sum2 = s1.sum(1), s2.sum(1)
    kept = np.ones(B, dtype=bool)
    if cfg.skip > 0:
        kept = np.maximum(sum1, sum2) > cfg.skip * scale
    w = myopic_weights(T, cfg.gamma)
    d = s1 @ w - s2 @ w
    if math.isinf(cfg.beta):
        label = np.where(d > 0, 1.0, np.where(d < 0, 0.0, 0.5))
    else:
        label = (rng.random(B) < expit(cfg.beta * d)).astype(np.float64)
    if cfg.eps_mistake > 0:
        flip = rng.random(B) < cfg.eps_mistake
        label = np.where(flip, 1.0 - label, label)
    if cfg.equal > 0:
        label = np.where(np.abs(sum1 - sum2) < cfg.equal * scale, 0.5, label)
    return TeacherAnswers(kept, np.where(kept, label, np.nan))
