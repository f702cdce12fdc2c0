"""One validated config for every chapter-4 learner (the CLI and the studies build on it)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from distalign.errors import require
from distalign.validation import check_config

ALGORITHMS = {
    "sf-lsvi": "SF-LSVI: N normalized-moment ridge regressions, width bonus on the first (Alg. 3)",
    "lsvi-ucb": "LSVI-UCB (Jin et al. 2020): ridge regression of r + V, bonus c ||phi||_{L^-1}",
    "lsvi-egreedy": "LSVI without bonus, epsilon-greedy actions",
    "ucbvi-hoeffding": "UCBVI with the Hoeffding bonus (Azar et al. 2017, Alg. 1)",
    "ucbvi-bernstein": "UCBVI with the Bernstein-Freedman bonus (Azar et al. 2017, Alg. 4)",
    "random": "uniformly random actions",
}


def _f(default, help: str):
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class LSVIConfig:
    """Hyperparameters of a chapter-4 learner; unused fields are ignored by other learners."""

    algo: str = _f("sf-lsvi", "learner: " + ", ".join(ALGORITHMS))
    n_moments: int = _f(4, "SF-LSVI: number of normalized moments N (N = 1 is LSVI-UCB)")
    lam: float = _f(1.0, "ridge regulariser lambda of Lambda_h = sum phi phi^T + lambda I")
    bonus: float = _f(
        1.0, "bonus scale c: bonus = c ||phi||_{Lambda^-1}; for SF-LSVI c = 2 sqrt(beta), the "
        "closed-form width of the confidence ellipsoid of Lemma 4.5.4; for LSVI-UCB c = beta; "
        "for UCBVI the multiplier of its bonus")
    normalize: bool = _f(True, "SF-LSVI: regress E[Z^n]/H^(n-1) (Sec. 4.4) instead of E[Z^n]")
    cross_term_bonus: bool = _f(
        True, "SF-LSVI: the first moment inside the binomial cross terms of the higher-moment "
        "targets is the optimistic V (Alg. 3 lines 10-12, literal) rather than the regression's")
    pooled: bool = _f(False, "SF-LSVI: regress on the data of every step h' (Alg. 5 line 5 "
                      "read literally) instead of step h only")
    project: bool = _f(True, "SF-LSVI: project infeasible moment vectors back onto the moment "
                       "space of [0, H] (counted); off = Alg. 3's clipping only")
    projection: str = _f("sequential", "SF-LSVI: how to project: sequential (clip each moment "
                         "into its interval given the lower ones; fast) or nearest (least "
                         "squares on a grid law; slow)")
    epsilon: float = _f(0.1, "lsvi-egreedy: probability of a uniformly random action")
    delta: float = _f(0.1, "failure probability delta in the UCBVI log term and theory bonus")
    features: str = _f("auto", "feature map: auto (the MDP's own if linear, else one-hot), "
                       "onehot, own")
    refresh: int = _f(1000, "episodes between exact re-inversions of Lambda (Sherman-Morrison "
                      "in between)")

    def __post_init__(self) -> None:
        check_config(self)  # types, and every float finite (lam = inf is no regulariser)
        require(self.algo in ALGORITHMS,
                f"unknown algorithm {self.algo!r}; choose from {', '.join(ALGORITHMS)}")
        require(self.n_moments >= 1, f"n_moments must be >= 1, got {self.n_moments}")
        require(self.n_moments <= 12, f"n_moments must be <= 12 (H^n overflows conditioning), "
                f"got {self.n_moments}")
        require(self.lam > 0, f"lam must be > 0, got {self.lam}")
        require(self.bonus >= 0 and math.isfinite(self.bonus),
                f"bonus must be a finite number >= 0, got {self.bonus}")
        require(0.0 <= self.epsilon <= 1.0, f"epsilon must be in [0, 1], got {self.epsilon}")
        require(0.0 < self.delta < 1.0, f"delta must be in (0, 1), got {self.delta}")
        require(self.features in ("auto", "onehot", "own"),
                f"features must be auto, onehot or own, got {self.features!r}")
        require(self.projection in ("sequential", "nearest"),
                f"projection must be sequential or nearest, got {self.projection!r}")
        require(self.refresh >= 1, f"refresh must be >= 1, got {self.refresh}")

    def replace(self, **kw) -> LSVIConfig:
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def theory_bonus(algo: str, n_moments: int, H: int, d: int, K: int, delta: float) -> float:
    """The bonus scale the analyses prescribe, with their unspecified constants set to 1.

    SF-LSVI (Lemma 4.5.4): beta = N H^2 (log(T/delta) + log N(F^N, 1/T)), T = KH, with the
    covering number of an N*d-parameter linear class of weights bounded by W = H sqrt(d K)
    (ridge weights' norm, Jin et al. Lemma B.2) taken as log N = N d log(1 + 2 W T); the width of
    the confidence ellipsoid is then 2 sqrt(beta) ||phi||_{Lambda^-1}.
    LSVI-UCB (Jin et al. 2020, Thm 3.1): beta = c d H sqrt(iota), iota = log(2 d T / delta).
    Both are known to over-explore badly in practice; the regret study sweeps the scale."""
    T = K * H
    if algo == "sf-lsvi":
        W = H * math.sqrt(d * K)
        beta = n_moments * H**2 * (math.log(T / delta)
                                   + n_moments * d * math.log(1 + 2 * W * T))
        return 2.0 * math.sqrt(beta)
    return d * H * math.sqrt(math.log(2 * d * T / delta))
