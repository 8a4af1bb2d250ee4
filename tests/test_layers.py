"""The layers: ``protocol`` imports no package of ours, a role package (actors, expert_service, learner)
only itself and ``protocol``, and ``deploy`` sits on top of them all."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ROLES = ("actors", "expert_service", "learner")
OURS = ("protocol", *ROLES, "deploy")
MAY_IMPORT = {"protocol": {"protocol"}, **{role: {role, "protocol"} for role in ROLES}}


def our_imports(path: Path) -> set[str]:
    """The packages of ours that ``path`` imports, at any depth of the module (lazy imports included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
        found |= {name.split(".")[0] for name in names} & set(OURS)
    return found


@pytest.mark.parametrize("package", sorted(MAY_IMPORT))
def test_a_package_imports_only_the_layers_below_it(package):
    wrong = {str(path.relative_to(ROOT)): sorted(bad) for path in sorted((ROOT / package).rglob("*.py"))
             if (bad := our_imports(path) - MAY_IMPORT[package])}
    assert not wrong, f"{package} imports what it may not: {wrong}"


def test_the_scan_sees_a_lazy_import_of_another_role(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from learner.core import LearnerCore\n    import expert_service.backends\n")
    assert our_imports(probe) == {"learner", "expert_service"}
