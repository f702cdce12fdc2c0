"""SIGINT / SIGTERM stop a run at its next step with a checkpoint there (distalign.stopping).

The requests here are real signals sent to a real process: to this one from inside a
training callback (so the step it lands on is known exactly), to a ``distalign train``
child, and to this one while a study's spawn workers are busy.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from distalign import stopping
from distalign.distributional.config import AgentConfig
from distalign.distributional.trainer import train
from distalign.experiments.common import Job, run_jobs
from distalign.rundir import RECORD_NAME

pytestmark = pytest.mark.usefixtures("single_thread")

SMALL = dict(n_quantiles=8, hidden=(16,), batch_size=16, start_steps=50, lr=1e-3,
             eps_decay_steps=150, target_update_interval=20, update_interval=2)
KW = dict(progress=False, checkpoint_interval=100, log_every=50, eval_interval=50,
          eval_episodes=1)
TIMEOUT = 300


def _signal_at(step: int, signum: int):
    def on_eval(t, scores):
        if t == step:
            os.kill(os.getpid(), signum)
    return on_eval


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_request_saves_that_step_and_the_resume_is_the_uninterrupted_run(
        tmp_path, signum):
    """Signalled at t = 250, between the t = 200 and t = 300 checkpoints: the run saves at 250,
    so nothing is lost, and resuming to 400 gives every log of the run never stopped."""
    runs, seeds = [AgentConfig(algo="pqr", **SMALL)] * 2, [1, 5]
    _, ref = train(runs, "nchain", seeds, 400, checkpoint=tmp_path / "ref.pt", **KW)
    ck = tmp_path / "run.pt"
    with stopping.handling(), pytest.raises(stopping.StopRequested) as e:
        train(runs, "nchain", seeds, 400, checkpoint=ck, on_eval=_signal_at(250, signum), **KW)
    assert e.value.signum == signum and e.value.exit_status == 128 + signum
    assert e.value.saved == f"{ck} at step 250 of 400"
    assert stopping.pending() is None
    agent, resumed = train(runs, "nchain", seeds, 400, checkpoint=ck, **KW)
    assert agent.t == 400
    np.testing.assert_array_equal(ref.actions, resumed.actions)
    np.testing.assert_array_equal(ref.states, resumed.states)
    assert ref.episodes == resumed.episodes and ref.losses == resumed.losses
    assert ref.evals == resumed.evals


def test_without_a_checkpoint_a_signal_stops_at_once(tmp_path):
    """Nothing to save: the request is not deferred, and the run ends where it is."""
    cfg = AgentConfig(algo="qrdqn", **SMALL)
    with stopping.handling(), pytest.raises(stopping.StopRequested) as e:
        train([cfg], "nchain", [0], 400, progress=False, eval_interval=50, eval_episodes=1,
              on_eval=_signal_at(100, signal.SIGTERM))
    assert e.value.saved is None and e.value.message() == "stopped by SIGTERM"


def test_handlers_are_restored_after_a_command():
    before = signal.getsignal(signal.SIGTERM)
    with stopping.handling():
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before


# --------------------------------------------------------------- the command line, for real

TRAIN = ["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "100000",
         "--checkpoint-interval", "100", "--quiet", "--n-quantiles", "8", "--hidden", "16",
         "--batch-size", "8", "--start-steps", "20"]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signalled_train_saves_says_so_in_one_line_and_exits_128_plus_n(tmp_path, signum):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "distalign.cli", *TRAIN, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + TIMEOUT
        while not (out / "checkpoint.pt").exists():  # inside the loop from here on
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no checkpoint appeared"
            time.sleep(0.02)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + signum, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    name = signal.Signals(signum).name
    prefix = f"distalign: stopped by {name}; saved {out / 'checkpoint.pt'} at step "
    assert lines[0].startswith(prefix), lines[0]
    assert lines[0].endswith(" of 100,000; rerun the same command to resume"), lines[0]
    record = json.loads((out / RECORD_NAME).read_text())
    assert record["status"] == "interrupted"
    from distalign.api.status import run_status

    step = int(lines[0][len(prefix):].split(" ")[0].replace(",", ""))
    assert step >= 100 and run_status(out)["checkpoints"][0]["step"] == step


# ------------------------------------------------------------------ a study's spawn workers

def saving_job(flags: str, name: str, defer: bool) -> dict:
    """A stand-in for a training cell: busy until asked to stop; ``defer`` saves first."""
    Path(flags, f"{name}.started").touch()
    with stopping.deferred() if defer else contextlib.nullcontext():
        for _ in range(3000):  # about 30 s: far longer than the test waits
            time.sleep(0.01)
            if stopping.pending() is not None:
                Path(flags, f"{name}.saved").touch()
                stopping.stop_now(name)
    Path(flags, f"{name}.finished").touch()
    return {"x": np.zeros(1)}


def _signal_when_started(flags: Path, names: tuple[str, ...], signum: int) -> None:
    """Signal this process, from a thread, once every named stand-in job has started."""
    def signal_when_busy():
        deadline = time.monotonic() + TIMEOUT
        while not all((flags / f"{n}.started").exists() for n in names):
            if time.monotonic() > deadline:
                return
            time.sleep(0.02)
        os.kill(os.getpid(), signum)

    threading.Thread(target=signal_when_busy, daemon=True).start()


def test_a_study_asks_each_busy_worker_once_and_keeps_what_they_saved(tmp_path):
    """SIGINT to the study's process while both workers are busy: the one in a saving loop
    saves, the other stops at once, the queued job never starts, and the study ends with
    StopRequested (workers ignore the group's SIGINT; the parent forwards one request)."""
    flags = tmp_path / "flags"
    flags.mkdir()
    jobs = [Job(n, saving_job, dict(flags=str(flags), name=n, defer=d))
            for n, d in (("a", True), ("b", False), ("c", True))]

    _signal_when_started(flags, ("a", "b"), signal.SIGINT)
    with stopping.handling(), pytest.raises(stopping.StopRequested) as e:
        run_jobs(jobs, tmp_path / "study", 2, False, "test")
    assert e.value.signum == signal.SIGINT
    assert "parts" in e.value.saved
    made = sorted(p.name for p in flags.iterdir())
    assert made == ["a.saved", "a.started", "b.started"], made
    assert not list((tmp_path / "study" / "parts").glob("*.npz"))  # no job finished


def finishing_job(flags: str, name: str) -> dict:
    """A stand-in for a cell in its last step: asked to stop, it finishes and returns."""
    Path(flags, f"{name}.started").touch()
    with stopping.deferred():
        for _ in range(3000):
            time.sleep(0.01)
            if stopping.pending() is not None:
                break
    return {"x": np.ones(1)}


def test_a_job_that_finishes_as_the_study_stops_is_reported_with_the_rest(tmp_path):
    """The part of a job that finished while its worker was being stopped is saved, and the
    study's report (``on_part``) is rewritten with it before the study exits."""
    flags = tmp_path / "flags"
    flags.mkdir()
    jobs = [Job("a", finishing_job, dict(flags=str(flags), name="a")),
            Job("b", saving_job, dict(flags=str(flags), name="b", defer=False))]
    reported: list[set] = []

    _signal_when_started(flags, ("a", "b"), signal.SIGTERM)
    with stopping.handling(), pytest.raises(stopping.StopRequested):
        run_jobs(jobs, tmp_path / "study", 2, False, "test",
                 on_part=lambda res: reported.append(set(res)))
    assert reported == [{"a"}]
    assert [p.stem for p in (tmp_path / "study" / "parts").glob("*.npz")] == ["a"]
