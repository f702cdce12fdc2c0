"""Model files: a foreign, corrupt, other-version, other-class or other-space file is one line
(``ModelFileError``; exit status 2 in the CLI)."""

from __future__ import annotations

import pickle

import pytest
import torch

from distalign import PQR, QRDQN, ModelFileError, evaluate, load
from distalign.api import model_file
from distalign.cli import main
from distalign.integrity import save_checked


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text and text
    return text


def test_foreign_files_are_refused_in_one_line(cartpole_model, tmp_path):
    _, good = cartpole_model
    cases = {"garbage.pt": b"\x00garbage" * 10,
             "pickle.pt": pickle.dumps({"weights": [1, 2, 3]})}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    torch.save({"net": torch.zeros(3)}, tmp_path / "plain.pt")  # a torch file, not ours
    save_checked(tmp_path / "ckpt.pt", {"t": torch.tensor(1)}, "train checkpoint", None)
    raw = bytearray(good.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "flipped.pt").write_bytes(bytes(raw))
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[: len(raw) // 3])
    for name in ("garbage.pt", "pickle.pt", "plain.pt", "ckpt.pt", "flipped.pt", "cut.pt"):
        with pytest.raises(ModelFileError) as exc:
            load(tmp_path / name)
        assert name in _one_line(exc)
    with pytest.raises(ModelFileError, match="no model at"):
        load(tmp_path / "missing")


def test_another_version_or_class_or_space(cartpole_model, tmp_path, monkeypatch):
    model, good = cartpole_model
    monkeypatch.setattr(model_file, "__version__", "0.0.1")
    old = model.save(tmp_path / "old.pt")
    monkeypatch.undo()
    with pytest.raises(ModelFileError) as exc:
        QRDQN.load(old)
    assert "saved by distalign 0.0.1" in _one_line(exc)
    with pytest.raises(ModelFileError) as exc:
        PQR.load(good)
    assert "class QRDQN, not PQR" in _one_line(exc)
    assert isinstance(load(good), QRDQN)  # the generic loader takes any class
    with pytest.raises(ModelFileError) as exc:
        evaluate(load(good), "Acrobot-v1", episodes=1)
    assert "observation space Box(4,)" in _one_line(exc)


def test_the_cli_refuses_a_bad_model_with_exit_2(cartpole_model, tmp_path, capsys):
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    for argv in (["eval", "--model", str(tmp_path / "bad.pt")],
                 ["eval", "--model", str(cartpole_model[1]), "--env", "Acrobot-v1"],
                 ["eval", "--model", str(tmp_path)]):  # a directory without model.pt
        assert main([*argv, "--episodes", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("distalign: error:"), err
