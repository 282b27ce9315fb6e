"""House rules that a reader feels: no function in the packages longer than a screen (80 lines)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80


def long_functions(root: Path = ROOT, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """``path:line name (N lines)`` for every function or method longer than ``limit`` lines."""
    out = []
    for pkg in ("acrossvam_core", "acrossvam_viz"):
        for path in sorted((root / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    if n > limit:
                        out.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_long_function_finder(tmp_path: Path) -> None:
    (tmp_path / "acrossvam_core").mkdir()
    (tmp_path / "acrossvam_viz").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(5))
    (tmp_path / "acrossvam_core" / "m.py").write_text(f"def short():\n    pass\n\n\ndef long():\n{body}\n")
    assert long_functions(tmp_path, limit=5) == ["acrossvam_core/m.py:5 long (6 lines)"]


def test_no_function_over_80_lines() -> None:
    assert long_functions() == []
