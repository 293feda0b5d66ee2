"""The package layout keeps its promises: every bpy-free module imports without bpy, only
pipeline/blender/ touches bpy, the packages import in one order (each only those of a lower rank, or
its own modules), and no two modules import each other (function-level imports count).

The order, bottom to top (:data:`RANKS`): core < io < workspace (the workspace and the job protocol)
< gaussians < views < scr < stages < blender < runner < the headless entry (run.py, __main__.py);
the add-on (addon/, outside pipeline/) may import any of them. The Blender adapters rank below the
runner's entry points, not above: the command line, the job process (runner/job_worker.py) and the
Ray task (runner/engine_ray.execute) are where a process starts, and they hand the stages the Blender
adapters (the demo room's render, the workspace's .blend: pipeline.blender.adapters.install, filling
pipeline.stages.adapters), so they import pipeline.blender; no pipeline.blender module needs
pipeline.runner. Putting runner below blender would need either a string import to reach the
adapters (a hidden edge) or Ray tasks and jobs that cannot render the demo room.
"""
import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipeline"

# Each package's rank, bottom to top: a module imports only modules of its own package or of a
# package of lower rank. A new package takes a rank here.
RANKS = {
    "pipeline": 0,  # the package itself: __version__, SOFTWARE_NAME
    "pipeline.core": 1,
    "pipeline.io": 2,
    "pipeline.workspace": 3,
    "pipeline.gaussians": 4,
    "pipeline.views": 5,
    "pipeline.scr": 6,
    "pipeline.stages": 7,
    "pipeline.blender": 8,
    "pipeline.runner": 9,
    "pipeline.run": 10,
    "pipeline.__main__": 10,
}
# Modules that import by a computed name, and what: anything else must import by statement.
DYNAMIC_IMPORTS = {
    "pipeline.blender.novel_views": "optional modules of its own package",
    "pipeline.runner.job_worker": "the JOB_KINDS modules (edges of the graph below) and itself, run as a script",
}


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
    # The job process's entry imports each registered job kind's module by its name.
    from pipeline.workspace.job import JOB_KINDS

    graph["pipeline.runner.job_worker"].update(target.partition(":")[0] for target in JOB_KINDS.values())
    return graph


def _package(module: str) -> str:
    """The ranked package ``module`` belongs to (the longest :data:`RANKS` key that holds it)."""
    owners = [p for p in RANKS if module == p or module.startswith(p + ".")]
    return max(owners, key=len)


def _upward_imports(graph: dict[str, set[str]], ranks: dict[str, int]) -> list[str]:
    """Every import of a package of higher rank than the importing module's, in words."""
    def package(m):
        return max((p for p in ranks if m == p or m.startswith(p + ".")), key=len)

    out = []
    for source in sorted(graph):
        for target in sorted(graph[source]):
            a, b = package(source), package(target)
            if ranks[b] > ranks[a]:
                out.append(f"{source} imports {target} ({b}, rank {ranks[b]}, above {a}, rank {ranks[a]})")
    return out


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


def test_the_order_finder_finds_an_upward_import():
    ranks = {"p": 0, "p.low": 1, "p.high": 2}
    graph = {"p.low.a": {"p.high.b", "p.low.c"}, "p.high.b": {"p.low.a", "p"}, "p.low.c": set(), "p": set()}
    assert _upward_imports(graph, ranks) == ["p.low.a imports p.high.b (p.high, rank 2, above p.low, rank 1)"]


def test_every_module_has_a_ranked_package():
    unranked = [m for m in _modules() if not any(m == p or m.startswith(p + ".") for p in RANKS)]
    assert unranked == []
    assert {p for p in RANKS if p.count(".") == 1} >= {
        f"pipeline.{d.name}" for d in PIPELINE.iterdir() if (d / "__init__.py").is_file()}


def test_packages_import_only_packages_below_them():
    graph = _import_graph()
    assert "pipeline.stages" in graph["pipeline.runner.job_worker"]  # the graph sees the job kinds
    for entry in ("pipeline.runner.cli", "pipeline.runner.job_worker", "pipeline.runner.engine_ray"):
        assert "pipeline.blender.adapters" in graph[entry], entry  # each hands the stages the Blender adapters
    assert _upward_imports(graph, RANKS) == []


def test_pipeline_modules_are_imported_by_name_only_where_declared():
    """No hidden edges: importlib.import_module / __import__ of a computed name (or of a pipeline
    module by a string) only in the modules of :data:`DYNAMIC_IMPORTS`."""
    found = set()
    for name, (path, _) in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Call) or not node.args:
                continue
            f = node.func
            called = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if called not in ("import_module", "__import__"):
                continue
            arg = node.args[0]
            named = isinstance(arg, ast.Constant) and isinstance(arg.value, str)
            if named and not arg.value.startswith(("pipeline", ".")):
                continue  # a third-party module by its name (mathutils)
            found.add(name)
    assert found == set(DYNAMIC_IMPORTS)


def test_one_atomic_json_writer_imported_from_one_place():
    """``write_json_atomic`` is defined in pipeline/core/atomic.py and imported from there only (the
    job files' format is ``pipeline.workspace.job.write_job_json``, a caller of it)."""
    defined, imported = [], []
    for name, (path, is_pkg) in _modules().items():
        package = name.split(".") if is_pkg else name.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and node.name == "write_json_atomic":
                defined.append(name)
            elif isinstance(node, ast.ImportFrom) and any(a.name == "write_json_atomic" for a in node.names):
                base = package[:len(package) - node.level + 1] if node.level else []
                imported.append(".".join(base + ([node.module] if node.module else [])))
    assert defined == ["pipeline.core.atomic"]
    assert set(imported) == {"pipeline.core.atomic"} and len(imported) > 5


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
