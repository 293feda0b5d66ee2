"""Command line of the headless pipeline (``pipeline/run.py``).

    blender -b -P pipeline/run.py -- <command> [options]
    python pipeline/run.py <command> [options]          (bpy module)
    python -m pipeline.run <command> [options]

Commands: ``demo``, ``all``, one per stage (``capture``, ``gaussians``, ``sample``, ``render``,
``train``, ``evaluate``, ``report``), ``status``, ``batch`` (many scenes), ``ablation`` (SCR modes x
seeds), ``bench`` (stage times, peak memory and accuracy as JSON), ``inspect`` (EXR files).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ..core.config import build_config, deep_merge, load_config_file
from ..core.errors import PoIError
from .presets import DEMO, SMALL_DEMO  # noqa: F401 (re-exported)


def script_args(argv: list[str] | None = None) -> list[str]:
    """The script's own arguments: after ``--`` under Blender, else everything after argv[0]."""
    argv = list(sys.argv if argv is None else argv)
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def _common(p: argparse.ArgumentParser, workspace_required: bool = True) -> None:
    p.add_argument("--workspace", "-w", required=workspace_required, help="the scene's workspace folder")
    p.add_argument("--config", "-c", help="TOML or JSON file with any of the options")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one option (repeatable), e.g. --set scr.mode=poa")
    p.add_argument("--force", action="store_true", help="rerun stages even when they are up to date")
    p.add_argument("--small", action="store_true", help="reduced sizes (quick check, CI)")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return value


def _engine_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: here, one run after another (default); ray: each run a task on a Ray cluster")
    p.add_argument("--address", default=None,
                   help="--engine ray: the cluster (host:port of `ray start --head`; default auto: $RAY_ADDRESS or "
                        "the cluster started on this machine)")


def build_parser() -> argparse.ArgumentParser:
    from ..stages import STAGE_NAMES

    ap = argparse.ArgumentParser(prog="run.py", description="PoI pipeline: pixels of interest for SCR")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="render the embedded demo room and run the whole pipeline on it")
    _common(p, workspace_required=False)
    p = sub.add_parser("all", help="run every stage (finished ones are skipped)")
    _common(p)
    for name in STAGE_NAMES:
        p = sub.add_parser(name, help=f"run the '{name}' stage only")
        _common(p)
    p = sub.add_parser("status", help="show what ran in a workspace and which stages are current")
    p.add_argument("--workspace", "-w", required=True)
    p.add_argument("--config", "-c", help="judge currency against these options (default: the workspace's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p = sub.add_parser("batch", help="run many scenes and collect their results into one table")
    p.add_argument("scenes", help="TOML/JSON file: [[scene]] entries with name, config and/or set = [...]")
    p.add_argument("--out", required=True, help="folder for the workspaces and the table")
    p.add_argument("--force", action="store_true")
    _engine_options(p)
    p = sub.add_parser("ablation", help="SCR modes x seeds on one workspace (base, poa, por, poi)")
    _common(p)
    _engine_options(p)
    p.add_argument("--modes", default="base,poa,por,poi,poi_3dgs",
                   help="comma-separated; poi_3dgs: PoI on the raw renders, when the novel views were refined; "
                        "por keeps as many random novel pixels as poi of its seed, so poi comes with it")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                   help="torch threads of each run instead of scr.threads: a share of the machine (e.g. two "
                        "ablations side by side with 1 each); in no run key, so stored runs stay current")
    p = sub.add_parser("bench", help="time and memory per stage (demo and optionally a 7-Scenes folder)")
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--workspace-root", default="bench_workspaces")
    p.add_argument("--sevenscenes", default="", help="7-Scenes folder (e.g. ../shared/data/redkitchen)")
    p.add_argument("--config", "-c", help="TOML or JSON options for the 7-Scenes scene (e.g. benchmarks/redkitchen.toml)")
    p.add_argument("--small", action="store_true")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p = sub.add_parser("inspect", help="print the layers of layered EXR files")
    p.add_argument("files", nargs="+")
    return ap


def config_from_args(args, extra: dict | None = None, use_workspace: bool = False) -> dict:
    """Defaults <- the workspace's saved config (``use_workspace``: single-stage and ablation
    commands go on with the settings the workspace was made with) <- config file <- ``extra``
    (the command's own settings) <- ``--small`` <- ``--set``; validated: a bad value, an unknown
    key or a corrupt saved config.json is a ConfigError (naming the file) before anything is written."""
    small = SMALL_DEMO if getattr(args, "small", False) else {}
    base = None
    if use_workspace and getattr(args, "workspace", None):
        saved = Path(args.workspace) / "config.json"
        if saved.is_file():
            base = load_config_file(saved)
    config_file, overrides = getattr(args, "config", None), getattr(args, "overrides", [])
    options = deep_merge(extra or {}, small)
    cfg = build_config(config_file, overrides, options, base=base)
    if base is not None and config_file:
        for key, value, given in carried_settings(cfg, build_config(config_file, overrides, options)):
            print(f"note: {saved} keeps {key} = {json.dumps(value)} (not set by {config_file}, whose run would have "
                  f"{json.dumps(given)}; --set {key}=... changes it)", file=sys.stderr)
    return cfg


def carried_settings(cfg: dict, without_workspace: dict, prefix: str = "") -> list[tuple[str, object, object]]:
    """``(key, value, value_without)`` for each setting where the workspace's saved config made ``cfg``
    differ from what the config file and options alone give: a setting a config file does not
    mention goes on from the workspace, which a user reading the file would not expect."""
    from ..core.config import SCHEMA

    out = []
    for name, value in cfg.items():
        key = f"{prefix}{name}"
        # an optional key is not written into configs: absent, the code reads its default
        other = without_workspace.get(name, SCHEMA[key].default if key in SCHEMA else None)
        if isinstance(value, dict) and isinstance(other, dict) and prefix == "":
            out += carried_settings(value, other, key + ".")
        elif value != other:
            out.append((key, value, other))
    return out


def print_outputs(ws_root: Path) -> None:
    from ..workspace.workspace import Workspace

    ws = Workspace(ws_root)
    print("\nOutputs:")
    for label, path in (("report", ws.report_dir / "report.md"), ("localisation", ws.eval_dir / "summary.json"),
                        ("plots", ws.eval_dir), ("novel-view EXRs (with PoI layers)", ws.exr_dir),
                        ("Gaussian model", ws.gaussians_ply), ("Blender scene", ws.blend_path),
                        ("manifest", ws.manifest_path)):
        if path.exists():
            print(f"  {label:36s} {path}")


def cmd_status(args) -> int:
    """Every stage in pipeline order: its last run, and whether it is current (else why not)."""
    from ..stages import stage_status
    from ..workspace.workspace import Workspace

    ws = Workspace(args.workspace, create=False)  # status only reads: a missing folder is an error, not made
    m = ws.read_manifest()
    cfg = config_from_args(args, use_workspace=True)
    for name, reason in stage_status(ws.root, cfg):
        e = m["stages"].get(name, {})
        state = "current" if reason is None else f"to run: {reason}"
        print(f"{name:10s} {e.get('status', '-'):8s} {e.get('seconds', 0) or 0:8.1f} s  {state}")
    return 0


def make_engine(args):
    """The engine of ``--engine`` (:mod:`.engine`; Ray only when asked for, with a one-line error
    when it is not installed)."""
    from .engine import LocalEngine

    if getattr(args, "engine", "local") != "ray":
        return LocalEngine()
    from .engine_ray import RayEngine

    return RayEngine(address=args.address)


def run_batch_scene(name: str, workspace: str, cfg: dict, force: bool = False, needs=None) -> dict:
    """Task: one scene of a batch, every stage in its workspace; a failure is its row's status."""
    from ..stages import run_pipeline

    print(f"=== scene {name}", flush=True)
    t0 = time.perf_counter()
    try:
        run_pipeline(workspace, cfg, force=force)
        status = "done"
    except PoIError as exc:
        status = f"failed: {exc}"
    return {"scene": name, "workspace": str(workspace), "status": status,
            "seconds": round(time.perf_counter() - t0, 1)}


def cmd_batch(args) -> int:
    from .engine import Task, task_resources
    from ..stages.report_writer import write_batch_table

    spec_path = Path(args.scenes)
    try:
        import tomllib

        spec = tomllib.loads(spec_path.read_text()) if spec_path.suffix != ".json" else json.loads(spec_path.read_text())
    except FileNotFoundError:
        raise PoIError(f"{spec_path}: file not found") from None
    scenes = spec.get("scene", [])
    if not scenes:
        raise PoIError(f"{spec_path}: no [[scene]] entries")
    out = Path(args.out)
    for i, entry in enumerate(scenes, 1):
        if not isinstance(entry, dict):
            raise PoIError(f"{spec_path}: [[scene]] entry {i} is not a table")
        if not str(entry.get("name") or "").strip():
            raise PoIError(f"{spec_path}: [[scene]] entry {i} has no name (each scene needs name = \"...\", "
                           "its workspace folder under --out)")
    names = [entry.get("name") for entry in scenes]
    twice = sorted({str(n) for n in names if names.count(n) > 1})
    if twice:  # one workspace per name: two scenes of one name would write into one folder
        raise PoIError(f"{spec_path}: scene name(s) {', '.join(twice)} used twice; each scene needs its own name")
    configs = []  # every scene's config is checked before the first scene runs
    for entry in scenes:
        cfg_file = entry.get("config")
        if cfg_file and not Path(cfg_file).is_absolute():
            cfg_file = str(spec_path.parent / cfg_file)
        configs.append(build_config(cfg_file, entry.get("set", [])))
    tasks = []  # one task per scene: its upstream stages run once, in it
    for entry, cfg in zip(scenes, configs):
        cpus, gpus = task_resources(cfg)
        ws = str(out / entry["name"])
        tasks.append(Task(entry["name"], run_batch_scene, (entry["name"], ws, cfg, args.force), cpus=cpus, gpus=gpus,
                          progress=ws))

    def failed(name, row):
        if row["status"] != "done":
            print(f"scene {name} {row['status']}", file=sys.stderr, flush=True)

    done = make_engine(args).run(tasks, root=out, on_result=failed)
    rows = [done[t.name] for t in tasks]
    table = write_batch_table(out, rows)
    print(f"\nresults table: {table}")
    return 0 if all(r["status"] == "done" for r in rows) else 1


def ray_driver_in_job_python(argv: list[str] | None = None) -> int:
    """Under Blender, ``--engine ray`` runs the whole command (the Ray driver) in the job Python
    (``$POI_PYTHON``, the .venv beside the project, ...): Blender's own process never imports ray."""
    import os
    import subprocess

    from ..workspace.job import find_job_python

    try:
        python = find_job_python(module="ray")
    except PoIError as exc:
        raise PoIError(f"--engine ray under Blender runs in the job Python, and none has ray: {exc}") from None
    run_py = Path(__file__).resolve().parents[1] / "run.py"
    print(f"[ray] Blender: the Ray driver runs in the job Python {python}", flush=True)
    return subprocess.call([python, str(run_py), *script_args(argv)], env=dict(os.environ, PYTHONUNBUFFERED="1"))


def main(argv: list[str] | None = None) -> int:
    from ..blender.adapters import install as install_blender_adapters

    args = build_parser().parse_args(script_args(argv))
    install_blender_adapters()  # the demo room's render (capture stage) and the .blend (report stage)
    try:
        return _dispatch(args, argv)
    except PoIError as exc:  # ConfigError included: one line, no traceback
        print("error: " + " ".join(str(exc).split()), file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C in a command that trains in this process (ablation, bench)
        print("interrupted: finished stages and runs are kept and a training stopped half-way resumes from its "
              "last checkpoint; run the same command again to go on", file=sys.stderr)
        return 130


def _dispatch(args, argv=None) -> int:
    from ..stages import STAGE_NAMES, run_pipeline

    if getattr(args, "engine", "local") == "ray" and "bpy" in sys.modules:  # under Blender
        return ray_driver_in_job_python(argv)
    if args.command == "status":
        return cmd_status(args)
    if args.command == "batch":
        return cmd_batch(args)
    if args.command == "inspect":
        from ..io.exr import main as exr_main

        return exr_main(["inspect", *args.files])
    if args.command == "bench":
        from .benchmark import run_benchmark

        return run_benchmark(args)
    if args.command == "ablation":
        from .ablation import run_ablation

        cfg = config_from_args(args, use_workspace=True)
        run_ablation(args.workspace, cfg, modes=args.modes.split(","), seeds=[int(s) for s in args.seeds.split(",")],
                     engine=make_engine(args), threads=args.threads)
        return 0
    if args.command == "demo":
        ws = Path(args.workspace or "poi_demo")
        cfg = config_from_args(args, DEMO)
        t0 = time.perf_counter()
        from .compare import run_with_comparison
        from .presets import DEMO_COMPARE

        # base beside the default mode, both SCR trainings at the same time (scr.threads shared)
        run_with_comparison(ws, cfg, DEMO_COMPARE, force=args.force, parallel=True)
        print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s")
        print_outputs(ws)
        return 0
    # `all` starts from the defaults (a config describes the whole run); one stage goes on with the
    # settings the workspace was made with.
    cfg = config_from_args(args, use_workspace=args.command != "all")
    stages = None if args.command == "all" else [args.command]
    assert stages is None or stages[0] in STAGE_NAMES
    run_pipeline(args.workspace, cfg, stages, force=args.force)
    if args.command in ("all", "report"):
        print_outputs(Path(args.workspace))
    return 0
