"""Statistical functionals ("sketches", Def. 4.3.1) of finitely supported return laws, their
sketch Bellman operators (Def. 4.3.2) and unbiased estimators (Def. 4.3.4), and numerical
decisions of Bellman closedness / unbiasedness (chapter 4, Fig. 4.1, App. B.3)."""

from distalign.sketches.checks import (
    ClosednessResult,
    UnbiasednessResult,
    check_closedness,
    check_unbiasedness,
    find_partner,
)
from distalign.sketches.distribution import DiscreteDist, dirac, mixture, random_discrete, w1
from distalign.sketches.functionals import SKETCHES, Sketch, make_sketch

__all__ = [
    "SKETCHES", "ClosednessResult", "DiscreteDist", "Sketch", "UnbiasednessResult",
    "check_closedness", "check_unbiasedness", "dirac", "find_partner", "make_sketch",
    "mixture", "random_discrete", "w1",
]
