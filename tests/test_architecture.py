"""The layout's rule (README, "Layout"): each stage imports only the stages to its left and the
core; the core imports no stage; nothing below the command line imports it. Checked on the
source by walking every module's imports (function-level ones included)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Folder -> import name, in pipeline order: a stage may import the core and what lies left of it.
STAGES = {
    "acquisition": "elps.acquisition",
    "processing": "elps.processing",
    "metrics": "elps.metrics",
    "reports": "elps.reports",
    "monitor": "elps.monitor",
}
CORE = "core"
CLI = "cli"
# The core's one façade over a stage: ``elps.process_run`` imports processing when it is
# called, so that ``import elps`` stays light and the notebook API is one name.
CORE_FACADE = {("core/__init__.py", "elps.processing.pipeline")}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return {n for n in names if n == "elps" or n.startswith("elps.")}


def _stage_of(module: str) -> str | None:
    """The folder an ``elps.*`` module name lives in (None for names of the core)."""
    if module == "elps.cli" or module.startswith("elps.cli."):
        return CLI
    for folder, name in STAGES.items():
        if module == name or module.startswith(name + "."):
            return folder
    return None


def _violations(folder: str, allowed: set[str | None]) -> list[str]:
    found = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for module in sorted(_imports(path)):
            if any(rel == f and module.startswith(m) for f, m in CORE_FACADE):
                continue
            if _stage_of(module) not in allowed:
                found.append(f"{rel} imports {module}")
    return found


def test_the_core_imports_no_stage_and_not_the_command_line():
    assert _violations(CORE, {None}) == []


@pytest.mark.parametrize("index", range(len(STAGES)))
def test_each_stage_imports_only_the_core_and_the_stages_to_its_left(index):
    folders = list(STAGES)
    allowed: set[str | None] = {None, *folders[: index + 1]}
    assert _violations(folders[index], allowed) == []


def test_the_walk_sees_function_level_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from elps.reports import figures\n")
    assert _stage_of(next(iter(_imports(module) - {"elps.reports"}))) == "reports"


def test_no_folder_at_the_root_shadows_the_installed_package():
    assert not (ROOT / "elps").exists()


@pytest.mark.slow
def test_a_non_editable_install_imports_every_stage_from_the_repository_root(tmp_path):
    """``pip install .`` into a fresh venv, then every module of the package imported with the
    repository root as the working directory (where the README's commands run). The new venv
    borrows this one's dependencies through a .pth file, so nothing is downloaded."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    here = [p for p in sys.path if p.endswith("site-packages")]
    (Path(site) / "borrowed_dependencies.pth").write_text("\n".join(here) + "\n")
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-deps", str(ROOT)],
        check=True,
        cwd=tmp_path,
    )
    script = (
        "import importlib, pkgutil, elps\n"
        f"assert elps.__file__.startswith({site!r}), elps.__file__\n"
        "names = [m.name for m in pkgutil.walk_packages(elps.__path__, 'elps.')"
        " if not m.name.endswith('__main__')]\n"
        "for n in names: importlib.import_module(n)\n"
        "print(len(names))\n"
    )
    done = subprocess.run(
        [str(python), "-c", script], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.strip()) >= 60
