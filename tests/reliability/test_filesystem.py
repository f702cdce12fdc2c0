"""Filesystem faults, concurrent and mistaken runs (issue 17, sections 3, 5 and the umask).

Every failure to create or write an output is one line ``distalign: error: cannot write
<path>: <reason>`` with exit status 2 and the earlier outputs intact; a second run into a
directory in use, or a different run into a finished one, is refused in one line; the same run
rerun into its own directory still resumes. The faults use mechanisms that stop root too (the
tests run as root, where chmod stops nothing): RLIMIT_FSIZE (EFBIG), a tiny tmpfs (ENOSPC),
``chattr +i`` (immutable), ``/proc``. A case whose mechanism is missing here is skipped.

Process-level mechanisms (resource limits, signals, two processes and a lock) run real
``python -m distalign.cli`` subprocesses; checks that only depend on the path run
``distalign.cli.main`` in this process, with the command's work replaced by a tripwire to
show the refusal comes before any work.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from distalign import io as dio
from distalign.cli import main
from distalign.rundir import LOCK_NAME, RECORD_NAME, RunDir

TINY = ["--n-quantiles", "8", "--start-steps", "20", "--batch-size", "8", "--quiet"]
TRAIN = ["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "300", *TINY]
LSVI = ["lsvi", "--algo", "sf-lsvi", "--mdp", "riverswim", "--horizon", "3", "--episodes",
        "200", "--mdp-arg", "S=4"]
# an N-Chain study small enough for a test, run through the real `reproduce nchain` path
NCHAIN_TINY = dict(steps=100, seeds=2, settings=[(5.0, 13.0)],
                   agent=dict(n_quantiles=8, start_steps=20, batch_size=8, eps_decay_steps=50))
GRID = {"algos": ["qrdqn"], "envs": ["nchain"], "seeds": [0], "steps": 100}
TIMEOUT = 300  # generous: the CI machine has 2 busy cores; no assertion depends on it


# ------------------------------------------------------------------------------ helpers


def _cli(argv, cwd=None, preexec_fn=None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "distalign.cli", *map(str, argv)],
                          capture_output=True, text=True, timeout=TIMEOUT, cwd=cwd,
                          preexec_fn=preexec_fn, **kw)


def _one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("distalign: error: "), stderr
    assert "Traceback" not in stderr
    return lines[0]


def _run_main(argv, capsys) -> tuple[int, str]:
    """``main(argv)`` in this process: (exit status, stderr); argparse's exit counts too."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def _snapshot(d: Path) -> dict[str, bytes]:
    """Every file under ``d`` (the lock file and temporaries aside; ``_temp_leftovers``
    checks those) with its bytes."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and p.name != LOCK_NAME and p.suffix != ".tmp"}


def _temp_leftovers(d: Path) -> list[Path]:
    return [p for p in d.rglob("*.tmp")]


@contextlib.contextmanager
def _immutable(path: Path):
    """Make ``path`` refuse every change, root included (``chattr +i``); undone on exit so
    pytest can clean up. Skips where the file system or the tool does not support it."""
    if os.geteuid() != 0:  # a plain user is stopped by the mode bits
        mode = path.stat().st_mode
        path.chmod(0o555)
        try:
            yield
        finally:
            path.chmod(stat.S_IMODE(mode))
        return
    if shutil.which("chattr") is None:
        pytest.skip("chattr is not available")
    done = subprocess.run(["chattr", "+i", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"chattr +i is not supported here: {done.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)


@pytest.fixture
def small_fs(tmp_path):
    """A 512 KiB tmpfs (ENOSPC is real there, for root too); skipped without mount rights."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mnt)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)]).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)])


def _fill(fs: Path) -> None:
    """Fill the file system ``fs`` to the last byte."""
    with open(fs / "filler", "wb", buffering=0) as f:
        for block in (4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * block)


def _fsize_limit(nbytes: int):
    """preexec_fn: a file-size limit; CPython ignores SIGXFSZ, so writes fail with EFBIG."""
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return limit


def _wait_for(predicate, proc: subprocess.Popen | None = None, what: str = "") -> None:
    deadline = time.monotonic() + TIMEOUT
    while not predicate():
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the run ended (exit {proc.returncode}) before {what}: {err}")
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _lock_holder(d: Path) -> str:
    with contextlib.suppress(OSError):
        return (d / LOCK_NAME).read_text().strip()
    return ""


# ----------------------------------------------------- section 3: --out that cannot be


@pytest.fixture
def tripwires(monkeypatch):
    """Replace each command's work by a failure: a refusal must come before any of it."""
    import distalign.distributional.trainer as trainer
    import distalign.experiments.metaworld_data as metaworld_data
    import distalign.experiments.sketch_table as sketch_table
    import distalign.experiments.sweep as sweep
    import distalign.lsvi as lsvi

    def tripwire(*_, **__):
        raise AssertionError("the command started its work before refusing --out")

    monkeypatch.setattr(trainer, "train", tripwire)
    monkeypatch.setattr(lsvi, "run_learner", tripwire)
    monkeypatch.setattr(metaworld_data, "generate", tripwire)
    monkeypatch.setattr(sketch_table, "run_sketch_table", tripwire)
    monkeypatch.setattr(sweep, "run_sweep", tripwire)


def _argv(command: str, tmp_path: Path) -> list[str]:
    if command == "sweep":
        grid = tmp_path / "grid.json"
        grid.write_text(json.dumps(GRID))
        return ["sweep", str(grid), "--quiet"]
    return {"train": TRAIN, "lsvi": LSVI,
            "reproduce": ["reproduce", "sketch-table", "--preset", "smoke", "--quiet"],
            "data": ["data", "metaworld", "--task", "door-open", "--segments", "4",
                     "--quiet"]}[command]


COMMANDS = ["train", "lsvi", "reproduce", "data", "sweep"]


@pytest.mark.parametrize("command", COMMANDS)
def test_out_naming_an_existing_file_is_refused_before_any_work(command, tmp_path, capsys,
                                                                 tripwires):
    target = tmp_path / "notes.txt"
    target.write_text("keep me\n")
    code, err = _run_main([*_argv(command, tmp_path), "--out", target], capsys)
    line = _one_error_line(err)
    assert code == 2
    assert line == f"distalign: error: cannot write {target}: it exists and is not a directory"
    assert target.read_text() == "keep me\n"


@pytest.mark.parametrize("command", COMMANDS)
def test_empty_out_is_refused(command, tmp_path, capsys, tripwires, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = _argv(command, tmp_path)
    before = sorted(os.listdir(tmp_path))
    code, err = _run_main([*argv, "--out", ""], capsys)
    assert code == 2
    assert "--out: must not be empty" in _one_error_line(err)
    assert sorted(os.listdir(tmp_path)) == before  # nothing written into the cwd


@pytest.mark.parametrize("command", ["train", "lsvi"])
def test_out_under_proc_is_refused(command, tmp_path, capsys, tripwires):
    if not Path("/proc/self").exists():
        pytest.skip("no /proc")
    code, err = _run_main([*_argv(command, tmp_path), "--out", "/proc/distalign-x"], capsys)
    assert code == 2
    assert _one_error_line(err).startswith("distalign: error: cannot write /proc/distalign-x: ")


# ------------------------------------------------ section 3: faults of a real file system


def test_immutable_directory_one_line_and_outputs_intact(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run_main([*LSVI, "--out", out], capsys)[0] == 0
    before = _snapshot(out)
    with _immutable(out):
        code, err = _run_main([*LSVI, "--out", out], capsys)
    assert code == 2
    assert _one_error_line(err).startswith(f"distalign: error: cannot write {out}")
    assert _snapshot(out) == before and not _temp_leftovers(out)


def test_new_directory_inside_an_immutable_one(tmp_path, capsys):
    parent = tmp_path / "locked"
    parent.mkdir()
    with _immutable(parent):
        code, err = _run_main([*TRAIN, "--out", parent / "run"], capsys)
    assert code == 2
    assert _one_error_line(err).startswith(f"distalign: error: cannot write {parent / 'run'}: ")
    assert not (parent / "run").exists()


def test_file_size_limit_efbig_keeps_old_outputs(tmp_path, capsys):
    """RLIMIT_FSIZE of 3000 bytes: config.json and run.json fit, the 200-episode
    metrics.csv does not; the old metrics.csv stays byte for byte."""
    out = tmp_path / "run"
    assert _run_main([*LSVI, "--out", out], capsys)[0] == 0
    assert (out / "metrics.csv").stat().st_size > 3000
    before = _snapshot(out)
    done = _cli([*LSVI, "--out", out], preexec_fn=_fsize_limit(3000))
    assert done.returncode == 2
    assert _one_error_line(done.stderr) == (
        f"distalign: error: cannot write {out / 'metrics.csv'}: File too large")
    after = _snapshot(out)
    assert after["metrics.csv"] == before["metrics.csv"]
    assert after["results.json"] == before["results.json"]
    assert not _temp_leftovers(out)


def test_file_size_limit_on_a_streamed_checkpoint(tmp_path):
    """torch.save turns EFBIG into an opaque RuntimeError; the writer reports the cause."""
    out = tmp_path / "run"
    done = _cli([*TRAIN, "--checkpoint-interval", "100", "--out", out],
                preexec_fn=_fsize_limit(8192))
    assert done.returncode == 2
    assert _one_error_line(done.stderr) == (
        f"distalign: error: cannot write {out / 'checkpoint.pt'}: File too large")
    assert not (out / "checkpoint.pt").exists() and not _temp_leftovers(out)


def test_full_disk_enospc_keeps_old_outputs(small_fs, capsys):
    out = small_fs / "run"
    assert _run_main([*LSVI, "--episodes", "20", "--out", out], capsys)[0] == 0
    before = _snapshot(out)
    _fill(small_fs)
    done = _cli([*LSVI, "--episodes", "20", "--out", out])
    assert done.returncode == 2
    line = _one_error_line(done.stderr)
    assert line.startswith(f"distalign: error: cannot write {out}") and line.endswith(
        "No space left on device")
    assert _snapshot(out) == before and not _temp_leftovers(out)


def test_directory_made_read_only_during_a_run(tmp_path):
    """The run has written a checkpoint; then its directory stops accepting files."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "distalign.cli", *TRAIN[:6], "100000",
                             *TINY, "--checkpoint-interval", "50", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: (out / "checkpoint.pt").exists(), proc, "the first checkpoint")
        with _immutable(out):
            # The freeze can land in the middle of an atomic write. Its temporary then
            # cannot be renamed or unlinked (the directory refuses both), and a resume
            # sweeps it (rundir); the run must not leave any new one.
            caught = set(_temp_leftovers(out))
            before = _snapshot(out)
            _, err = proc.communicate(timeout=TIMEOUT)
            assert _snapshot(out) == before
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 2
    line = _one_error_line(err)
    assert line.startswith(f"distalign: error: cannot write {out}"), line
    assert set(_temp_leftovers(out)) <= caught


# --------------------------------------------------------------- section 7: the umask


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_output_files_honour_the_umask(umask, mode, tmp_path, capsys):
    out = tmp_path / "run"
    old = os.umask(umask)
    try:
        assert _run_main([*LSVI, "--episodes", "5", "--out", out], capsys)[0] == 0
    finally:
        os.umask(old)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir()}
    assert set(modes) >= {"config.json", "metrics.csv", "results.json", "table.md",
                          RECORD_NAME, LOCK_NAME}
    assert all(m == mode for m in modes.values()), modes


def test_umask_applies_to_a_streamed_checkpoint(tmp_path, capsys):
    out = tmp_path / "run"
    old = os.umask(0o022)
    try:
        code, err = _run_main([*TRAIN, "--steps", "60", "--checkpoint-interval", "50",
                               "--out", out], capsys)
    finally:
        os.umask(old)
    assert code == 0, err
    for name in ("config.json", "results.json", "metrics.csv", "table.md", "checkpoint.pt"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o644, name


# ----------------------------------------------------- section 5: concurrent runs


def test_second_run_into_a_directory_in_use_is_refused(tmp_path, capsys):
    """Start one run, wait until it holds the lock, stop it there (SIGSTOP: no race with its
    end), then try others (here, so another open of the lock file, as a second process would
    do): refused in one line naming the first's pid. The first then finishes with only its
    own files."""
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "distalign.cli", *TRAIN, "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: _lock_holder(out) == str(first.pid), first, "the first run's lock")
        first.send_signal(signal.SIGSTOP)
        try:
            for argv in ([*TRAIN[:6], "400", *TINY, "--out", out],  # another config
                         [*TRAIN, "--out", out],  # the same run
                         [*LSVI, "--out", out],  # another kind
                         [*LSVI, "--out", out, "--overwrite"]):
                code, err = _run_main(argv, capsys)
                assert code == 2
                assert _one_error_line(err) == (
                    f"distalign: error: {out} is in use by another distalign run "
                    f"(pid {first.pid})")
        finally:
            first.send_signal(signal.SIGCONT)
        _, err = first.communicate(timeout=TIMEOUT)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0, err
    record = json.loads((out / RECORD_NAME).read_text())
    assert record["pid"] == first.pid and record["status"] == "finished"
    assert json.loads((out / "config.json").read_text())["steps"] == 300
    assert json.loads((out / "results.json").read_text())["steps"] == 300
    assert _lock_holder(out) == ""  # released


# ------------------------------------------------ section 5: mistaken runs, --overwrite


def test_a_different_kind_of_run_is_refused_and_overwrite_replaces(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run_main([*TRAIN, "--checkpoint-interval", "100", "--out", out], capsys)[0] == 0
    (out / "my-notes.txt").write_text("mine")
    before = _snapshot(out)
    code, err = _run_main([*LSVI, "--out", out], capsys)
    assert code == 2
    assert _one_error_line(err) == (
        f"distalign: error: {out} holds the outputs of distalign train, not lsvi; use "
        "another --out, or --overwrite to replace them")
    assert _snapshot(out) == before
    assert _run_main([*LSVI, "--out", out, "--overwrite"], capsys)[0] == 0
    assert not (out / "checkpoint.pt").exists()  # the train run's files are gone ...
    assert (out / "my-notes.txt").read_text() == "mine"  # ... and only those
    record = json.loads((out / RECORD_NAME).read_text())
    assert record["kind"] == "lsvi" and record["status"] == "finished"
    assert json.loads((out / "config.json").read_text())["command"] == "lsvi"


def test_a_train_with_another_config_over_a_finished_train_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run_main([*TRAIN, "--out", out], capsys)[0] == 0
    before = _snapshot(out)
    code, err = _run_main([*TRAIN, "--lr", "0.002", "--out", out], capsys)
    assert code == 2
    assert "holds the outputs of distalign train with a different config" in (
        _one_error_line(err))
    assert _snapshot(out) == before
    assert _run_main([*TRAIN, "--out", out], capsys)[0] == 0  # the same run: fine
    assert _run_main([*TRAIN, "--lr", "0.002", "--out", out, "--overwrite"], capsys)[0] == 0
    assert json.loads((out / "config.json").read_text())["agent"]["lr"] == 0.002


def test_lsvi_over_an_nchain_study_is_refused(nchain_study, tmp_path, capsys):
    out = tmp_path / "study"
    shutil.copytree(nchain_study, out)
    before = _snapshot(out)
    code, err = _run_main([*LSVI, "--out", out], capsys)
    assert code == 2
    assert "holds the outputs of distalign reproduce nchain, not lsvi" in _one_error_line(err)
    assert _snapshot(out) == before
    assert _run_main([*LSVI, "--out", out, "--overwrite"], capsys)[0] == 0
    left = {p.relative_to(out).as_posix() for p in out.rglob("*")}
    assert left == {"config.json", "metrics.csv", "results.json", "table.md", RECORD_NAME,
                    LOCK_NAME}  # no parts/, no PNGs of the study


def test_an_old_distalign_directory_without_a_record(tmp_path, capsys):
    """Outputs of a version before run.json: a different run is refused; the same train run
    (its config.json has every field of the record) is adopted and resumes."""
    out = tmp_path / "run"
    assert _run_main([*TRAIN, "--checkpoint-interval", "100", "--out", out], capsys)[0] == 0
    (out / RECORD_NAME).unlink()
    code, err = _run_main([*LSVI, "--out", out], capsys)
    assert code == 2 and "from before run.json records" in _one_error_line(err)
    assert _run_main([*TRAIN, "--checkpoint-interval", "100", "--out", out], capsys)[0] == 0
    assert json.loads((out / RECORD_NAME).read_text())["kind"] == "train"


def test_unrelated_files_are_not_a_run(tmp_path, capsys):
    """A folder of the user's own files (``--out .`` in a project) is written into, and a
    later --overwrite by another run deletes only what distalign wrote there."""
    (tmp_path / "paper.tex").write_text("draft")
    assert _run_main([*LSVI, "--episodes", "5", "--out", tmp_path], capsys)[0] == 0
    assert _run_main([*TRAIN, "--out", tmp_path, "--overwrite"], capsys)[0] == 0
    assert (tmp_path / "paper.tex").read_text() == "draft"


def test_a_failed_fresh_run_leaves_no_directory(tmp_path, capsys):
    out = tmp_path / "never"
    code, err = _run_main(["reproduce", "nchain", "--preset", "huge", "--out", out], capsys)
    assert code == 2 and "unknown preset" in err
    assert not out.exists()  # so a corrected rerun is not refused as "another run"


def test_overwrite_removes_a_sweeps_trials_and_refuses_a_running_one(tmp_path, capsys):
    """A sweep's trials are runs of their own below it: --overwrite of the sweep directory
    removes their recorded files too, unless one of them is in use."""
    out = tmp_path / "sweep"
    trial = out / "trials" / "t1"
    with RunDir(out, "sweep", {"grid": 1}, match="kind"):
        dio.write_json(out / "sweep.json", {"grid": 1})
        with RunDir(trial, "train", {"command": "train", "x": 1}):
            dio.write_json(trial / "results.json", {})
            dio.write_bytes(trial / "checkpoint.pt", b"1")
    assert json.loads((out / RECORD_NAME).read_text())["files"] == ["sweep.json"]
    assert json.loads((trial / RECORD_NAME).read_text())["files"] == [
        "checkpoint.pt", "results.json"]
    with RunDir(out, "sweep", {"grid": 2}, match="kind"):  # a grown grid continues the sweep
        pass
    with RunDir(trial, "train", {"command": "train", "x": 1}):  # trial in use
        code, err = _run_main([*LSVI, "--out", out, "--overwrite"], capsys)
    assert code == 2 and f"{trial} is in use by another distalign run" in err
    assert (trial / "results.json").exists()
    assert _run_main([*LSVI, "--out", out, "--overwrite"], capsys)[0] == 0
    assert not (out / "trials").exists() and not (out / "sweep.json").exists()


# ------------------------------------------------------ the same run still resumes


def test_a_killed_checkpointed_train_resumes_in_its_directory(tmp_path, capsys):
    out = tmp_path / "run"
    # 1,900 steps after the first checkpoint: the kill lands before the end under load too
    argv = [*TRAIN[:6], "2000", *TINY, "--checkpoint-interval", "100", "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "distalign.cli", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: (out / "checkpoint.pt").exists(), proc, "the first checkpoint")
    finally:
        proc.kill()
        proc.communicate()
    record = json.loads((out / RECORD_NAME).read_text())
    assert record["status"] == "running"  # killed: no chance to say otherwise
    assert _run_main(argv, capsys)[0] == 0  # the lock died with the process
    record = json.loads((out / RECORD_NAME).read_text())
    assert record["status"] == "finished" and "checkpoint.pt" in record["files"]
    assert json.loads((out / "results.json").read_text())["steps"] == 2000


@pytest.fixture(scope="module")
def nchain_study(tmp_path_factory):
    """``reproduce nchain`` at a preset small enough for a test (the real command path)."""
    import distalign.experiments.nchain as nchain

    mp = pytest.MonkeyPatch()
    mp.setitem(nchain.PRESETS, "test-tiny", NCHAIN_TINY)
    out = tmp_path_factory.mktemp("nchain") / "study"
    try:
        code = main(["reproduce", "nchain", "--preset", "test-tiny", "--out", str(out),
                     "--quiet", "--workers", "1"])
    finally:
        mp.undo()
    assert code == 0
    return out


def test_a_study_rerun_into_its_directory_reuses_its_parts(nchain_study, tmp_path, capsys):
    import distalign.experiments.nchain as nchain

    out = tmp_path / "study"
    shutil.copytree(nchain_study, out)  # copy2: mtimes kept
    parts = {p.name: p.stat().st_mtime_ns for p in (out / "parts").glob("*.npz")}
    assert len(parts) == 4
    # what a killed write leaves: swept on resume; a user's own file is not touched
    stale = [out / ".table.md.1a2b3c4d.tmp", out / "parts" / f".{next(iter(parts))}.00ff00ff.tmp"]
    for f in stale:
        f.write_bytes(b"half")
    (out / "notes.tmp").write_text("mine")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(nchain.PRESETS, "test-tiny", NCHAIN_TINY)
        code, _ = _run_main(["reproduce", "nchain", "--preset", "test-tiny", "--out", out,
                             "--quiet", "--workers", "1"], capsys)
    assert code == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "parts").glob("*.npz")} == parts
    assert json.loads((out / RECORD_NAME).read_text())["status"] == "finished"
    assert not any(f.exists() for f in stale) and (out / "notes.tmp").read_text() == "mine"


def test_a_stray_oserror_is_still_one_line(monkeypatch, capsys):
    """The last resort in main(): an OSError no writer turned into an OutputError."""
    import distalign.cli as cli

    def fail(_):
        raise PermissionError(13, "Permission denied", "/somewhere/file")

    monkeypatch.setattr(cli, "cmd_list", fail)
    code, err = _run_main(["list"], capsys)
    assert code == 2
    assert _one_error_line(err) == "distalign: error: /somewhere/file: Permission denied"
