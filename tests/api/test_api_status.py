"""``distalign status``: what it reads from a run directory, and how it tells a live run, a
stopped one and a damaged checkpoint apart without touching the directory."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys

import pytest
from api_helpers import PPL_TINY, TINY_ARGV

from distalign.api import status as status_mod
from distalign.api.status import format_status, run_status
from distalign.cli import main


@pytest.fixture(scope="module")
def train_run(tmp_path_factory):
    """A finished ``train`` run that kept its 100-step checkpoint."""
    out = tmp_path_factory.mktemp("status") / "qr"
    assert main(["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "100",
                 "--checkpoint-interval", "50", "--eval-interval", "50", "--eval-episodes", "1",
                 "--out", str(out), *TINY_ARGV]) == 0
    return out


def _record(out, **changes) -> None:
    path = out / "run.json"
    rec = json.loads(path.read_text())
    rec.update(changes)
    path.write_text(json.dumps(rec))


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_finished_train_run_reports_its_checkpoint_progress(train_run, capsys):
    s = run_status(train_run)
    assert s["kind"] == "train" and s["state"] == "finished"
    (ck,) = s["checkpoints"]
    assert ck["file"] == "checkpoint.pt" and ck["kind"] == "train checkpoint"
    assert (ck["step"], ck["total"], ck["runs"]) == (100, 100, 1)
    assert ck["eval_step"] == 100 and ck["eval"] is not None
    assert main(["status", str(train_run)]) == 0
    out = capsys.readouterr().out
    assert "status: finished" in out and "step 100 of 100 (100 %)" in out
    assert "steps/s over its" in out and "to go" not in out  # nothing left to go


def test_evals_prints_each_checkpoints_curve_so_far(train_run, capsys):
    (ck,) = run_status(train_run)["checkpoints"]
    assert [t for t, _ in ck["evals"]] == [50, 100] and ck["evals"][-1][1] == ck["eval"]
    assert main(["status", str(train_run)]) == 0
    assert "evaluations" not in capsys.readouterr().out  # only when asked
    assert main(["status", "--evals", str(train_run)]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.startswith("    evaluations (step: score): 50: ") and " · 100: " in line
    assert status_mod._evals_line([(10, None), (20, float("nan")), (30, -1.5)]) == (
        "    evaluations (step: score): 10: - · 20: - · 30: -1.5")
    # a batched cell: each evaluation's lowest and highest run beside the mean
    assert status_mod._evals_line([(10, -50.0), (20, None)], [(-150.0, 12.5), None]) == (
        "    evaluations (step: mean (lowest…highest run)): 10: -50 (-150…12.5) · 20: -")


def test_a_batched_cell_reports_its_lowest_and_highest_run(tmp_path):
    import numpy as np

    payload = {"agent": {"t": 200}, "actions": np.zeros((400, 3)), "seconds": 10.0,
               "episodes": [np.array([[50.0, 1.0]])] * 3,
               "evals": np.array([[100.0, -300.0, 20.0, 40.0], [200.0, 10.0, np.nan, 30.0]])}
    info = status_mod._train_progress(payload)
    assert info["evals"] == [(100, -80.0), (200, 20.0)]
    assert info["eval_ranges"] == [(-300.0, 40.0), (10.0, 30.0)]
    one = status_mod._train_progress({**payload, "episodes": payload["episodes"][:1],
                                      "evals": payload["evals"][:, :2]})
    assert "eval_ranges" not in one  # one run: its score is the whole story


def test_a_checkpoint_gives_the_rate_of_its_latest_stretch(train_run):
    (ck,) = run_status(train_run)["checkpoints"]
    # saved at step 100; the stretch began at the checkpoint of step 50
    assert ck["since_step"] == 50 and 0 < ck["since_seconds"] < ck["seconds"]
    assert "over its last 50 steps" in status_mod._progress(ck)


def test_the_time_to_go_comes_from_the_latest_rate_when_the_checkpoint_has_one():
    # 300 steps in 100 s, the last 100 of them in 20 s: 5 steps/s now, 100 steps to go
    c = {"step": 300, "total": 400, "seconds": 100.0, "since_step": 200, "since_seconds": 80.0}
    assert status_mod._rate(c) == ("3 steps/s over its 100 s of work, 5 over its last 100 "
                                   "steps, about 20 s to go")
    # a checkpoint written before the field existed: the whole run's average
    old = {"step": 300, "total": 400, "seconds": 100.0}
    assert status_mod._rate(old) == "3 steps/s over its 100 s of work, about 33 s to go"


def test_a_study_reports_how_many_of_its_jobs_are_finished_and_names_those_to_go(tmp_path):
    from distalign.experiments import common

    assert status_mod.JOBS == common.JOBS_NAME
    out = tmp_path / "study"
    keys = [f"cell{i}" for i in range(6)]
    jobs = [common.Job(k, _square, {"x": i}) for i, k in enumerate(keys)]
    common.run_jobs(jobs, out, 1, False, "test")
    (out / "run.json").write_text(json.dumps({"kind": "reproduce test", "status": "finished"}))
    assert "  parts/: 6 of 6 finished\n" in format_status(run_status(out))
    for k in keys[1:]:  # as if only the first had finished
        (out / "parts" / f"{k}.npz").unlink()
    s = run_status(out)
    assert s["planned"] == {"parts": 6} and s["to_go"]["parts"] == keys[1:]
    assert "parts/: 1 of 6 finished; to go: cell1, cell2, cell3, cell4 and 1 more" in \
        format_status(s)
    common.plan_jobs(out, [common.Job("later", _square, {"x": 9}), jobs[0]])  # a later wave
    assert run_status(out)["to_go"]["parts"] == [*keys[1:], "later"]
    (out / "parts" / "cell0.npz").unlink()  # none finished: still reported, from the list
    assert "parts/: 0 of 7 finished; to go:" in format_status(run_status(out))
    (out / "parts" / "jobs.json").write_text("{not json")  # unreadable: no parts line
    assert "no parts or checkpoints yet" in format_status(run_status(out))


def _peek(out: str, x: int) -> dict:
    """A stand-in job that reads the study's status while it runs."""
    import numpy as np

    return {"text": np.array(format_status(run_status(out)))}


@pytest.mark.skipif(not os.path.exists("/proc/locks"), reason="reads /proc/locks (Linux)")
@pytest.mark.parametrize("workers", [1, 2])
def test_a_running_study_names_the_jobs_being_computed(tmp_path, workers):
    import socket

    from distalign.experiments import common

    assert status_mod.RUNNING == common.RUNNING_SUFFIX
    out = tmp_path / "study"
    (out / "parts").mkdir(parents=True)
    (out / "run.json").write_text(json.dumps({"kind": "reproduce test", "status": "running"}))
    # left by a killed run, naming a live process: the next run into the folder removes it
    (out / "parts" / "b.running").write_text(json.dumps({"pid": os.getpid(),
                                                          "host": socket.gethostname()}))
    jobs = [common.Job(k, _peek, {"out": str(out), "x": i}) for i, k in enumerate("ab")]
    fd = os.open(out / ".distalign.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the study's command holds it
        res = common.run_jobs(jobs, out, workers, False, "test")
    finally:
        os.close(fd)
    seen = {k: str(res[k]["text"]) for k in "ab"}
    if workers == 1:
        assert "parts/: 0 of 2 finished; to go: a (running), b\n" in seen["a"]
        assert "parts/: 1 of 2 finished; to go: b (running)\n" in seen["b"]
    else:  # each job sees itself running; the other may or may not have started
        assert "a (running)" in seen["a"] and "b (running)" in seen["b"]
    assert not list((out / "parts").glob("*.running"))
    (out / "parts" / "a.npz").unlink()
    (out / "parts" / "a.running").write_text(json.dumps({"pid": os.getpid(),
                                                          "host": socket.gethostname()}))
    # not running (no lock): a marker is not believed
    assert "to go: a\n" in format_status(run_status(out))


def _square(x: int) -> dict:
    import numpy as np

    return {"y": np.array(x * x)}


def test_a_run_whose_process_died_is_reported_stopped_with_how_to_resume(train_run, tmp_path):
    out = tmp_path / "copy"
    out.mkdir()
    for f in train_run.iterdir():
        (out / f.name).write_bytes(f.read_bytes())
    _record(out, status="running", ended=None, pid=_dead_pid())
    s = run_status(out)
    assert s["state"] == "stopped" and "rerun its command" in s["note"]
    assert "status: stopped: its process is gone" in format_status(s)


@pytest.mark.skipif(not os.path.exists("/proc/locks"), reason="reads /proc/locks (Linux)")
def test_a_held_lock_is_a_running_run_whatever_the_recorded_pid(train_run, tmp_path):
    out = tmp_path / "held"
    out.mkdir()
    (out / "run.json").write_text((train_run / "run.json").read_text())
    _record(out, status="running", ended=None, pid=_dead_pid())  # the lock, not the pid, decides
    fd = os.open(out / ".distalign.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        s = run_status(out)
        assert s["state"] == "running" and s["pid"] == os.getpid() and s["via"] == "lock"
    finally:
        os.close(fd)
    assert run_status(out)["state"] == "stopped"


def test_without_proc_locks_the_recorded_pid_on_this_host_decides(train_run, tmp_path,
                                                                 monkeypatch):
    out = tmp_path / "pid"
    out.mkdir()
    (out / "run.json").write_text((train_run / "run.json").read_text())
    monkeypatch.setattr(status_mod, "_lock_holder", lambda _: False)
    _record(out, status="running", pid=os.getpid())
    s = run_status(out)
    assert s["state"] == "running" and s["via"] == "pid"
    _record(out, host="another-host")
    assert run_status(out)["state"] == "unknown"


def test_a_damaged_or_foreign_checkpoint_is_one_line_in_the_report(train_run, tmp_path):
    out = tmp_path / "bad"
    (out / "checkpoints").mkdir(parents=True)
    (out / "run.json").write_text((train_run / "run.json").read_text())
    (out / "checkpoints" / "text.pt").write_text("not a checkpoint\n")
    (out / "checkpoints" / "model.pt").write_bytes((train_run / "model.pt").read_bytes())
    s = run_status(out)
    errors = {c["file"]: c["error"] for c in s["checkpoints"]}
    assert "neither a zip archive nor a pickle" in errors["text.pt"]
    assert "is not a distalign checkpoint file" in errors["model.pt"]
    assert "cannot read:" in format_status(s) and "no parts" not in format_status(s)


def test_the_kinds_status_reads_are_the_writers_kinds():
    pytest.importorskip("metaworld")
    from distalign.distributional import trainer
    from distalign.preference import online, pebble

    assert (status_mod.TRAIN, status_mod.PEBBLE, status_mod.ONLINE) == (
        trainer.CHECKPOINT_KIND, pebble.CHECKPOINT_KIND, online.CHECKPOINT_KIND)


def test_an_online_ppl_checkpoint_reports_its_step_queries_and_success(tmp_path):
    pytest.importorskip("metaworld")
    from distalign.api import OnlinePPL

    ckpt = tmp_path / "checkpoints" / "ppl.pt"
    OnlinePPL(**PPL_TINY, checkpoint_every=500).learn("button-press", 500, checkpoint=ckpt,
                                                      eval_episodes=1)
    (tmp_path / "run.json").write_text(json.dumps({"kind": "online ppl", "status": "finished"}))
    (ck,) = run_status(tmp_path)["checkpoints"]
    assert ck["kind"] == "online PPL checkpoint" and ck["step"] == 500
    assert ck["feedback"] > 0 and ck["eval_step"] == 500 and ck["eval"] in (0.0, 1.0)
    assert ck["total"] == 500 and "step 500 of 500 (100 %)" in format_status(run_status(tmp_path))
    assert ck["since_step"] == 0  # its only checkpoint: the stretch is the whole run


def test_a_pebble_run_reports_its_step_and_success(tmp_path):
    pytest.importorskip("metaworld")
    out = tmp_path / "sac"
    assert main(["online", "pebble", "--task", "button-press", "--steps", "500", "--reward",
                 "true", "--hidden", "32", "--depth", "2", "--batch", "32",
                 "--num-seed-steps", "250", "--eval-every", "250", "--eval-episodes", "1",
                 "--checkpoint", "--checkpoint-every", "250", "--out", str(out)]) == 0
    (ck,) = run_status(out)["checkpoints"]
    assert ck["kind"] == "PEBBLE checkpoint" and (ck["step"], ck["total"]) == (500, 500)
    assert ck["eval_step"] == 500 and ck["eval"] in (0.0, 1.0)
    assert ck["since_step"] == 250 and 0 < ck["since_seconds"] < ck["seconds"]


@pytest.mark.parametrize("make", ["missing", "plain"])
def test_a_directory_that_is_no_run_is_one_error_line(tmp_path, capsys, make):
    target = tmp_path / "x"
    if make == "plain":
        target.mkdir()
    assert main(["status", str(target)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "is not a distalign run directory" in err[0]


def test_a_checkpoint_removed_while_the_report_is_made_is_left_out(tmp_path):
    # a cell that finishes between the listing and the read deletes its checkpoint
    assert status_mod._checkpoint(tmp_path / "checkpoints" / "gone.pt") is None
