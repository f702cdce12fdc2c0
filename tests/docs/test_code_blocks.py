"""Every ```python block of README.md and docs/**/*.md runs.

Each block runs in a fresh namespace, in a temporary working directory of its own, under a
per-block timeout (``docblocks.run_blocks``); the blocks of one file share one child
interpreter, so nothing a block does reaches the test session. A block that must not run
belongs in a ```bash or ```text block.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from docblocks import python_blocks, run_blocks

ROOT = Path(__file__).resolve().parents[2]
BLOCK_TIMEOUT_S = 120
QUICKSTART = ROOT / "docs" / "quickstart.md"


def covered_by_wheel_test() -> set[str]:
    """The quickstart's blocks (also the README's), which tests/docs/test_wheel.py runs with
    the installed wheel whenever ``build`` is installed: run once, not twice or three times."""
    if importlib.util.find_spec("build") is None or not QUICKSTART.exists():
        return set()
    return {code for _, code in python_blocks(QUICKSTART, ROOT)}


def markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


FILES = [p for p in markdown_files() if python_blocks(p, ROOT)]


def test_extractor_finds_indented_and_plain_blocks(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("text\n```python\na = 1\n```\n- item\n\n    ```python\n    b = 2\n    ```\n"
                   "```bash\nnot python\n```\n", encoding="utf-8")
    blocks = python_blocks(doc, root=tmp_path)
    assert [code for _, code in blocks] == ["a = 1\n", "b = 2\n"]
    assert blocks[0][0] == "x.md:3"


def test_docs_have_python_blocks():
    assert FILES, "no ```python block found in README.md or docs/"


def test_runner_reports_failures_timeouts_and_isolates_blocks(tmp_path):
    blocks = [("a.md:1", "open('here.txt', 'w').write('x')\nleak = 1\n"),
              ("a.md:5", "import os\nassert not os.path.exists('here.txt')\n"),  # own cwd
              ("a.md:9", "print(leak)\n"),  # own namespace
              ("a.md:12", "import time\ntime.sleep(30)\n")]
    failures = run_blocks(blocks, timeout=2, tmp=tmp_path)
    assert [where for where, _ in failures] == ["a.md:9", "a.md:12"]
    assert "NameError" in failures[0][1]
    assert "longer than 2 s" in failures[1][1]


@pytest.mark.parametrize("path", FILES, ids=[str(p.relative_to(ROOT)) for p in FILES])
def test_python_blocks_run(path, tmp_path):
    covered = covered_by_wheel_test()
    blocks = [(where, code) for where, code in python_blocks(path, ROOT) if code not in covered]
    if not blocks:
        pytest.skip("the quickstart runs in tests/docs/test_wheel.py, with the installed wheel")
    failures = run_blocks(blocks, BLOCK_TIMEOUT_S, tmp_path)
    assert not failures, "\n\n".join(f"{where} failed:\n{tb}" for where, tb in failures)
