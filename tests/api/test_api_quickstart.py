"""docs/quickstart.md's Python block runs as written (save, load and evaluate included)."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "quickstart.md"


def test_the_quickstart_runs(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)  # it saves cartpole.pt into the working directory
    exec(compile(blocks[0], str(DOC), "exec"), {"__name__": "__quickstart__"})
    assert (tmp_path / "cartpole.pt").is_file()
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("mean return:") and float(line.split(":")[1]) >= 8
