"""The layers point one way: an AST walk of every import in mapcal/ and envs/ (module level and inside
functions) finds no import cycle and no arrow from a lower layer into a higher one.

Layers, lowest first: the ground floor (config, errors, fileio, probe, medium, kinematics, motion), the calibration
math, the acoustics; then the outputs and the protocol; the study and the command line on top. envs/ (the
simulation) may use the ground floor, the math and the acoustics, never the protocol, the outputs, the study or
the command line. The one place that builds a rig, mapcal.cli.rig, is the composition root: only the command
line and the study import envs/.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
GROUND = ("mapcal", "mapcal.config", "mapcal.errors", "mapcal.fileio", "mapcal.probe", "mapcal.medium",
          "mapcal.kinematics", "mapcal.motion")
CORE = ("mapcal.calibration", "mapcal.acoustics")
ABOVE_CORE = ("envs", "mapcal.protocol", "mapcal.outputs", "mapcal.study", "mapcal.cli")


def modules(root: Path = ROOT) -> dict[str, Path]:
    """{dotted module name: file} of every module in mapcal/ and envs/ (a package is its __init__.py)."""
    out = {}
    for path in sorted([*root.glob("mapcal/**/*.py"), *root.glob("envs/**/*.py")]):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """{module: the project modules it imports}, from every Import / ImportFrom node anywhere in its file.
    ``from pkg import name`` counts as an import of ``pkg.name`` when that is a module, else of ``pkg``."""
    mods = modules(root)

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets.update(resolve(a.name) for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join([*up, base] if base else up)
                for a in node.names:
                    full = f"{base}.{a.name}"
                    targets.add(full if full in mods else resolve(base))
        graph[name] = {t for t in targets if t and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles: strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, found, counter = {}, {}, set(), [], [], [0]
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def _in(module: str, layers) -> bool:
    """Whether ``module`` is one of ``layers`` or inside one (the top package ``mapcal`` is only itself)."""
    return any(module == layer or (layer != "mapcal" and module.startswith(layer + ".")) for layer in layers)


def arrows(graph, sources, targets) -> list[str]:
    """Every ``a -> b`` with ``a`` in ``sources`` and ``b`` in ``targets`` (layer prefixes)."""
    return sorted(f"{a} -> {b}" for a, bs in graph.items() if _in(a, sources) for b in bs if _in(b, targets))


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_the_walk_sees_imports_inside_functions(graph):
    """The walk is not blind to lazy imports: mapcal.cli.rig imports envs only inside make_rig."""
    src = (ROOT / "mapcal/cli/rig.py").read_text()
    assert "from envs.arm import SimulatedArm" in src and "\nfrom envs" not in src
    assert "envs.arm" in graph["mapcal.cli.rig"]
    assert len(graph) > 60


def test_no_import_cycles(graph):
    assert cycles(graph) == []


def test_cycle_finder_finds_a_cycle():
    """The cycle finder itself: a three-module loop and a self-contained pair are both found."""
    found = cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"e"}, "e": {"d"}, "f": {"a"}})
    assert found == [["a", "b", "c"], ["d", "e"]] or sorted(found) == [["a", "b", "c"], ["d", "e"]]


def test_ground_floor_and_core_point_down(graph):
    """The ground floor imports only itself; the math and the acoustics never import the simulation, the
    protocol, the outputs, the study or the command line (the math not even the acoustics)."""
    assert arrows(graph, GROUND, (*CORE, *ABOVE_CORE)) == []
    assert arrows(graph, CORE, ABOVE_CORE) == []
    assert arrows(graph, ("mapcal.calibration",), ("mapcal.acoustics",)) == []


def test_simulation_uses_only_the_domain(graph):
    """envs/ may use the ground floor, the math and the acoustics, never the protocol, outputs, study or CLI."""
    assert arrows(graph, ("envs",), ("mapcal.protocol", "mapcal.outputs", "mapcal.study", "mapcal.cli")) == []


def test_one_composition_root(graph):
    """Only the command line (its composition root mapcal.cli.rig, and the commands that build a simulated
    table or controller) and the study reach into envs/; the protocol and the outputs are handed a rig."""
    assert arrows(graph, ("mapcal.protocol", "mapcal.outputs"), ("envs", "mapcal.cli", "mapcal.study")) == []
    users = {a for a, bs in graph.items() if a.startswith("mapcal") and any(_in(b, ("envs",)) for b in bs)}
    assert users and all(_in(u, ("mapcal.cli", "mapcal.study")) for u in users), users
    assert "mapcal.cli.rig" in users
