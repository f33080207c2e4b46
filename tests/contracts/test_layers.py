"""The layering is a checked contract (docs/design.md): import-linter's contracts in pyproject.toml —
capture → calib → merge_cl, no import cycles, nothing but the entry point importing capture.commands."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("importlinter", reason="import-linter is in the test extras (pip install -e '.[test]')")

ROOT = Path(__file__).resolve().parents[2]
_RUN = ("from importlinter.cli import lint_imports; import sys; "
        "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True, no_logo=True))")


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-c", _RUN], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)


def test_the_packages_keep_their_contracts():
    p = _lint(ROOT)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-2000:]
    assert "3 kept, 0 broken" in p.stdout


@pytest.mark.parametrize("module, source, broken", [
    ("merge_cl/kernel.py", "import calib.solver\n", "capture -> calib -> merge_cl"),
    ("capture/a.py", "import capture.b\n", "no import cycles"),
    ("capture/daemon.py", "import capture.commands.merge\n", "only the hdrcap entry point"),
])
def test_the_contracts_catch_a_violation(tmp_path, module, source, broken):
    """The same contracts on a small tree with one violating import report that contract broken."""
    for pkg in ("capture", "capture/commands", "calib", "merge_cl"):
        (tmp_path / pkg).mkdir(parents=True, exist_ok=True)
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "capture/cli.py").write_text("import capture.commands.merge\n")
    (tmp_path / "capture/commands/merge.py").write_text("import calib.solver\n")
    (tmp_path / "capture/b.py").write_text("import capture.a\n" if module == "capture/a.py" else "")
    (tmp_path / "calib/solver.py").write_text("import merge_cl.kernel\n")
    (tmp_path / "merge_cl/kernel.py").write_text("")
    (tmp_path / module).write_text(source)
    config = (ROOT / "pyproject.toml").read_text()
    (tmp_path / "pyproject.toml").write_text(config[config.index("[tool.importlinter]"):])
    p = _lint(tmp_path)
    assert p.returncode == 1, p.stdout
    assert "2 kept, 1 broken" in p.stdout and f"{broken}" in p.stdout.split("Broken contracts")[1]

