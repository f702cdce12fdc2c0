"""Atomic output files and the run-directory contract of DESIGN.md.

Every file is written to a temporary sibling and renamed into place, so an interrupted run
never leaves a truncated ``results.json``; readers of user files never unpickle. A write the
file system refuses (no space, a file-size limit, a read-only or immutable directory) raises
:class:`OutputError`, one line naming the path, and leaves the old file as it was. Files get
the permissions of the umask (0644 under the usual 022), like any file the user creates.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
import secrets
import subprocess
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import BinaryIO

import numpy as np

from distalign import __version__
from distalign.errors import UserError


class OutputError(UserError):
    """An output file or directory that cannot be created or written (a full disk, a file-size
    limit, a read-only or immutable directory, ``--out`` naming a file): one line naming the
    path and the system's reason, exit status 2 like every user error. Earlier outputs are
    intact, since nothing is ever written in place."""


def output_error(path: str | os.PathLike, err: OSError) -> OutputError:
    """``cannot write <path>: <reason>`` for an ``OSError`` raised while writing ``path``."""
    reason = err.strerror or str(err) or type(err).__name__
    return OutputError(f"cannot write {os.fspath(path) or repr('')}: {reason}")


# Called with the final path of every completed write; distalign.rundir uses it to record
# which files a run made, so that --overwrite removes exactly those.
write_observers: list[Callable[[Path], None]] = []

TEMP_SUFFIX = ".tmp"


class _Guarded:
    """A file whose ``write`` remembers the first ``OSError`` it raised: serialisers such as
    ``torch.save`` turn ENOSPC / EFBIG into an opaque ``RuntimeError`` ("unexpected pos"), and
    the cause is what the user needs to read."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self._f.write(data)
        except OSError as e:
            self.error = self.error or e
            raise

    def __getattr__(self, name: str):
        return getattr(self._f, name)


def _create_temp(directory: Path, name: str) -> tuple[int, str]:
    """A new, empty temporary sibling ``.NAME.XXXXXXXX.tmp`` opened for writing.

    Created with mode 0o666 so the kernel applies the umask (and any default ACL) exactly as
    for a file the user made by hand: ``tempfile.mkstemp`` would force 0600, and chmodding
    afterwards would need the process umask, which can only be read by changing it (racy
    with threads)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = os.path.join(directory, f".{name}.{secrets.token_hex(4)}{TEMP_SUFFIX}")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary file name", str(directory))


def _write_atomically(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Run ``write`` on a temporary sibling of ``path``, fsync, then rename over ``path``: an
    interrupted write never leaves a truncated file, and nothing is held in memory twice.

    Any failure of the file system (no space, file too large, permission, read-only) raises
    :class:`OutputError` naming ``path``, after removing the temporary file; ``path`` itself
    is then exactly as it was."""
    path = Path(path)
    tmp: str | None = None
    guard: _Guarded | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _create_temp(path.parent, path.name)
        with os.fdopen(fd, "wb") as f:
            guard = _Guarded(f)
            write(guard)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise output_error(path, e) from None
    except Exception as e:
        if guard is not None and guard.error is not None:
            raise output_error(path, guard.error) from e
        raise
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    for observe in list(write_observers):
        observe(path)


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    _write_atomically(path, lambda f: f.write(data))


def save_torch(path: Path, obj) -> None:
    """``torch.save`` streamed to ``path`` atomically: a large checkpoint (a PEBBLE replay is
    ~0.5 GB) is never serialised into memory first. Load it back with ``weights_only=True``."""
    import torch

    _write_atomically(path, lambda f: torch.save(obj, f))


def jsonable(x):
    """``x`` with numpy scalars and arrays as Python numbers and lists, mapping keys as
    strings and non-finite floats as None (JSON null): what strict JSON accepts."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path: Path, obj) -> None:
    write_bytes(path, (json.dumps(jsonable(obj), indent=2) + "\n").encode())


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
        w.writerow({k: jsonable(r.get(k, "")) for k in fieldnames})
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


def read_json(path: Path, expect: type | tuple[type, ...] | None = dict):
    """A JSON file distalign wrote (``config.json``, a cache, an evaluation log), or a
    :class:`UserError` line naming it: unreadable, not UTF-8, not valid JSON (a truncated
    file), or a top-level value that is not an ``expect`` (an object by default; ``None``
    accepts any). Callers that can recompute the file catch the error and warn."""
    kinds = {dict: "an object", list: "a list", str: "a string", int: "a number",
             float: "a number", bool: "true or false", type(None): "null"}
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise UserError(f"{path} is not UTF-8 text (byte {e.start})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        why = "it is empty" if not text.strip() else (
            f"line {e.lineno} column {e.colno}: {e.msg}")
        raise UserError(f"{path} is not valid JSON ({why}); it may be truncated") from None
    except RecursionError:
        raise UserError(f"{path} is nested too deeply to read") from None
    if expect is not None and not isinstance(obj, expect):
        want = expect if isinstance(expect, tuple) else (expect,)
        raise UserError(f"{path} holds {kinds.get(type(obj), type(obj).__name__)}, expected "
                        f"{' or '.join(kinds.get(t, t.__name__) for t in want)}")
    return obj
