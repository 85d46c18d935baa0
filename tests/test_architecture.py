"""The package layering of docs/ARCHITECTURE.md, checked on the source (every import, even lazy ones
inside functions): rt_core at the bottom, fpga_sim on rt_core, drivers on both, hmi on the wire
protocol only (plus the compile-free rt_core.taskspec and rt_core.worker), itbot on everything. A
cycle or a shortcut across tiers fails here."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("rt_core", "fpga_sim", "drivers", "hmi", "itbot")
ALLOWED = {
    "rt_core": {"rt_core"},
    "fpga_sim": {"rt_core", "fpga_sim"},
    "drivers": {"rt_core", "fpga_sim", "drivers"},
    "hmi": {"hmi", "rt_core.protocol", "rt_core.taskspec", "rt_core.worker"},
    "itbot": set(PACKAGES),
}


def imports_of(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return {n for n in names if n.split(".")[0] in PACKAGES}


def allowed(package: str, name: str) -> bool:
    return any(name == rule or name.startswith(rule + ".") for rule in ALLOWED[package])


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_follow_the_layering(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in imports_of(path):
            if not allowed(package, name):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_the_rules_are_acyclic():
    """rt_core < fpga_sim < drivers < itbot; hmi beside them on the protocol only."""
    order = {"rt_core": 0, "fpga_sim": 1, "drivers": 2, "itbot": 3}
    for pkg, deps in ALLOWED.items():
        for dep in deps:
            top = dep.split(".")[0]
            if pkg in order and top in order:
                assert order[top] <= order[pkg], (pkg, dep)
