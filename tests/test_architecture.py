"""The package layering of docs/ARCHITECTURE.md, checked on the source (every import, even lazy ones
inside functions) with no exception list: `wire` at the bottom, `model` on it (its flat layouts are
`wire.layout` declarations), the RT tier `rt_core` and the FPGA emulation `fpga_sim` on `model` (and
`wire` for the codes they share), `drivers` on both,
the daemon service `rtd` on `rt_core`, `hmi` on `wire` only, `itbot` on everything. A cycle or a
shortcut across tiers fails here, and so does a cycle module that pulls in the network stack."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("model", "wire", "rt_core", "fpga_sim", "drivers", "rtd", "hmi", "itbot")
ALLOWED = {
    "model": {"wire", "model"},
    "wire": {"wire"},
    "rt_core": {"model", "wire", "rt_core"},
    "fpga_sim": {"model", "wire", "fpga_sim"},
    "drivers": {"model", "wire", "rt_core", "fpga_sim", "drivers"},
    "rtd": {"model", "wire", "rt_core", "rtd"},
    "hmi": {"wire", "hmi"},
    "itbot": set(PACKAGES),
}
LEVEL = {"wire": 0, "model": 1, "rt_core": 2, "fpga_sim": 2, "drivers": 3, "rtd": 3, "hmi": 2, "itbot": 4}


def imports_of(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_follow_the_layering(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in imports_of(path):
            top = name.split(".")[0]
            if top in PACKAGES and top not in ALLOWED[package]:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_the_rules_are_acyclic():
    """Each package depends only on packages strictly below it (or itself)."""
    for pkg, deps in ALLOWED.items():
        for dep in deps - {pkg}:
            assert LEVEL[dep] < LEVEL[pkg], (pkg, dep)


@pytest.mark.parametrize("package", ["model", "wire", "rt_core"])
def test_the_lower_tiers_import_no_network_stack(package):
    """No module of the model, the wire contract's codes or the RT tier imports zmq (and only `wire`
    may import msgpack, which is its encoding): found on the source, lazy imports included."""
    forbidden = {"zmq"} | ({"msgpack"} if package != "wire" else set())
    bad = [f"{path.relative_to(ROOT)} imports {name}" for path in sorted((ROOT / package).rglob("*.py"))
           for name in imports_of(path) if name.split(".")[0] in forbidden]
    assert not bad, "\n".join(bad)


def loaded_by(modules: str, watched: tuple[str, ...]) -> list[str]:
    """Which of `watched` a fresh interpreter has loaded after importing `modules` (comma-separated)."""
    code = f"import sys\nimport {modules}\nprint(','.join(m for m in {watched!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return [m for m in out.stdout.strip().split(",") if m]


def test_the_compiled_cycle_loads_no_network_stack():
    """rt_core.cycle, with everything it pulls in, loads neither zmq nor msgpack."""
    assert loaded_by("rt_core.cycle", ("zmq", "msgpack")) == []


def test_the_hmi_loads_no_numerics_and_no_lower_tier():
    """The HMI runs on machines without numba: its modules load neither numba nor a tier below `wire`."""
    hmi = "hmi.client, hmi.telemetry, hmi.recording, hmi.schemas, hmi.teach, hmi.units, hmi.session"
    assert loaded_by(hmi, ("numba", "model", "rt_core", "rtd", "fpga_sim", "drivers")) == []


def _self_attributes_assigned(node: ast.AST) -> set[str]:
    """Names X of every `self.X = ...` (plain, annotated, augmented or tuple target) under node."""
    names = set()
    for n in ast.walk(node):
        targets = n.targets if isinstance(n, ast.Assign) else [n.target] if isinstance(
            n, (ast.AnnAssign, ast.AugAssign)) else []
        for t in targets:
            for e in ast.walk(t):
                if isinstance(e, ast.Attribute) and isinstance(e.value, ast.Name) and e.value.id == "self":
                    names.add(e.attr)
    return names


def test_the_daemon_state_has_one_owner():
    """RtDaemon is made of parts (rtd.lifecycle, commands, status, faults); only RtDaemon.__init__
    creates state: a part that assigned an attribute __init__ does not create would own state of
    its own, which the next reader could not find in one place."""
    tree = ast.parse((ROOT / "rtd" / "daemon.py").read_text())
    daemon = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "RtDaemon")
    parts = {b.id for b in daemon.bases}
    assert parts == {"DaemonLifecycle", "DaemonCommands", "DaemonStatus", "DaemonFaults"}
    init = next(n for n in daemon.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    owned = _self_attributes_assigned(init)
    assert {"buffers", "plant", "pacer", "_injection", "_handlers"} <= owned
    found = set()
    for module in ("lifecycle", "commands", "status", "faults"):
        for cls in ast.parse((ROOT / "rtd" / f"{module}.py").read_text()).body:
            if isinstance(cls, ast.ClassDef) and cls.name in parts:
                found.add(cls.name)
                assert not any(isinstance(n, ast.FunctionDef) and n.name == "__init__" for n in cls.body)
                stray = _self_attributes_assigned(cls) - owned
                assert not stray, f"rtd/{module}.py {cls.name} creates {sorted(stray)}"
    assert found == parts
