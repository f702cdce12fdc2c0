"""What every study figure shares: a headless pyplot, readable tick labels and the band.

The studies' figures are read next to their tables, by people who did not run them, so they
follow one set of rules (issue 18, "Figures people can read"): constrained layout, the preset
and the number of seeds in the title, step axes labelled 10k / 20k, and a band that stays
inside the quantity's support -- a 95 % percentile-bootstrap interval of the mean, which never
leaves the runs' range, where mean +- std runs below zero for a count or above one for a
success rate. The legend says what the band is (:data:`BAND_LABEL`).
"""

from __future__ import annotations

import numpy as np

#: The legend entry of :func:`mean_band`'s band.
BAND_LABEL = "band: 95% bootstrap CI of the mean"


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend: studies run on machines without a display."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def kilo_ticks(ax, axis: str = "x") -> None:
    """Tick labels 5k, 10k, 20k instead of 5000, 10000 (and at most 5 of them).

    On a log axis only the labels change (1k, 10k), the decades stay where they are."""
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    def fmt(v, _):
        if abs(v) >= 1_000_000:
            return f"{v / 1_000_000:g}M"
        return f"{v / 1000:g}k" if abs(v) >= 1000 else f"{v:g}"

    target = ax.xaxis if axis == "x" else ax.yaxis
    if target.get_scale() != "log":
        target.set_major_locator(MaxNLocator(5))
    target.set_major_formatter(FuncFormatter(fmt))


def bootstrap_mean_ci(values: np.ndarray, level: float = 0.95, resamples: int = 2000,
                      axis: int = 0) -> tuple:
    """Percentile-bootstrap interval of the mean over runs (``axis``). It stays inside the
    runs' range, so a band of counts never goes below 0, which mean +- std does for the
    bimodal N-Chain counts. Fixed resampling seed: the same runs give the same interval."""
    v = np.moveaxis(np.asarray(values, dtype=np.float64), axis, 0)
    n = v.shape[0]
    if n < 2:
        m = v.mean(0)
        return (m, m) if v.ndim > 1 else (float(m), float(m))
    idx = np.random.default_rng(0).integers(0, n, size=(resamples, n))
    means = v[idx].mean(1)
    q = np.quantile(means, [(1 - level) / 2, (1 + level) / 2], axis=0)
    if v.ndim == 1:
        return float(q[0]), float(q[1])
    return q[0], q[1]


def mean_band(ax, x, runs, label: str | None = None, floor: float | None = None, **plot_kw):
    """The mean over runs (rows of ``runs``) as a line, its 95 % bootstrap interval as a band
    in the line's colour; returns the line. ``floor`` clips both from below (a log axis)."""
    runs = np.asarray(runs, dtype=np.float64)
    m = runs.mean(0)
    lo, hi = bootstrap_mean_ci(runs)
    if floor is not None:
        m, lo, hi = (np.maximum(a, floor) for a in (m, lo, hi))
    line, = ax.plot(x, m, label=label, **plot_kw)
    if runs.shape[0] > 1:
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.18, lw=0)
    return line


def band_legend_entry(ax, label: str = BAND_LABEL) -> None:
    """A grey swatch in the legend that says what the coloured bands are."""
    ax.fill_between([], [], [], color="grey", alpha=0.18, label=label)


def n_seeds(n: int, word: str = "seed") -> str:
    """``"1 seed"``, ``"3 seeds"``: the count the titles carry."""
    return f"{n} {word}{'' if n == 1 else 's'}"


__all__ = ["BAND_LABEL", "band_legend_entry", "bootstrap_mean_ci", "kilo_ticks", "mean_band",
           "n_seeds", "pyplot"]
