"""distalign: the algorithms of "A Distributional Perspective on Human-Aligned Decision
Making under Uncertainty", implemented to the equation and checked against exact ground truth."""

__version__ = "0.1.0"
