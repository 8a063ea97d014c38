"""The package's layering: which package may import which (DESIGN.md's "Rules of the house")."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "siren_ns"

FORBIDDEN = {
    "io": ("siren_ns.method", "siren_ns.registration", "siren_ns.finetune", "siren_ns.cli", "nerfstudio"),
    "geometry": ("siren_ns.io", "siren_ns.method", "siren_ns.registration", "siren_ns.render", "nerfstudio"),
    "render": ("siren_ns.io", "siren_ns.method", "siren_ns.registration", "siren_ns.finetune", "nerfstudio"),
    "registration": ("siren_ns.method", "siren_ns.finetune", "siren_ns.cli", "nerfstudio"),
}
"""package -> what its modules must not import: io reads and writes files (the method package owns its run
format), geometry and rendering depend on nothing above them, registration works on GaussianMaps alone."""


def imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_what_its_layer_may(package):
    bad = []
    for path in sorted((PACKAGE / package).glob("*.py")):
        for name in imported_modules(path):
            if any(name == f or name.startswith(f + ".") for f in FORBIDDEN[package]):
                bad.append(f"{path.name} imports {name}")
    assert not bad, f"siren_ns/{package}: " + "; ".join(bad)


def test_imported_modules_sees_function_level_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from siren_ns.method.config import x\n    import nerfstudio.models\n")
    assert imported_modules(f) == {"siren_ns.method.config", "nerfstudio.models"}
