"""The package's module graph: no import cycles (any import statement, at any depth, counts)."""

import ast
from pathlib import Path

import adadex_drake

PACKAGE = Path(adadex_drake.__file__).parent


def _module_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (top-level or inside functions)."""
    files = {".".join(f.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): f
             for f in PACKAGE.rglob("*.py")}

    def owner(name: str) -> str | None:  # the package module a dotted name lives in
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for mod, path in files.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for n in names:
                target = owner(n)
                # a module importing its own package (or a parent package's __init__) is not an edge
                if target and target != mod and not mod.startswith(target + "."):
                    deps.add(target)
        graph[mod] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_has_no_import_cycles():
    graph = _module_graph()
    assert "adadex_drake.eval.protocol" in graph and "adadex_drake.atomic_io" in graph["adadex_drake.eval.protocol"]
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_system_documents_its_ports_in_drakes_block_form():
    """Each LeafSystem / Diagram class of the package has a `.. pydrake_system::` block naming itself."""
    import importlib
    import inspect
    import pkgutil

    from pydrake.systems.framework import Diagram, LeafSystem

    missing, count = [], 0
    for info in pkgutil.walk_packages(adadex_drake.__path__, "adadex_drake."):
        module = importlib.import_module(info.name)
        for name, cls in vars(module).items():
            if not (inspect.isclass(cls) and cls.__module__ == info.name and issubclass(cls, (LeafSystem, Diagram))):
                continue
            if name == "StationBase":  # the stations' common base, documented by the port contract
                continue
            count += 1
            if f".. pydrake_system::\n\n    name: {name}\n" not in (inspect.getdoc(cls) or ""):
                missing.append(name)
    assert count > 30 and missing == []


def test_the_config_package_imports_nothing_heavy_and_for_trial_leaves_the_scenario_alone():
    import subprocess
    import sys

    code = ("import sys, adadex_drake.config.scenario; "
            "print(sorted(m for m in sys.modules if m.startswith('adadex_drake.') and not m.startswith("
            "'adadex_drake.config')), 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[] False"  # no planner, system, solver wrapper or network behind a config

    from adadex_drake.config.scenario import load_scenario
    base = load_scenario(data="contact: point\nseed: 4\n")
    trial = base.for_trial("mug_01", 2**31 + 7, scale=1.5)
    assert (trial.object, trial.object_scale, trial.seed, trial.point_cloud.seed) == ("mug_01", 1.5, 2**31 + 7, 7)
    assert (base.object, base.object_scale, base.seed, base.point_cloud.seed) == ("box_00", 1.0, 4, 0)
    assert trial.sequencer is not base.sequencer and trial.plant.contact_model == "hydroelastic_with_fallback"
