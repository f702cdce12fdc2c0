"""``distalign label``: the user path end to end, and its errors (one line, exit 2)."""

from __future__ import annotations

import importlib.util

import pytest

from distalign.cli import main

from .conftest import ThreadServer, need_extra


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, qdir):
    for argv in (["label", "queries", "--pairs", "0", "--out", str(tmp_path / "q")],
                 ["label", "queries", "--task", "nonsense-task", "--out", str(tmp_path / "r"),
                  "--pairs", "2"],
                 ["label", "export", "--db", str(tmp_path / "x.sqlite"), "--queries",
                  str(qdir), "--out", str(tmp_path / "x.txt")],
                 ["label", "serve", "--queries", str(tmp_path / "missing"), "--db",
                  str(tmp_path / "l.sqlite"), "--port", "0"]):
        rc, _, err = _run(capsys, *argv)
        assert rc == 2, argv
        assert err.startswith("distalign: error: ") and err.count("\n") == 1, err


def test_a_missing_extra_names_the_label_extra(capsys, monkeypatch, tmp_path, qdir):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "fastapi" else real(name, *a))
    rc, _, err = _run(capsys, "label", "serve", "--queries", str(qdir), "--db",
                      str(tmp_path / "l.sqlite"))
    assert rc == 2 and "'label' extra" in err and "fastapi" in err and err.count("\n") == 1


def test_teach_without_a_server_is_one_line(capsys, tmp_path):
    need_extra()
    from .conftest import free_port

    rc, _, err = _run(capsys, "label", "teach", "--url", f"http://127.0.0.1:{free_port()}",
                      "--token", "x")
    assert rc == 2 and "cannot reach the label server" in err and err.count("\n") == 1


def test_token_teach_stats_export_from_the_command_line(capsys, tmp_path, qdir):
    need_extra()
    from distalign.label.queries import load_queries
    from distalign.label.server import create_app
    from distalign.label.store import Store

    db = tmp_path / "l.sqlite"
    rc, out, err = _run(capsys, "label", "token", "--db", str(db), "--name", "bot", "--role",
                        "teacher")
    token = out.strip()
    assert rc == 0 and len(token) >= 40 and "?token=" in err
    store = Store(db)
    with ThreadServer(create_app(store, load_queries(qdir))) as url:
        rc, out, _ = _run(capsys, "label", "teach", "--url", url, "--token", token,
                          "--max-answers", "10")
    assert rc == 0 and out.startswith("answered 10 queries")
    rc, out, _ = _run(capsys, "label", "stats", "--db", str(db), "--queries", str(qdir))
    assert rc == 0 and '"answers": 10' in out
    rc, out, _ = _run(capsys, "label", "export", "--db", str(db), "--queries", str(qdir),
                      "--out", str(tmp_path / "bp.npz"), "--aggregate", "soft")
    assert rc == 0 and out.startswith(f"wrote {tmp_path / 'bp.npz'}: 10 pairs")


@pytest.mark.parametrize("aggregate", ["bogus"])
def test_export_refuses_an_unknown_aggregation(capsys, tmp_path, qdir, aggregate):
    need_extra()
    rc, _, err = _run(capsys, "label", "export", "--db", str(tmp_path / "n.sqlite"),
                      "--queries", str(qdir), "--out", str(tmp_path / "o.npz"),
                      "--aggregate", aggregate)
    assert rc == 2 and err.count("\n") == 1
