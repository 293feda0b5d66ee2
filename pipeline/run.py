"""Headless entry of the PoI pipeline.

    blender -b -P pipeline/run.py -- <command> [options]
    python pipeline/run.py <command> [options]      (with the bpy module installed)
    python -m pipeline.run <command> [options]

See ``pipeline/runner/cli.py`` for the commands, or run with ``--help``.
"""
import os
import sys


def _bootstrap():
    """Make ``pipeline`` importable when this file runs as a script (also under Blender, whose
    Python then also needs the project's virtual environment for numpy, OpenEXR, pycolmap...)."""
    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.dirname(here)
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != here]  # no shadowing by pipeline/*
    if root not in sys.path:
        sys.path.insert(0, root)
    venv = os.environ.get("POI_VENV", os.path.join(root, ".venv"))
    site = os.path.join(venv, "lib", f"python{sys.version_info[0]}.{sys.version_info[1]}", "site-packages")
    if os.path.isdir(site) and site not in sys.path:
        sys.path.append(site)


if __name__ == "__main__" or __package__ in (None, ""):
    if not __package__:
        _bootstrap()
    from pipeline.runner.cli import main

    code = main()
    if "bpy" in sys.modules and getattr(sys.modules["bpy"].app, "background", False) and "--" in sys.argv:
        # Under `blender -b -P`, SystemExit would only end the script: pass the status to Blender.
        sys.stdout.flush()
        os._exit(code)
    sys.exit(code)
