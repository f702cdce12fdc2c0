"""The documentation site builds with ``mkdocs build --strict``, and its API reference covers
every public module.

The strict build is what keeps the docs honest: a broken link between pages, a page missing
from the nav (or a nav entry without its page), and a mkdocstrings cross-reference such as
``[quantile_huber_loss][distalign.distributional.losses.quantile_huber_loss]`` to a function
that was renamed or removed all fail it.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"


def _module_names() -> list[str]:
    names = []
    for f in sorted((ROOT / "src" / "distalign").rglob("*.py")):
        parts = f.with_suffix("").relative_to(ROOT / "src").parts
        if any(p.startswith("_") and p != "__init__" for p in parts):
            continue
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_mkdocs_build_strict(tmp_path):
    for module, extra in (("mkdocs", "docs"), ("material", "docs"), ("mkdocstrings", "docs"),
                          ("mkdocstrings_handlers.python", "docs")):
        pytest.importorskip(module, reason=f"{module} is not installed "
                                           f"(pip install -e '.[{extra}]')")
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file",
         str(ROOT / "mkdocs.yml"), "--site-dir", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**__import__("os").environ, "NO_MKDOCS_2_WARNING": "1"})
    log = "\n".join(line for line in (proc.stdout + proc.stderr).splitlines()
                    if "WARNING" in line or "ERROR" in line or "Aborted" in line)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{log or proc.stderr[-4000:]}"
    # the API page really rendered the docstrings (a silently empty reference would pass)
    api = (site / "api" / "index.html").read_text(encoding="utf-8")
    assert "quantile_huber_loss" in api and "Sherman" in api


def test_api_reference_lists_every_public_module():
    listed = set(re.findall(r"^:::\s*(distalign[\w.]*)\s*$", (DOCS / "api.md").read_text(),
                            flags=re.M))
    missing = [m for m in _module_names() if m not in listed]
    unknown = sorted(listed - set(_module_names()))
    assert not missing, f"docs/api.md has no '::: MODULE' entry for {missing}"
    assert not unknown, f"docs/api.md lists modules that do not exist: {unknown}"


def test_citation_and_changelog_name_the_current_version():
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed (pip install -e '.[docs]')")
    import distalign

    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text(encoding="utf-8"))
    assert cff["cff-version"].startswith("1.2")
    assert cff["version"] == distalign.__version__
    assert cff["title"] == "distalign" and cff["authors"] and cff["license"] == "MIT"
    thesis = [r for r in cff.get("references", []) if r.get("type") == "thesis"]
    assert thesis and "Distributional Perspective" in thesis[0]["title"]
    changelog = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    assert "## [Unreleased]" in changelog
    assert f"## [{distalign.__version__}]" in changelog


def test_readme_quickstart_is_the_docs_quickstart():
    quickstart = DOCS / "quickstart.md"
    if not quickstart.exists():
        pytest.skip("docs/quickstart.md does not exist yet")
    fence = re.compile(r"^```python[^\n]*\n(.*?)^```", re.M | re.S)
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme.split("\n## Quickstart", 1)[1].split("\n## ", 1)[0]
    assert fence.findall(section) == fence.findall(quickstart.read_text(encoding="utf-8")), (
        "the python blocks of README.md's Quickstart section differ from docs/quickstart.md")
