"""The import graph of the source follows the layers, in one direction, with no cycle.

The layers, lowest first (a module may import its own layer and the layers below it)::

    0  encoders.mtl, encoders.regions      MTL syntax tree, parser, monitor; polygon regions
    1  vehicles                            models, discrete dynamics, nonlinear plants
    2  encoders.milp                       the MILP in sparse array form; integer reduction
    3  encoders.encoding                   planning problem -> MILP (apply) and back (invert)
    4  encoders.solvers                    SCIP / HiGHS / CP-SAT behind one interface
    5  encoders.heuristics                 first plans and plan improvement
    6  encoders.bounds                     the task-structure lower bound and proofs with it
    7  mission_server.planning             scenario files -> verified plans; receding horizon
    8  mission_server.missions             mission items and files -> scenarios
    9  mission_server.mavlink              links, mission protocol, relay server, state store
   10  mission_server.flight               the mission manager and its parts
   11  mission_server.simulation           closed loop without MAVLink; the benchmark
   12  sitl_stubs                          the stub vehicle and other MAVLink peers
   13  mission_server.commands             the command line: imports anything, imported by nothing

Every ``import`` and ``from ... import`` counts, at module level or inside a function. Within a
layer, the module graph must have no cycle (a cycle is the one kind of coupling a reader cannot
follow in one direction). Only project modules are looked at; the tests may import anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS: list[tuple[str, ...]] = [
    ("encoders.mtl", "encoders.regions"),
    ("vehicles",),
    ("encoders.milp",),
    ("encoders.encoding",),
    ("encoders.solvers",),
    ("encoders.heuristics",),
    ("encoders.bounds",),
    ("mission_server.planning",),
    ("mission_server.missions",),
    ("mission_server.mavlink",),
    ("mission_server.flight",),
    ("mission_server.simulation",),
    ("sitl_stubs",),
    ("mission_server.commands",),
]
PACKAGES = ("encoders", "vehicles", "mission_server", "sitl_stubs")
SPANNING_ROOTS = ("encoders", "mission_server")  # roots over several layers: no layer of their own
# package roots whose __init__ / __main__ sit outside every layer: the package docstrings, and
# ``python -m mission_server`` / ``python -m sitl_stubs`` (entry points, like commands)
ENTRY_POINTS = {"mission_server.__main__": len(LAYERS) - 1, "sitl_stubs.__main__": LAYERS.index(("sitl_stubs",))}


def source_modules() -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the project's packages."""
    mods: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


def imported_modules(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The project modules that module ``name`` imports anywhere in its text."""
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            targets = [module] + [f"{module}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in mods:  # a name inside a module -> that module
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def layer_of(name: str) -> int | None:
    """Index of the layer that holds module ``name``; None for package roots outside the layers."""
    if name in ENTRY_POINTS:
        return ENTRY_POINTS[name]
    for i, prefixes in enumerate(LAYERS):
        if any(name == p or name.startswith(p + ".") for p in prefixes):
            return i
    return None


def import_graph() -> dict[str, set[str]]:
    mods = source_modules()
    return {name: imported_modules(name, path, mods) for name, path in mods.items()}


def test_every_module_is_in_a_layer():
    graph = import_graph()
    outside = sorted(m for m in graph if layer_of(m) is None and m not in PACKAGES)
    assert not outside, f"modules outside every layer (add them to LAYERS or move them): {outside}"


def test_no_import_goes_up_a_layer():
    graph = import_graph()
    upward = []
    for module, targets in graph.items():
        here = layer_of(module)
        for target in targets:
            there = layer_of(target)
            if here is not None and there is not None and there > here:
                upward.append(f"{module} (layer {here}) imports {target} (layer {there})")
            if target in SPANNING_ROOTS and target != module.split(".")[0]:
                upward.append(f"{module} imports the package root {target} (import the module that defines it)")
    assert not upward, "upward imports:\n" + "\n".join(sorted(upward))


def test_package_roots_import_only_downward():
    """A package's __init__ may gather its own modules, never a higher layer's."""
    graph = import_graph()
    bad = []
    for pkg in PACKAGES:
        own = {m for m in graph if m.startswith(pkg + ".")}
        for target in graph.get(pkg, ()):
            if target not in own:
                bad.append(f"{pkg}/__init__.py imports {target}")
    assert not bad, "\n".join(bad)


def test_nothing_imports_the_commands():
    graph = import_graph()
    users = sorted(f"{m} -> {t}" for m, ts in graph.items() for t in ts
                   if t.startswith("mission_server.commands") and not m.startswith("mission_server.commands")
                   and m != "mission_server.__main__")
    assert not users, f"the command line is imported from below: {users}"


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph as a list of modules (first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_no_import_cycle():
    graph = import_graph()
    # a package root importing its own modules is how packages gather their names, not a cycle
    edges = {m: {t for t in ts if not (m in PACKAGES or t in PACKAGES)} for m, ts in graph.items()}
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checker_sees_an_upward_import_and_a_cycle():
    """The checks above can fail: a planted upward import and a planted cycle are found."""
    assert layer_of("encoders.encoding.encoder") < layer_of("encoders.bounds.search")
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    mods = source_modules()
    assert "mission_server.commands.cli" in mods and "encoders.mtl.syntax" in mods
    graph = import_graph()
    assert "encoders.mtl.syntax" in graph["encoders.mtl.parser"]  # relative imports resolved
