"""A SIGKILLed parent leaves no worker processes (issue 17, section 6).

Each case starts a real parent process, waits until its pool workers are busy, SIGKILLs the
parent, and checks that every worker and the multiprocessing resource tracker are gone
within a bounded wait. Processes are found through /proc (Linux only; psutil is not a core
dependency)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux") or
                                not Path("/proc/self/stat").exists(),
                                reason="finds processes through Linux /proc")

# Generous bounds, never asserted as timings: the guards act within ~1 s, but the 2-core CI
# machine may be busy with other tests.
START_TIMEOUT = 120.0
GONE_TIMEOUT = 15.0


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of a live process, None once it is gone. A zombie counts as gone: it has
    exited and only waits for a reaper (a container's pid 1 may never reap it)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    state, ppid = text[text.rindex(")") + 2:].split()[:2]  # the name may hold spaces
    return None if state in ("Z", "X") else (state, int(ppid))


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(
            errors="replace")
    except (FileNotFoundError, ProcessLookupError):
        return ""


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            st = _stat(int(entry.name))
            if st is not None and st[1] == pid:
                out.append(int(entry.name))
    return out


def _wait_for(cond, timeout: float, proc: subprocess.Popen, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        if proc.poll() is not None:
            out = proc.stdout.read() if proc.stdout else ""
            pytest.fail(f"the parent exited ({proc.returncode}) before {what}: {out[-2000:]}")
        time.sleep(0.1)
    proc.kill()
    pytest.fail(f"timed out waiting for {what}")


def _kill_and_check(proc: subprocess.Popen, workers: list[int], tracker: list[int]) -> None:
    watched = workers + tracker
    try:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + GONE_TIMEOUT
        while time.monotonic() < deadline and any(_stat(p) for p in watched):
            time.sleep(0.1)
        alive = {p: _cmdline(p) for p in watched if _stat(p)}
        assert not alive, f"still alive {GONE_TIMEOUT:.0f} s after the parent's SIGKILL: {alive}"
    finally:
        for p in watched:  # never leave strays behind, even when the assertion fails
            if _stat(p):
                os.kill(p, signal.SIGKILL)


SCRIPT = textwrap.dedent('''
    import os, sys, time
    from pathlib import Path

    import numpy as np

    from distalign.experiments.common import Job, run_jobs


    def slow_job(seconds, i, flags):
        Path(flags, str(os.getpid())).write_text("busy")
        time.sleep(seconds)
        return {"x": np.zeros(1)}


    if __name__ == "__main__":
        out, flags = sys.argv[1], sys.argv[2]
        jobs = [Job(f"j{i}", slow_job, {"seconds": 600, "i": i, "flags": flags})
                for i in range(4)]
        run_jobs(jobs, Path(out), workers=2, progress=False, label="slow")
''')


def _env() -> dict:
    src = Path(__file__).resolve().parents[2] / "src"
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(src), *filter(None, [os.environ.get("PYTHONPATH")])])}


def test_run_jobs_workers_exit_when_the_parent_is_killed(tmp_path):
    script = tmp_path / "slow_study.py"
    script.write_text(SCRIPT)
    flags = tmp_path / "flags"
    flags.mkdir()
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "out"), str(flags)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_env())
    try:
        busy = _wait_for(lambda: [int(f.name) for f in flags.iterdir()]
                         if len(list(flags.iterdir())) >= 2 else None,
                         START_TIMEOUT, proc, "two busy workers")
        kids = _children(proc.pid)
        assert set(busy) <= set(kids), (busy, kids)
        tracker = [p for p in kids if "resource_tracker" in _cmdline(p)]
        assert tracker, {p: _cmdline(p) for p in kids}
        _kill_and_check(proc, busy, tracker)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_reproduce_nchain_workers_exit_when_the_cli_is_killed(tmp_path):
    """The real study of the issue's report: SIGKILL while both workers are training."""
    proc = subprocess.Popen([sys.executable, "-m", "distalign.cli", "reproduce", "nchain",
                             "--preset", "smoke", "--workers", "2", "--quiet",
                             "--out", str(tmp_path / "out")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_env())

    in_a_job: set[int] = set()

    def workers() -> list[int] | None:
        """The two spawn workers, once each has been seen inside a job. A worker's guards
        are set up by its pool initializer, so a worker that still imports torch (for many
        seconds on a loaded machine) cannot act on its parent's death yet; each job's
        ``parts/KEY.running`` marker, written by the worker with its pid, says it is past
        that point."""
        for marker in (tmp_path / "out" / "parts").glob("*.running"):
            with contextlib.suppress(OSError, ValueError, KeyError):
                in_a_job.add(int(json.loads(marker.read_text())["pid"]))
        kids = [p for p in _children(proc.pid) if "multiprocessing" in _cmdline(p)
                and "resource_tracker" not in _cmdline(p)]
        return kids if len(kids) >= 2 and set(kids) <= in_a_job else None

    try:
        busy = _wait_for(workers, START_TIMEOUT, proc, "two spawn workers inside their jobs")
        tracker = [p for p in _children(proc.pid) if "resource_tracker" in _cmdline(p)]
        assert tracker
        _kill_and_check(proc, busy, tracker)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
