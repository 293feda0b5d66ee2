"""A workspace folder per scene: every stage's output plus ``manifest.json`` of what ran with what.

The folder layout lives here (one place, so every stage and the add-on agree); when a stage counts
as current is decided in :mod:`pipeline.stages.base`.
"""
from __future__ import annotations

import hashlib
import json
import resource
import sys
from pathlib import Path

from .. import __version__
from ..core.atomic import write_json_atomic  # noqa: F401 (re-exported: stages write through it)
from ..core.errors import InputError


def fingerprint(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def own_peak_rss_mb() -> float:
    """Peak resident memory of this process (MiB). Linux: ``VmHWM`` of /proc/self/status, which
    starts afresh at exec (``ru_maxrss`` of a job process would include its launcher's peak at
    fork time); elsewhere ``ru_maxrss``."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except (OSError, ValueError, IndexError):
        pass
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(kb / (1024 * 1024 if sys.platform == "darwin" else 1024), 1)


def peak_rss_mb() -> dict:
    """Peak resident memory of this process and of its waited-for children (MiB)."""
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"self": own_peak_rss_mb(), "children": round(child_kb / 1024, 1)}


class Workspace:
    """Paths of one scene's workspace and its manifest."""

    def __init__(self, root):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    # Folders and files each stage writes (one place, so every stage and the add-on agree).
    @property
    def capture_dir(self) -> Path:
        return self.root / "capture"

    @property
    def colmap_dir(self) -> Path:
        return self.root / "capture" / "colmap"

    @property
    def gaussians_dir(self) -> Path:
        return self.root / "gaussians"

    @property
    def gaussians_ply(self) -> Path:
        return self.root / "gaussians" / "model.ply"

    @property
    def novel_dir(self) -> Path:
        return self.root / "novel"

    @property
    def novel_colmap_dir(self) -> Path:
        return self.root / "novel" / "colmap"

    @property
    def exr_dir(self) -> Path:
        return self.root / "novel" / "exr"

    @property
    def scr_dir(self) -> Path:
        return self.root / "scr"

    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    @property
    def blend_path(self) -> Path:
        return self.root / "scene.blend"

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    def read_manifest(self) -> dict:
        try:
            data = json.loads(self.manifest_path.read_text())
        except FileNotFoundError:
            return {"software_version": __version__, "stages": {}}
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(self.manifest_path, f"unreadable workspace manifest ({exc}); delete it to rerun "
                                                 "every stage") from None
        if not isinstance(data, dict) or not isinstance(data.get("stages", {}), dict):
            raise InputError(self.manifest_path, "not a PoI workspace manifest (expected a table of stages)")
        data.setdefault("stages", {})
        return data

    def update_stage(self, name: str, *, replace: bool = False, **entry) -> None:
        """Merge ``entry`` into the stage's manifest entry (``replace``: start the entry afresh)."""
        m = self.read_manifest()
        m["stages"][name] = {**({} if replace else m["stages"].get(name, {})), **entry}
        m["software_version"] = __version__
        write_json_atomic(self.manifest_path, m)

    def stage_entry(self, name: str) -> dict:
        return self.read_manifest().get("stages", {}).get(name, {})
