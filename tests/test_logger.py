"""distalign.logger: the CSV logger's file, the TensorBoard extra (real or a stand-in that
records the calls), and ``distalign train --logger`` writing its curves through them."""

from __future__ import annotations

import csv
import math
import sys
import types

import pytest

from distalign.cli import main
from distalign.errors import UserError
from distalign.logger import (
    TENSORBOARD_MISSING,
    CSVLogger,
    Logger,
    TensorBoardLogger,
    check_logger,
    make_logger,
)

TINY = ["--n-quantiles", "8", "--start-steps", "20", "--batch-size", "8", "--quiet"]


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_csv_rows_columns_and_rewrite(tmp_path):
    path = tmp_path / "m.csv"
    log = CSVLogger(path)
    assert isinstance(log, Logger)
    log.log_scalars(0, {"loss": 0.5})
    log.log_scalars(3, {"return": 2.0, "loss": 0.25})
    log.flush()
    first = path.read_text()
    log.log_scalars(7, {"return": -1.0})
    log.close()
    rows = _read(path)
    assert list(rows[0]) == ["step", "loss", "return"]  # first-seen order
    assert [(r["step"], r["loss"], r["return"]) for r in rows] == [
        ("0", "0.5", ""), ("3", "0.25", "2.0"), ("7", "", "-1.0")]
    assert path.read_text().startswith(first)  # the rewrite kept what was written, no repeat
    log.close()  # idempotent
    with pytest.raises(UserError, match="closed"):
        log.log_scalars(8, {"loss": 1.0})


def test_csv_fixed_columns_and_bad_input(tmp_path):
    log = CSVLogger(tmp_path / "m.csv", ["a", "b"])
    log.log_scalars(1, {"b": 1.0})
    log.close()
    assert list(_read(tmp_path / "m.csv")[0].items()) == [("step", "1"), ("a", ""), ("b", "1.0")]
    bad = CSVLogger(tmp_path / "n.csv", ["a"])
    for step, values, msg in ((1, {"c": 1.0}, "not one of"), (-1, {"a": 1.0}, "integer >= 0"),
                              (True, {"a": 1.0}, "integer >= 0"), (1, {"step": 2}, "own column")):
        with pytest.raises(UserError, match=msg):
            bad.log_scalars(step, values)
    with pytest.raises(UserError, match="step column"):
        CSVLogger(tmp_path / "o.csv", ["step", "a"])
    with pytest.raises(UserError, match="unknown logger"):
        check_logger("wandb")


def test_missing_tensorboard_is_one_error_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # makes `import tensorboard` fail
    assert "distalign[tensorboard]" in TENSORBOARD_MISSING
    with pytest.raises(UserError) as e:
        check_logger("tensorboard")
    assert str(e.value) == TENSORBOARD_MISSING
    assert check_logger("csv") == "csv"


class _Writer:
    """Stands in for torch.utils.tensorboard.SummaryWriter, recording add_scalar calls."""

    made: list[_Writer] = []

    def __init__(self, log_dir):
        self.log_dir, self.scalars, self.closed = log_dir, [], False
        _Writer.made.append(self)

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def close(self):
        self.closed = True


@pytest.fixture
def fake_tensorboard(monkeypatch):
    _Writer.made = []
    monkeypatch.setitem(sys.modules, "tensorboard", types.ModuleType("tensorboard"))
    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = _Writer
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    return _Writer


def test_tensorboard_logger_skips_non_finite(tmp_path, fake_tensorboard):
    log = TensorBoardLogger(tmp_path / "tb")
    log.log_scalars(5, {"loss": 0.5, "eval": math.nan, "ret": 3})
    log.close()
    (w,) = fake_tensorboard.made
    assert w.log_dir == str(tmp_path / "tb") and w.closed
    assert w.scalars == [("loss", 0.5, 5), ("ret", 3.0, 5)]


def test_real_tensorboard_writes_event_files(tmp_path):
    pytest.importorskip("tensorboard", reason="pip install 'distalign[tensorboard]'")
    log = make_logger("tensorboard", tmp_path)
    log.log_scalars(1, {"loss": 0.5})
    log.close()
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert _read(tmp_path / "metrics.csv") == [{"step": "1", "loss": "0.5"}]


def _train(out, *extra):
    return main(["train", "--algo", "qrdqn", "--env", "nchain", "--steps", "120", "--out",
                 str(out), "--eval-interval", "60", "--eval-episodes", "1", *TINY, *extra])


def test_train_logs_through_the_logger(tmp_path, fake_tensorboard):
    assert _train(tmp_path / "tb", "--logger", "tensorboard") == 0
    rows = _read(tmp_path / "tb" / "metrics.csv")
    assert list(rows[0]) == ["step", "loss", "episode_return", "eval_return"]
    steps = [int(r["step"]) for r in rows]
    assert steps == sorted(steps) and {"60", "120"} <= {r["step"] for r in rows
                                                         if r["eval_return"]}
    # TensorBoard got exactly the CSV's non-empty cells
    (w,) = fake_tensorboard.made
    assert w.log_dir == str(tmp_path / "tb" / "tensorboard") and w.closed
    cells = [(k, float(v), int(r["step"])) for r in rows for k, v in r.items()
             if k != "step" and v != ""]
    assert w.scalars == cells


def test_train_without_tensorboard_refuses_before_out_exists(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    assert _train(tmp_path / "run", "--logger", "tensorboard") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"distalign: error: {TENSORBOARD_MISSING}"]
    assert not (tmp_path / "run").exists()
