"""Atomic output files and the run-directory contract of DESIGN.md.

Every file is written to a temporary sibling and renamed into place, so an interrupted run
never leaves a truncated ``results.json``; readers of user files never unpickle.
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import BinaryIO

import numpy as np

from distalign import __version__


def _write_atomically(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Run ``write`` on a temporary sibling of ``path``, fsync, then rename over ``path``: an
    interrupted write never leaves a truncated file, and nothing is held in memory twice."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    _write_atomically(path, lambda f: f.write(data))


def save_torch(path: Path, obj) -> None:
    """``torch.save`` streamed to ``path`` atomically: a large checkpoint (a PEBBLE replay is
    ~0.5 GB) is never serialised into memory first. Load it back with ``weights_only=True``."""
    import torch

    _write_atomically(path, lambda f: torch.save(obj, f))


def _jsonable(x):
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path: Path, obj) -> None:
    write_bytes(path, (json.dumps(_jsonable(obj), indent=2) + "\n").encode())


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode())


def write_csv(path: Path, rows: Iterable[Mapping], fieldnames: list[str] | None = None) -> None:
    rows = list(rows)
    if fieldnames is None:
        fieldnames = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fieldnames, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _jsonable(r.get(k, "")) for k in fieldnames})
    write_bytes(path, buf.getvalue().encode())


def save_figure(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    write_bytes(path, buf.getvalue())


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def write_config(out: Path, config: Mapping) -> None:
    """``config.json``: the full resolved config plus version and git commit."""
    write_json(Path(out) / "config.json",
               {"distalign_version": __version__, "git_commit": git_commit(), **config})


def read_json(path: Path):
    with open(path) as f:
        return json.load(f)
