"""A study's folder may be moved, or named by another path, without losing finished work:
a part's digest takes the job's paths inside the folder relative to it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from distalign.experiments.common import Job, load_job_part, load_part, run_jobs, save_part

CALLS: list[int] = []


def counted_job(checkpoint: str, value: int) -> dict:
    """A stand-in cell: records that it ran, returns its argument."""
    CALLS.append(value)
    return {"x": np.full(1, value)}


def _jobs(out: Path, value: int = 1) -> list[Job]:
    return [Job("cell", counted_job, dict(checkpoint=str(out / "checkpoints" / "cell.pt"),
                                          value=value), files=("checkpoint",))]


def _run(out: Path, value: int = 1) -> tuple[list[int], dict]:
    CALLS.clear()
    res = run_jobs(_jobs(out, value), out, 1, False, "test")
    return list(CALLS), res


def test_a_moved_or_respelled_folder_keeps_its_finished_parts(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _run(Path("a"))[0] == [1]
    assert _run(Path("a"))[0] == []
    assert _run(tmp_path / "a")[0] == []  # absolute
    monkeypatch.chdir(tmp_path / "a")
    assert _run(Path("."))[0] == []  # from inside
    monkeypatch.chdir(tmp_path)
    shutil.move("a", "b")
    calls, res = _run(Path("b"))
    assert calls == [] and res["cell"]["x"].tolist() == [1]
    # an argument that changes the result still makes the job run again
    assert _run(Path("b"), value=2)[0] == [2]


def test_a_path_outside_the_folder_still_counts_as_written(tmp_path):
    inside = Job("c", counted_job, dict(checkpoint=str(tmp_path / "a" / "c.pt"), value=1),
                 files=("checkpoint",))
    elsewhere = Job("c", counted_job, dict(checkpoint=str(tmp_path / "x" / "c.pt"), value=1),
                    files=("checkpoint",))
    assert inside.digest(tmp_path / "a") != elsewhere.digest(tmp_path / "a")
    # without ``files`` a path is an ordinary argument
    plain = Job("c", counted_job, inside.kwargs)
    assert plain.digest(tmp_path / "a") == plain.digest() == inside.digest()


@pytest.mark.parametrize("writable", [True, False])
def test_a_part_saved_under_the_old_digest_is_taken_and_saved_again(tmp_path, writable):
    """Parts written before digests were folder-relative name the folder's path; they are
    accepted where that path is the same, and rewritten so that a later move keeps them."""
    out = tmp_path / "a"
    (job,) = _jobs(out)
    path = out / "parts" / "cell.npz"
    save_part(path, job.digest(), {"x": np.full(1, 7)})  # the digest of before
    assert load_part(path, job.digest(out)) is None  # not the new digest yet
    if not writable:
        (out / "parts").chmod(0o555)
    try:
        assert load_job_part(out, job)["x"].tolist() == [7]
    finally:
        (out / "parts").chmod(0o755)
    rewritten = load_part(path, job.digest(out)) is not None
    assert rewritten == writable or not _permissions_enforced(tmp_path)
    if writable:
        shutil.move(out, tmp_path / "b")
        (moved,) = _jobs(tmp_path / "b")
        assert load_job_part(tmp_path / "b", moved)["x"].tolist() == [7]


def _permissions_enforced(tmp_path: Path) -> bool:
    """Whether a read-only folder refuses writes here (root ignores the mode bits)."""
    probe = tmp_path / "probe"
    probe.mkdir()
    probe.chmod(0o555)
    try:
        (probe / "f").write_text("x")
        return False
    except OSError:
        return True
    finally:
        probe.chmod(0o755)


def test_a_study_moved_between_runs_trains_no_finished_cell_again(tmp_path, monkeypatch):
    from distalign.experiments import deep_pqr

    deep_pqr.run_lunarlander("smoke", tmp_path / "a", quiet=True, workers=1)
    shutil.move(tmp_path / "a", tmp_path / "b")

    def must_not_train(**kw):
        raise AssertionError(f"trained {kw['algo']} again")

    must_not_train.__qualname__ = deep_pqr.train_cell.__qualname__
    monkeypatch.setattr(deep_pqr, "train_cell", must_not_train)
    res = deep_pqr.run_lunarlander("smoke", tmp_path / "b", quiet=True, workers=1)
    assert res["complete"]
