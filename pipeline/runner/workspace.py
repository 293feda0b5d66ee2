"""A workspace folder per scene: every stage's output plus ``manifest.json`` of what ran with what.

Stages are skipped when they finished before with the same fingerprint (their settings and the
fingerprints of the stages they read from) and their outputs still exist; a stage that was
interrupted (status "running" in the manifest) runs again and resumes from its own checkpoints.
"""
from __future__ import annotations

import hashlib
import json
import os
import resource
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .. import __version__


def write_json_atomic(path, data) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, sort_keys=True, default=str)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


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
            return json.loads(self.manifest_path.read_text())
        except FileNotFoundError:
            return {"software_version": __version__, "stages": {}}

    def update_stage(self, name: str, **entry) -> None:
        m = self.read_manifest()
        m.setdefault("stages", {})
        m["stages"][name] = {**m["stages"].get(name, {}), **entry}
        m["software_version"] = __version__
        write_json_atomic(self.manifest_path, m)

    def stage_entry(self, name: str) -> dict:
        return self.read_manifest().get("stages", {}).get(name, {})


@dataclass
class Stage:
    """One pipeline stage: ``run(ws, config) -> dict`` (a summary stored in the manifest, with an
    ``outputs`` list of paths relative to the workspace that must exist for the stage to count as done)."""

    name: str
    run: Callable
    sections: tuple = ()  # config sections whose values the stage depends on
    depends: tuple = ()  # names of stages it reads from
    description: str = ""


@dataclass
class StageOutcome:
    name: str
    skipped: bool
    seconds: float = 0.0
    summary: dict = field(default_factory=dict)


def stage_fingerprint(ws: Workspace, stage: Stage, config: dict) -> str:
    upstream = {d: ws.stage_entry(d).get("fingerprint") for d in stage.depends}
    settings = {s: config.get(s) for s in stage.sections}
    return fingerprint(stage.name, settings, upstream)


def is_stage_current(ws: Workspace, stage: Stage, config: dict) -> bool:
    entry = ws.stage_entry(stage.name)
    if entry.get("status") != "done" or entry.get("fingerprint") != stage_fingerprint(ws, stage, config):
        return False
    return all((ws.root / p).exists() for p in entry.get("outputs", []))


def run_stage(ws: Workspace, stage: Stage, config: dict, *, force: bool = False, log=print) -> StageOutcome:
    if not force and is_stage_current(ws, stage, config):
        log(f"[{stage.name}] up to date, skipped")
        return StageOutcome(stage.name, True, 0.0, ws.stage_entry(stage.name).get("summary", {}))
    fp = stage_fingerprint(ws, stage, config)
    log(f"[{stage.name}] {stage.description or 'running'}")
    ws.update_stage(stage.name, status="running", fingerprint=fp, started=time.time())
    t0 = time.perf_counter()
    try:
        summary = stage.run(ws, config) or {}
    except BaseException as exc:
        ws.update_stage(stage.name, status="failed", error=f"{type(exc).__name__}: {exc}",
                        seconds=round(time.perf_counter() - t0, 3))
        raise
    seconds = time.perf_counter() - t0
    outputs = [str(p) for p in summary.pop("outputs", [])]
    ws.update_stage(stage.name, status="done", fingerprint=fp, finished=time.time(), seconds=round(seconds, 3),
                    peak_rss_mb=peak_rss_mb(), outputs=outputs, summary=summary,
                    python=sys.version.split()[0])
    log(f"[{stage.name}] done in {seconds:.1f} s")
    return StageOutcome(stage.name, False, seconds, summary)
