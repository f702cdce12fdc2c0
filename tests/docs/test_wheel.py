"""``python -m build`` makes a wheel that installs into a clean environment and works there.

The environment is a fresh venv whose own site-packages holds only the wheel; the
dependencies (torch and the rest) are borrowed from the running interpreter by a ``.pth``
line, so nothing is downloaded. The editable install of the checkout is *not* visible there
(``.pth`` files of a borrowed directory are not processed), which the tests check: whatever
runs, runs from the wheel. The modules of the development extras are blocked while the
command line and the quickstart run, so the core install must suffice for them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from docblocks import python_blocks, run_blocks

ROOT = Path(__file__).resolve().parents[2]
DEV_ONLY = ("pytest", "xdist", "hypothesis", "ruff", "build", "mkdocs", "material", "mkdocstrings")

# A sitecustomize.py on PYTHONPATH runs at interpreter start, also under the console script.
# Blocked modules are "found" without an origin (libraries probing with find_spec, as torch
# does, then ignore them) and fail with ModuleNotFoundError when imported.
BLOCK_DEV = f"""
import importlib.abc, importlib.machinery, sys
class _Blocked(importlib.abc.Loader):
    def create_module(self, spec):
        raise ModuleNotFoundError(f"{{spec.name}} is a development dependency, blocked here",
                                  name=spec.name)
    def exec_module(self, module):
        pass
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {DEV_ONLY!r}:
            return importlib.machinery.ModuleSpec(name, _Blocked())
        return None
sys.meta_path.insert(0, _Block())
"""


def _run(cmd, cwd, timeout=300, env=None):
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env=None if env is None else {**os.environ, **env})
    assert proc.returncode == 0, f"{cmd[:3]} failed ({proc.returncode}):\n{proc.stdout[-3000:]}" \
                                 f"\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    pytest.importorskip("build", reason="the 'build' package is not installed "
                                        "(pip install -e '.[dev]')")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "checkout"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    shutil.copytree(ROOT / "src", src / "src",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc"))
    _run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir",
          str(tmp / "dist"), str(src)], cwd=tmp)
    (wheel,) = (tmp / "dist").glob("distalign-*.whl")

    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp)
    py = venv / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     cwd=tmp).stdout.strip())
    (site / "_borrowed_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
          "--no-index", "--quiet", str(wheel)], cwd=tmp)
    blocker = tmp / "block-dev"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text(BLOCK_DEV)
    return {"tmp": tmp, "py": py, "bin": venv / "bin", "site": site, "wheel": wheel,
            "no_dev": {"PYTHONPATH": str(blocker)}}


def test_wheel_installs_the_package_its_metadata_and_py_typed(installed):
    out = _run([str(installed["py"]), "-c",
                "import distalign, importlib.metadata as m, pathlib; "
                "p = pathlib.Path(distalign.__file__).parent; "
                "print(p); print(distalign.__version__, m.version('distalign')); "
                "print((p / 'py.typed').exists()); "
                "print(sorted(f.name for f in m.distribution('distalign').files "
                "if 'licenses' in str(f)))"],
               cwd=installed["tmp"]).stdout.split("\n")
    where, versions, typed, licenses = out[:4]
    assert Path(where).is_relative_to(installed["site"]), f"imported from {where}, not the wheel"
    version, meta_version = versions.split()
    assert version == meta_version, "distalign.__version__ and the wheel's metadata disagree"
    assert typed == "True", "py.typed is missing from the wheel"
    assert "LICENSE" in licenses


def test_wheel_holds_every_file_of_the_package(installed):
    """Package data (py.typed, the labelling app's static files, ...) must be declared in
    pyproject.toml's package-data, or the wheel silently lacks it."""
    package = ROOT / "src" / "distalign"
    wanted = {str(f.relative_to(package)) for f in package.rglob("*")
              if f.is_file() and "__pycache__" not in f.parts and f.suffix != ".pyc"}
    got_dir = installed["site"] / "distalign"
    got = {str(f.relative_to(got_dir)) for f in got_dir.rglob("*")
           if f.is_file() and "__pycache__" not in f.parts and f.suffix != ".pyc"}
    assert not sorted(wanted - got), f"missing from the wheel: {sorted(wanted - got)}"


def test_installed_command_line_runs_without_dev_dependencies(installed):
    proc = _run([str(installed["bin"] / "distalign"), "list"], cwd=installed["tmp"],
                env=installed["no_dev"])
    assert "nchain" in proc.stdout and "ppl-online" in proc.stdout
    blocked = subprocess.run([str(installed["py"]), "-c", "import pytest"],
                             env={**os.environ, **installed["no_dev"]}, capture_output=True)
    assert blocked.returncode != 0, "the development-module blocker is not active"


def test_installed_quickstart_runs_without_dev_dependencies(installed, tmp_path):
    quickstart = ROOT / "docs" / "quickstart.md"
    if not quickstart.exists():
        pytest.skip("docs/quickstart.md does not exist yet")
    blocks = python_blocks(quickstart, ROOT)
    assert blocks, "docs/quickstart.md has no ```python block"
    failures = run_blocks(blocks, 300, tmp_path, python=installed["py"], env=installed["no_dev"])
    assert not failures, "\n\n".join(f"{where} failed:\n{tb}" for where, tb in failures)
