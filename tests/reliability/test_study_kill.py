"""A study SIGKILLed part way and rerun into the same ``--out`` gives the results of a study
that was never interrupted: finished jobs come back from ``parts/``, the rest are recomputed,
and a run's numbers do not depend on which of its batch-mates ran in the same process."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")

STUDY = ["reproduce", "nchain", "--preset", "smoke", "--workers", "1", "--quiet"]


def _run(out: Path) -> None:
    subprocess.run([sys.executable, "-m", "distalign.cli", *STUDY, "--out", str(out)],
                   check=True, capture_output=True, timeout=1800)


def _numbers(out: Path):
    """results.json without its wall-clock fields (the only ones a resume may change)."""
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in ("seconds", "wall_seconds")}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x
    return strip(json.loads((out / "results.json").read_text()))


def test_a_killed_study_resumes_to_the_uninterrupted_results(tmp_path):
    whole = tmp_path / "whole"
    _run(whole)
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "distalign.cli", *STUDY, "--out",
                             str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 1800
    try:
        # kill at a point inside the second job: after the first part is written, plus a
        # delay (fixed seed: the point varies with the machine's speed, not between runs)
        while not list((killed / "parts").glob("*.npz")):
            assert proc.poll() is None, "the study ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(random.Random(17).uniform(0.0, 1.0))
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "results.json").exists()
    done = sorted(p.name for p in (killed / "parts").glob("*.npz"))
    assert 1 <= len(done) < 4, done  # four jobs: it stopped part way
    _run(killed)
    assert _numbers(killed) == _numbers(whole)
