"""The package layout keeps its promises: every bpy-free module imports without bpy, only
pipeline/blender/ touches bpy, and no two modules import each other (function-level imports count).
"""
import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipeline"


def _modules() -> dict[str, tuple[Path, bool]]:
    out = {}
    for path in sorted(PIPELINE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        out[".".join(parts)] = (path, is_pkg)
    return out


def _import_graph() -> dict[str, set[str]]:
    """module -> the pipeline modules it imports anywhere in its body (relative or absolute)."""
    mods = _modules()
    graph = {name: set() for name in mods}
    for name, (path, is_pkg) in mods.items():
        package = name.split(".") if is_pkg else name.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[:len(package) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                elif node.module and node.module.split(".")[0] == "pipeline":
                    target = node.module
                else:
                    continue
                if target in mods and target != name:
                    graph[name].add(target)
                for alias in node.names:
                    if f"{target}.{alias.name}" in mods:
                        graph[name].add(f"{target}.{alias.name}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in mods:
                        graph[name].add(alias.name)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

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
                found.append(sorted(comp))

    sys.setrecursionlimit(max(2000, sys.getrecursionlimit()))
    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles_even_through_function_level_imports():
    graph = _import_graph()
    assert "pipeline.stages.render" in graph["pipeline.stages"]  # the graph sees the package's imports
    assert "pipeline.views.fisher" in graph["pipeline.views.sampling"]  # and function-level ones
    assert _cycles(graph) == []


def test_only_the_blender_adapters_import_bpy():
    offenders = []
    for name, (path, _) in _modules().items():
        if name.startswith("pipeline.blender"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else []
            if any(n == "bpy" or n.startswith("bpy.") for n in names):
                offenders.append(name)
    assert offenders == []


def test_every_bpy_free_module_imports_with_bpy_blocked():
    names = [n for n in _modules() if not n.startswith("pipeline.blender.") and n not in ("pipeline.__main__",)]
    names.append("pipeline.blender")  # the package itself (have_bpy) is bpy-free
    code = (
        "import importlib, sys\n"
        "sys.modules['bpy'] = None  # any 'import bpy' now raises ImportError\n"
        f"names = {names!r}\n"
        "for n in names:\n"
        "    importlib.import_module(n)\n"
        "from pipeline.blender import have_bpy\n"
        "assert not have_bpy()\n"
        "assert sys.modules['bpy'] is None\n"
        "print('imported', len(names))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"imported {len(names)}"
    assert len(names) > 40


def test_each_stage_has_its_own_module_in_pipeline_order():
    from pipeline.stages import STAGE_NAMES, STAGES

    assert STAGE_NAMES == ["capture", "gaussians", "sample", "render", "train", "evaluate", "report"]
    for stage in STAGES:
        assert (PIPELINE / "stages" / f"{stage.name}.py").is_file()
        assert stage.run.__module__ == f"pipeline.stages.{stage.name}"
