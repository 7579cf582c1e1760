"""The import rule of the packages (README, conventions.md): ``perception -> render``,
``planner -> envelope -> convex``, ``report -> planner, envelope``; only ``eatraj`` imports them
all; ``render``, ``envelope``, ``planner``, ``convex`` and ``report`` import no torch. Every
import statement of every module counts, also the ones inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("render", "perception", "envelope", "planner", "convex", "report", "eatraj")
ALLOWED = {
    "convex": set(),
    "render": set(),
    "perception": {"render"},
    "envelope": {"convex"},
    "planner": {"envelope", "convex"},
    "report": {"planner", "envelope", "convex"},
    "eatraj": set(PACKAGES) - {"eatraj"},
}
NO_TORCH = ("render", "envelope", "planner", "convex", "report")


def _imported(path: Path) -> set[str]:
    """Top-level names of every module that ``path`` imports (absolute imports)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_point_one_way(package: str) -> None:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        imported = _imported(path)
        uphill = (imported & set(PACKAGES)) - ALLOWED[package] - {package}
        if uphill:
            bad.append(f"{path.relative_to(ROOT)}: {sorted(uphill)}")
        if package in NO_TORCH and "torch" in imported:
            bad.append(f"{path.relative_to(ROOT)}: torch")
    assert not bad, bad
