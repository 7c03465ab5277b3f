"""The code layout: plain-PyTorch modules import no Lightning, and no module imports one that imports it back."""

from __future__ import annotations

import ast

import pytest
from conftest import ROOT, load_script

PLAIN_TORCH = [
    "network.py",
    "fast.py",
    "states.py",
    "ers/__init__.py",
    "ers/config.py",
    "ers/engine.py",
    "ers/repertoire.py",
    "codec.py",
    "config.py",
    "recognition.py",
    "aids.py",
    "scoring.py",
    "dynamics.py",
    "evaluation.py",
    "online_ers.py",
    "tf_checkpoint.py",
    "tf_import.py",
]

#: docs/architecture.md's floors: a module imports only modules of lower floors (and its own package's parts).
FLOORS = {
    "pvmdnn.states": 0,
    "pvmdnn.config": 0,
    "pvmdnn.codec": 0,
    "pvmdnn.atomic": 0,
    "pvmdnn.memory": 0,
    "pvmdnn.plotting": 0,
    "pvmdnn.tf_checkpoint": 0,
    "pvmdnn.dynamics": 1,
    "pvmdnn.fast": 1,
    "pvmdnn.tf_import": 1,
    "pvmdnn.network": 2,
    "pvmdnn.ers": 3,
    "pvmdnn.ers.config": 3,
    "pvmdnn.ers.engine": 3,
    "pvmdnn.ers.repertoire": 3,
    "pvmdnn.online_ers": 4,
    "pvmdnn.recognition": 3,
    "pvmdnn.aids": 3,
    "pvmdnn.evaluation": 4,
    "pvmdnn.imitation": 4,
    "pvmdnn.scoring": 5,
    "pvmdnn.checkpointing": 5,
    "pvmdnn.lightning_module": 6,
    "pvmdnn.cli": 7,
    "pvmdnn.pretrained": 7,
}


def imported_modules(path) -> set[str]:
    """Every module a file imports, at the top or inside a function."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("name", PLAIN_TORCH)
def test_the_network_and_ers_import_no_lightning(name):
    path = ROOT / "pvmdnn" / name
    assert not {m for m in imported_modules(path) if m.split(".")[0] in ("lightning", "pytorch_lightning")}


def project_graph() -> dict[str, set[str]]:
    files = {
        p: "pvmdnn." + ".".join(p.relative_to(ROOT / "pvmdnn").with_suffix("").parts)
        for p in (ROOT / "pvmdnn").rglob("*.py")
    }
    modules = {m.removesuffix(".__init__") for m in files.values()}
    graph = {}
    for path, module in files.items():
        module = module.removesuffix(".__init__")
        graph[module] = {m for m in imported_modules(path) if m in modules and m != module}
    return graph


def test_no_import_cycles_among_the_package_modules():
    graph = project_graph()
    assert "pvmdnn.fast" in graph and "pvmdnn.network" in graph
    # a package's __init__ re-exports its modules; cycles through it are Python's, not the design's
    graph = {m: {d for d in deps if d != "pvmdnn"} for m, deps in graph.items() if m != "pvmdnn"}
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in graph.get(node, ()):
            if state.get(dep) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path, node, dep]))
            if dep not in state:
                visit(dep, [*path, node])
        state[node] = 2

    for module in graph:
        if module not in state:
            visit(module, [])


def test_the_ers_repertoire_does_not_import_the_engine():
    """pvmdnn.ers: the engine may import the repertoire, never the reverse; both take the config."""
    graph = project_graph()
    assert "pvmdnn.ers.engine" not in graph["pvmdnn.ers.repertoire"]
    assert "pvmdnn.ers" not in graph["pvmdnn.ers.repertoire"]  # nor through the package's re-exports
    assert "pvmdnn.ers.engine" not in graph["pvmdnn.ers.config"]
    assert "pvmdnn.ers.repertoire" not in graph["pvmdnn.ers.config"]
    assert "pvmdnn.ers.config" in graph["pvmdnn.ers.engine"] and "pvmdnn.ers.config" in graph["pvmdnn.ers.repertoire"]


@pytest.mark.parametrize("script", sorted(p.stem for p in (ROOT / "scripts").glob("*.py")))
def test_every_script_imports(script):
    """Each script's imports resolve against the package (a moved or renamed function breaks a script here)."""
    module = load_script(script)
    assert callable(getattr(module, "main", None)), f"scripts/{script}.py has no main()"


def test_each_module_imports_only_lower_floors():
    graph = project_graph()
    unplaced = sorted(m for m in graph if m not in FLOORS and not m.startswith("pvmdnn.commands") and m != "pvmdnn")
    assert not unplaced, f"add these to FLOORS and docs/architecture.md: {unplaced}"
    for module, deps in graph.items():
        if module not in FLOORS:
            continue
        for dep in deps - {"pvmdnn"}:
            same_package = module.startswith("pvmdnn.ers") and dep.startswith("pvmdnn.ers")
            assert dep in FLOORS and (FLOORS[dep] < FLOORS[module] or same_package), (module, dep)
