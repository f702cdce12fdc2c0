"""Where a run's scalar metrics go: a small :class:`Logger` protocol and two back ends.

A run logs ``log_scalars(step, {"loss": 0.3, ...})`` as it learns and calls ``close()`` once.
:class:`CSVLogger` (the default) keeps the rows and writes them as one CSV through
:func:`distalign.io.write_csv`, so the file on disk is always complete: the previous version
or the new one, never half a row, whether the run is killed, resumed or rerun.
:class:`TensorBoardLogger` writes TensorBoard event files; it needs the optional
``tensorboard`` package (``pip install 'distalign[tensorboard]'``). ``distalign train
--logger tensorboard`` writes both: ``metrics.csv`` stays the run folder's record.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from distalign.errors import UserError, require

LOGGERS = ("csv", "tensorboard")
TENSORBOARD_MISSING = ("TensorBoard logging needs the tensorboard package: "
                       "pip install 'distalign[tensorboard]'")


@runtime_checkable
class Logger(Protocol):
    """Anything that takes scalar metrics by step; see the module docstring."""

    def log_scalars(self, step: int, values: Mapping[str, float]) -> None: ...

    def close(self) -> None: ...


def _check_step(step: Any) -> int:
    require(isinstance(step, numbers.Integral) and not isinstance(step, bool) and step >= 0,
            f"a logged step must be an integer >= 0, got {step!r}")
    return int(step)


class CSVLogger:
    """One CSV row per ``log_scalars`` call: a ``step`` column, then one column per metric.

    Columns are ``fieldnames`` (after ``step``) if given, else every metric name in the order
    first seen; a row lacks the metrics it did not log (empty cells). The file is rewritten
    atomically by :meth:`flush` and :meth:`close`, with all rows so far, which is what makes
    it safe to read at any time (an append could leave a torn last line)."""

    def __init__(self, path: str | os.PathLike, fieldnames: Sequence[str] | None = None) -> None:
        self.path = Path(path)
        self.fieldnames = None if fieldnames is None else [str(f) for f in fieldnames]
        require(self.fieldnames is None or "step" not in self.fieldnames,
                "CSVLogger adds the step column itself; leave it out of fieldnames")
        self.rows: list[dict[str, Any]] = []
        self.closed = False

    def log_scalars(self, step: int, values: Mapping[str, float]) -> None:
        require(not self.closed, f"the logger of {self.path} is closed")
        row = {"step": _check_step(step)}
        for name, value in values.items():
            require(name != "step", "'step' is the logger's own column, not a metric")
            require(self.fieldnames is None or name in self.fieldnames,
                    f"metric {name!r} is not one of this log's columns "
                    f"({', '.join(self.fieldnames or ())})")
            row[str(name)] = value
        self.rows.append(row)

    def flush(self) -> None:
        """Write every row so far (atomically: a reader sees the old file or the new one)."""
        from distalign.io import write_csv

        names = (self.fieldnames if self.fieldnames is not None
                 else list(dict.fromkeys(k for r in self.rows for k in r if k != "step")))
        write_csv(self.path, self.rows, ["step", *names])

    def close(self) -> None:
        if not self.closed:
            self.flush()
            self.closed = True


def require_tensorboard() -> Any:
    """``torch.utils.tensorboard.SummaryWriter``, or one UserError naming the extra to install
    (called before a run starts, so that a missing package refuses the run, not its end)."""
    try:
        import tensorboard  # noqa: F401  (torch.utils.tensorboard needs it)
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise UserError(TENSORBOARD_MISSING) from None
    return SummaryWriter


class TensorBoardLogger:
    """Each metric as a TensorBoard scalar ``tag`` at ``step``, event files under ``logdir``.

    Non-finite values (a NaN loss) are skipped: TensorBoard would draw them as gaps anyway
    and some of its versions reject them."""

    def __init__(self, logdir: str | os.PathLike) -> None:
        self.logdir = Path(logdir)
        self.writer = require_tensorboard()(log_dir=str(self.logdir))

    def log_scalars(self, step: int, values: Mapping[str, float]) -> None:
        step = _check_step(step)
        for name, value in values.items():
            if isinstance(value, numbers.Real) and math.isfinite(value):
                self.writer.add_scalar(str(name), float(value), step)

    def close(self) -> None:
        self.writer.close()


class MultiLogger:
    """Several loggers fed the same scalars (``--logger tensorboard`` = CSV + TensorBoard)."""

    def __init__(self, loggers: Sequence[Logger]) -> None:
        self.loggers = list(loggers)

    def log_scalars(self, step: int, values: Mapping[str, float]) -> None:
        for logger in self.loggers:
            logger.log_scalars(step, values)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


def check_logger(kind: str) -> str:
    """``kind`` if it names a logger that can be built here, else one UserError (unknown
    name, or TensorBoard without its package)."""
    require(kind in LOGGERS, f"unknown logger {kind!r}; choose one of {', '.join(LOGGERS)}")
    if kind == "tensorboard":
        require_tensorboard()
    return kind


def make_logger(kind: str, out: str | os.PathLike, csv_name: str = "metrics.csv",
                fieldnames: Sequence[str] | None = None) -> Logger:
    """The logger of a run folder ``out``: ``out/csv_name``, plus TensorBoard event files in
    ``out/tensorboard/`` for ``kind="tensorboard"``."""
    check_logger(kind)
    csv_logger = CSVLogger(Path(out) / csv_name, fieldnames)
    if kind == "csv":
        return csv_logger
    return MultiLogger([csv_logger, TensorBoardLogger(Path(out) / "tensorboard")])
