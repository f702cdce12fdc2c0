"""Shared machinery of the studies: presets, resumable batched jobs, worker processes.

A study is split into *jobs*; each job trains one batch of runs of one algorithm (all seeds
and settings at once, see ``networks.py``) and stores its arrays in ``parts/<key>.npz``
(written atomically, read back with ``allow_pickle=False``). Re-running a study into the same
``--out`` skips the jobs whose part exists and whose recorded config matches, so an
interrupted study resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from distalign.errors import UserError
from distalign.io import write_bytes
from distalign.progress import Progress


@dataclass(frozen=True)
class Job:
    key: str  # file-name-safe identifier
    fn: Callable[..., dict[str, np.ndarray]]  # top-level function, picklable
    kwargs: dict  # JSON-serialisable arguments (recorded for resume checks)

    def digest(self) -> str:
        blob = json.dumps({"fn": self.fn.__qualname__, **self.kwargs}, sort_keys=True,
                          default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _part_path(out: Path, job: Job) -> Path:
    return Path(out) / "parts" / f"{job.key}.npz"


def load_part(path: Path, digest: str) -> dict[str, np.ndarray] | None:
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return None  # unreadable or truncated: recompute
    if str(data.pop("_digest", "")) != digest:
        return None
    return data


def save_part(path: Path, digest: str, data: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, _digest=np.array(digest), **data)
    write_bytes(path, buf.getvalue())


def _init_worker() -> None:
    """One thread per worker: the workers, not the ops, use the cores. The learners' tensors
    are small; torch's OpenMP threads then spend more time spin-waiting than computing (a
    2-thread N-Chain batch ran ~30x slower than a 1-thread one on a busy 2-core machine)."""
    import torch

    torch.set_num_threads(1)
    try:
        import numba

        numba.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def _run_job(fn, kwargs):
    return fn(**kwargs)


def run_jobs(jobs: Sequence[Job], out: Path, workers: int, progress: bool,
             label: str) -> dict[str, dict[str, np.ndarray]]:
    """Run (or reload) every job; returns key -> arrays."""
    results: dict[str, dict[str, np.ndarray]] = {}
    todo = []
    for job in jobs:
        data = load_part(_part_path(out, job), job.digest())
        if data is None:
            todo.append(job)
        else:
            results[job.key] = data
    bar = Progress(len(jobs), f"{label} (jobs)", enabled=progress, done=len(results), every=1)
    if workers <= 1 or len(todo) <= 1:
        _init_worker()
        for job in todo:
            data = job.fn(**job.kwargs)
            save_part(_part_path(out, job), job.digest(), data)
            results[job.key] = data
            bar.update(len(results))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=_init_worker) as pool:
            futures = {pool.submit(_run_job, job.fn, job.kwargs): job for job in todo}
            for fut in as_completed(futures):
                job = futures[fut]
                data = fut.result()
                save_part(_part_path(out, job), job.digest(), data)
                results[job.key] = data
                bar.update(len(results))
    bar.close()
    return results


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def check_preset(name: str, presets: dict) -> dict:
    if name not in presets:
        raise UserError(f"unknown preset {name!r}; choose from {', '.join(presets)}")
    return dict(presets[name])
