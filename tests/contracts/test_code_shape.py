"""The code's shape is a checked contract, like the import contract (tests/test_layers.py): no Python
file over 600 lines in the packages, tests/ and bench/, no function over 80 lines in the packages (kernels'
``.cl`` sources aside).

A function's length is ``end_lineno - lineno + 1`` of its ``ast`` node (signature and docstring included, its
decorators not); a file's is its number of lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80
#: Folders whose functions are measured; their files are too.
PACKAGES = ("capture", "calib", "merge_cl")
#: Folders whose files are measured, besides the packages.
FILE_ONLY = ("tests", "bench")


def _python_files(root: Path, folders: tuple[str, ...]) -> list[Path]:
    return sorted(p for folder in folders for p in (root / folder).rglob("*.py") if "__pycache__" not in p.parts)


def long_files(root: Path, limit: int = MAX_FILE_LINES) -> list[str]:
    """``"path: N lines"`` for each Python file under the packages, tests/ and bench/ over ``limit`` lines."""
    found = []
    for path in _python_files(root, PACKAGES + FILE_ONLY):
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > limit:
            found.append(f"{path.relative_to(root).as_posix()}: {n} lines")
    return found


def long_functions(root: Path, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """``"path:line name: N lines"`` for each function or method in the packages over ``limit`` lines."""
    found = []
    for path in _python_files(root, PACKAGES):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        functions = (n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))
        for node in sorted(functions, key=lambda n: n.lineno):
            n = node.end_lineno - node.lineno + 1
            if n > limit:
                found.append(f"{path.relative_to(root).as_posix()}:{node.lineno} {node.name}: {n} lines")
    return found


def test_no_file_over_600_lines():
    over = long_files(ROOT)
    assert not over, "split these files (one concern per module):\n" + "\n".join(over)


def test_no_function_over_80_lines():
    over = long_functions(ROOT)
    assert not over, "split these functions:\n" + "\n".join(over)


@pytest.fixture()
def tree(tmp_path: Path) -> Path:
    """A small tree with one long file in tests/, one in bench/ (a .cl kernel beside it) and long functions
    of every kind in a package: exactly these must be reported."""
    for folder in PACKAGES + FILE_ONLY:
        (tmp_path / folder).mkdir()
    (tmp_path / "tests/test_big.py").write_text("x = 1\n" * (MAX_FILE_LINES + 1))
    (tmp_path / "tests/test_edge.py").write_text("x = 1\n" * MAX_FILE_LINES)
    (tmp_path / "bench/sub").mkdir()
    (tmp_path / "bench/sub/big.py").write_text("# a line\n" * (MAX_FILE_LINES + 7))
    (tmp_path / "merge_cl/kernel.cl").write_text("// a line\n" * 2000)
    body, nested = "    x = 1\n", "        x = 1\n"
    (tmp_path / "calib/solver.py").write_text(
        "def fits():\n" + body * (MAX_FUNCTION_LINES - 1)
        + "\n\ndef too_long():\n" + body * MAX_FUNCTION_LINES
        + "\n\nclass Solver:\n    async def method(self):\n" + nested * (MAX_FUNCTION_LINES + 2)
        + "\n\ndef outer():\n    def inner():\n" + nested * MAX_FUNCTION_LINES
    )
    (tmp_path / "tests/test_long_function.py").write_text("def test_x():\n" + body * 200)
    return tmp_path


def test_the_checks_name_each_long_file_and_function(tree: Path):
    assert long_files(tree) == ["bench/sub/big.py: 607 lines", "tests/test_big.py: 601 lines"]
    assert long_functions(tree) == [
        "calib/solver.py:83 too_long: 81 lines",
        "calib/solver.py:167 method: 83 lines",
        "calib/solver.py:252 outer: 82 lines",
        "calib/solver.py:253 inner: 81 lines",
    ]
