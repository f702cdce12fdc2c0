"""Find the ```python blocks of a Markdown file and run them, each in a fresh namespace and a
temporary working directory of its own, under a per-block timeout. Shared by the code-block
test and the wheel test (which runs the quickstart with the installed wheel)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

FENCE = re.compile(r"^(?P<indent>[ \t]*)```python[^\n]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$",
                   re.M | re.S)

RUNNER = r"""
import json, os, signal, sys, tempfile, traceback
blocks, timeout = json.load(open(sys.argv[1])), int(sys.argv[2])
class BlockTimeout(Exception):
    pass
def alarm(signum, frame):
    raise BlockTimeout(f"block ran longer than {timeout} s")
signal.signal(signal.SIGALRM, alarm)
failures = []
for where, code in blocks:
    home = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="block-", dir=home) as cwd:
        os.chdir(cwd)
        signal.alarm(timeout)
        try:
            exec(compile(code, where, "exec"), {"__name__": "__main__"})
        except BaseException:
            failures.append([where, traceback.format_exc(limit=8)])
        finally:
            signal.alarm(0)
            os.chdir(home)
json.dump(failures, open(sys.argv[3], "w"))
"""


def python_blocks(path: Path, root: Path) -> list[tuple[str, str]]:
    """(``file:line``, code) of every ```python block in ``path``, dedented; ``file`` is
    relative to ``root``."""
    text = path.read_text(encoding="utf-8")
    out = []
    for m in FENCE.finditer(text):
        line = text.count("\n", 0, m.start("body")) + 1
        out.append((f"{path.relative_to(root)}:{line}", textwrap.dedent(m.group("body"))))
    return out


def run_blocks(blocks: list[tuple[str, str]], timeout: int, tmp: Path,
               python: str | Path = sys.executable, env: dict | None = None) -> list[list[str]]:
    """Run ``blocks`` in one child interpreter ``python`` (the blocks of one file pay for their
    imports once, and nothing they do reaches the caller); returns [where, traceback] for
    each block that failed or ran past ``timeout`` seconds."""
    spec, result = tmp / "blocks.json", tmp / "failures.json"
    spec.write_text(json.dumps(blocks), encoding="utf-8")
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONDONTWRITEBYTECODE": "1", **(env or {})}
    proc = subprocess.run([str(python), "-c", RUNNER, str(spec), str(timeout), str(result)],
                          cwd=tmp, env=env, capture_output=True, text=True,
                          timeout=timeout * len(blocks) + 120)
    assert proc.returncode == 0 and result.exists(), (
        f"the block runner died (status {proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(result.read_text(encoding="utf-8"))
