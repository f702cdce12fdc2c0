"""Shared machinery of the studies: presets, resumable batched jobs, worker processes.

A study is split into *jobs*; each job trains one batch of runs of one algorithm (all seeds
and settings at once, see ``networks.py``) and stores its arrays in ``parts/<key>.npz``
(written atomically, read back with ``allow_pickle=False``). Re-running a study into the same
``--out`` skips the jobs whose part exists and whose recorded config matches, so an
interrupted study resumes where it stopped.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from distalign import stopping
from distalign.errors import UserError
from distalign.integrity import CorruptFile, manifest, read_npz, verify_manifest, warn
from distalign.io import OutputError, write_bytes, write_json
from distalign.progress import Progress


@dataclass(frozen=True)
class Job:
    key: str  # file-name-safe identifier
    fn: Callable[..., dict[str, np.ndarray]]  # top-level function, picklable
    kwargs: dict  # JSON-serialisable arguments (recorded for resume checks)
    # the arguments that are paths inside the study's folder (a checkpoint, a data folder)
    files: tuple[str, ...] = ()

    def digest(self, out: str | os.PathLike | None = None) -> str:
        """What the job's part is checked against on resume: its function and arguments.

        With ``out`` (the study's folder), the ``files`` arguments enter relative to it:
        where the folder lies does not change what the job computes, so a folder moved, or
        named by another path (absolute, relative, ``.``), keeps its finished parts. Without
        ``out`` they enter as written: the digest of parts saved before that rule (still
        accepted where the path is the same, see :func:`load_job_part`)."""
        kwargs = dict(self.kwargs)
        if out is not None:
            for name in self.files:
                if kwargs.get(name) is not None:
                    kwargs[name] = _relative(kwargs[name], out)
        blob = json.dumps({"fn": self.fn.__qualname__, **kwargs}, sort_keys=True,
                          default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _relative(path: str | os.PathLike, out: str | os.PathLike) -> str:
    """``path`` as ``<out>/a/b``, relative to the study's folder ``out``, however spelled."""
    rel = os.path.relpath(os.path.abspath(path), os.path.abspath(out))
    return "<out>/" + Path(rel).as_posix()


def set_aside(checkpoint: Path, reason: Exception, what: str) -> None:
    """Move a study's checkpoint that cannot be resumed (damaged, or written by another
    version of the job's config) out of the way, to ``<name>.stale-<n><suffix>`` beside it,
    and say so in one line: the job then restarts from step 0, and hours of training are
    never deleted because a config changed under them."""
    checkpoint = Path(checkpoint)
    if not checkpoint.exists():
        return
    n = 0
    while (aside := checkpoint.with_name(f"{checkpoint.stem}.stale-{n}{checkpoint.suffix}")
           ).exists():
        n += 1
    os.replace(checkpoint, aside)
    warn(f"restarting {what} from step 0: {reason} (kept as {aside.name})")


def _part_path(out: Path, job: Job) -> Path:
    return Path(out) / "parts" / f"{job.key}.npz"


JOBS_NAME = "jobs.json"  # beside the parts: every job's key, so `status` can say what is left


def plan_jobs(out: Path, jobs: Sequence[Job]) -> None:
    """Add ``jobs`` to the study's list of its jobs (``parts/jobs.json``, read by ``distalign
    status``). :func:`run_jobs` adds its own; a study that runs its jobs in several calls
    (waves, or a phase whose jobs depend on an earlier one) names the ones it knows of first,
    so the report counts them before they start."""
    path = Path(out) / "parts" / JOBS_NAME
    keys: list[str] = []
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        listed = json.loads(path.read_text())["jobs"]
        if isinstance(listed, list) and all(isinstance(k, str) for k in listed):
            keys = listed
    known = set(keys)
    new = [job.key for job in jobs if job.key not in known]
    if new or not path.exists():
        write_json(path, {"jobs": keys + new})


_RESERVED = ("_checksums", "_digest")


def load_part(path: Path, digest: str) -> dict[str, np.ndarray] | None:
    """The arrays of a finished job, or None when the job must be (re)computed.

    A part is recomputed, with one warning line, whenever it cannot be read *and* validated:
    truncated or empty, damaged (bad CRC, a flipped byte anywhere), some other file in its
    place, arrays missing or differing from its per-array checksum manifest, or computed for
    another configuration (``digest``, the job's). It never raises and never returns arrays
    other than the ones :func:`save_part` wrote."""
    return _load_part(Path(path), (digest,))[0]


def _load_part(path: Path, accepted: tuple[str, ...]
               ) -> tuple[dict[str, np.ndarray] | None, str | None]:
    """:func:`load_part` for any of the ``accepted`` digests; also returns the one it had."""
    if not path.exists():
        return None, None
    try:
        data = read_npz(path, required=_RESERVED)
        listed = data.pop("_checksums")
        if listed.dtype.kind != "U" or listed.shape != ():
            raise CorruptFile("its checksum manifest is not a string")
        verify_manifest(data, str(listed))
        saved = data.pop("_digest")
    except CorruptFile as e:
        warn(f"recomputing {path}: {e}")
        return None, None
    if saved.dtype.kind != "U" or saved.shape != () or str(saved) not in accepted:
        warn(f"recomputing {path}: it was computed for a different configuration")
        return None, None
    return data, str(saved)


def load_job_part(out: Path, job: Job) -> dict[str, np.ndarray] | None:
    """A finished job's arrays from ``out/parts``, or None (see :func:`load_part`).

    A part saved before digests were taken relative to the study's folder (its digest names
    the folder's path as then written) is still accepted when that path is this one, and is
    saved again under the folder-independent digest, so that it survives a later move."""
    path, digest = _part_path(out, job), job.digest(out)
    data, saved = _load_part(path, (digest, job.digest()))
    if data is not None and saved != digest:
        with contextlib.suppress(OSError, OutputError):  # read-only: taken, not rewritten
            save_job_part(out, job, data)
    return data


def save_job_part(out: Path, job: Job, data: dict[str, np.ndarray]) -> None:
    """A finished job's arrays into ``out/parts``, under its folder-relative digest."""
    save_part(_part_path(out, job), job.digest(out), data)


def save_part(path: Path, digest: str, data: dict[str, np.ndarray]) -> None:
    """Write a job's arrays atomically with its config digest and a checksum manifest of
    every array (the manifest goes first in the archive, where losing the end of the zip
    directory cannot drop it)."""
    clash = sorted(set(data) & set(_RESERVED))
    if clash:
        raise ValueError(f"part arrays may not be named {clash}")
    arrays = {"_digest": np.array(digest), **{k: np.asarray(v) for k, v in data.items()}}
    buf = io.BytesIO()
    np.savez_compressed(buf, _checksums=np.array(manifest(arrays)), **arrays)
    write_bytes(path, buf.getvalue())


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
WATCHDOG_SECONDS = 0.5


def exit_with_parent(parent_pid: int, kernel: bool = True) -> None:
    """Make this worker process die when process ``parent_pid`` (its parent) dies.

    A SIGKILLed study otherwise leaves its spawn workers (~450 MB each, busy on a job whose
    result nobody will read) and, through them, the multiprocessing resource tracker alive
    until their jobs end. Two guards, because neither covers every case alone:

    - Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills us the moment the parent
      goes, even while we are deep in a C loop. It fires when the parent *thread* that
      started us exits, so the parent passes ``kernel=True`` only when it starts workers from
      its main thread (whose end is the process's end).
    - a daemon thread polling ``os.getppid()`` every ``WATCHDOG_SECONDS``: portable, and
      covers pools started from other threads. Once the parent is gone we are re-parented,
      so the pid changes.

    SIGKILL / ``os._exit`` rather than a clean shutdown: a worker holds nothing worth saving
    (its files are written atomically, so at most a temporary sibling is left), and a Python
    exception could leave it blocked on the pool's queue, which its sibling workers keep open.
    The spawn start method is assumed: the worker's parent is the process that made the pool
    (a forkserver would be the parent instead).
    """
    if kernel and sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(ctypes.c_int(PR_SET_PDEATHSIG), ctypes.c_ulong(int(signal.SIGKILL)),
                       ctypes.c_ulong(0), ctypes.c_ulong(0), ctypes.c_ulong(0))
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl: the thread covers
            pass
    if os.getppid() != parent_pid:  # the parent died before the guard above was in place
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WATCHDOG_SECONDS)
        os._exit(1)

    threading.Thread(target=watch, name="distalign-parent-watchdog", daemon=True).start()


def _start_worker(parent_pid: int, kernel: bool, then: Callable[[], None] | None,
                  stoppable: bool = False) -> None:
    exit_with_parent(parent_pid, kernel)
    if stoppable:
        stopping.install_in_worker()
    if then is not None:
        then()


def worker_pool(workers: int, initializer: Callable[[], None] | None = None,
                stoppable: bool = False) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawn processes that exit when this process dies (see
    :func:`exit_with_parent`), each running ``initializer`` (a top-level function) first.

    ``stoppable``: the workers ignore SIGINT / SIGTERM and stop on SIGUSR1, which the parent
    sends once with :func:`stop_workers` when it is asked to stop (:mod:`distalign.stopping`).

    Submit to it from the thread that made it: the kernel guard follows the thread that starts
    the workers, which in ``ProcessPoolExecutor`` is the one calling ``submit``."""
    kernel = threading.current_thread() is threading.main_thread()
    return ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                               initializer=_start_worker,
                               initargs=(os.getpid(), kernel, initializer, stoppable))


def stop_workers(pool: ProcessPoolExecutor) -> None:
    """Ask a stoppable pool's workers to stop: jobs not started are cancelled, and each
    worker gets one :data:`~distalign.stopping.WORKER_SIGNAL` (a training loop saves its
    checkpoint and ends; other work ends at once)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # this pool's only
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.pid is not None and proc.is_alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, stopping.WORKER_SIGNAL)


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


RUNNING_SUFFIX = ".running"  # parts/<key>.running while a process computes the job


@contextlib.contextmanager
def _running(marker: Path):
    """``parts/<key>.running`` (the process's pid and host) while the job runs, so that
    ``distalign status`` tells a cell being trained from one waiting for a worker. A marker
    is a hint, not an output: a failed write is ignored, and a killed run's markers are
    removed by the next run into the folder (:func:`run_jobs`, which holds its lock)."""
    tmp = marker.with_name(f".{marker.name}.{os.getpid()}.tmp")
    with contextlib.suppress(OSError):
        tmp.write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
        os.replace(tmp, marker)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            marker.unlink()


def _run_job(fn, kwargs, marker: str):
    with stopping.in_job(), _running(Path(marker)):
        return fn(**kwargs)


def _marker(out: Path, job: Job) -> Path:
    return Path(out) / "parts" / f"{job.key}{RUNNING_SUFFIX}"


def run_jobs(jobs: Sequence[Job], out: Path, workers: int, progress: bool,
             label: str, on_part: Callable[[dict], object] | None = None,
             ) -> dict[str, dict[str, np.ndarray]]:
    """Run (or reload) every job; returns key -> arrays. ``on_part`` is called with the
    results so far (key -> arrays) each time a job finishes, so a long study can report its
    finished jobs before the last one is done; also after a stop request, when jobs finished
    while their workers were being stopped."""
    results: dict[str, dict[str, np.ndarray]] = {}
    todo = []
    for job in jobs:
        data = load_job_part(out, job)
        if data is None:
            todo.append(job)
        else:
            results[job.key] = data
    plan_jobs(out, jobs)
    for job in jobs:  # left by a killed run: no process of this folder is running them
        with contextlib.suppress(OSError):
            _marker(out, job).unlink()
    bar = Progress(len(jobs), f"{label} (jobs)", enabled=progress, done=len(results), every=1)

    def finished(job: Job, data: dict[str, np.ndarray]) -> None:
        save_job_part(out, job, data)
        results[job.key] = data
        bar.update(len(results))
        if on_part is not None and len(results) < len(jobs):  # the caller reports the last
            on_part(dict(results))

    if workers <= 1 or len(todo) <= 1:
        _init_worker()
        try:
            for job in todo:
                with _running(_marker(out, job)):
                    data = job.fn(**job.kwargs)
                finished(job, data)
        except stopping.StopRequested as e:
            bar.close()
            kept = f"the finished jobs in {out / 'parts'}"
            raise stopping.StopRequested(
                e.signum, kept if e.saved is None else f"{e.saved} and {kept}") from None
    else:
        with worker_pool(workers, _init_worker, stoppable=True) as pool:
            futures: dict = {}
            try:
                for job in todo:
                    futures[pool.submit(_run_job, job.fn, job.kwargs,
                                        str(_marker(out, job)))] = job
                for fut in as_completed(futures):
                    finished(futures[fut], fut.result())
            except stopping.StopRequested as e:
                stop_workers(pool)
                before = len(results)
                _collect_stopped(futures, out, results)
                bar.close()
                if on_part is not None and len(results) > before:
                    on_part(dict(results))  # jobs that finished as the request came
                raise stopping.StopRequested(
                    e.signum, f"the finished jobs in {out / 'parts'} (and a checkpoint of "
                    "each running job that keeps one)") from None
    bar.close()
    return results


def _collect_stopped(futures: dict, out: Path, results: dict) -> None:
    """After :func:`stop_workers`: wait for the jobs that were running, keeping the parts of
    those that finished before the request reached them."""
    from concurrent.futures import CancelledError
    from concurrent.futures.process import BrokenProcessPool

    for fut, job in futures.items():
        if job.key in results:
            continue
        try:
            data = fut.result()
        except (CancelledError, BrokenProcessPool, KeyboardInterrupt):
            continue
        save_job_part(out, job, data)
        results[job.key] = data


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def check_preset(name: str, presets: dict) -> dict:
    if name not in presets:
        raise UserError(f"unknown preset {name!r}; choose from {', '.join(presets)}")
    return dict(presets[name])
