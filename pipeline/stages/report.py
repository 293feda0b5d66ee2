"""Stage ``report``: ``report/report.md`` (localisation table, PoI figures, pictures) and the
scene's ``scene.blend`` (capture, novel cameras with their EXRs, the Gaussian object).

The report reads the EXRs with the OpenEXR module, which must not load into a Blender binary (it
clashes with Blender's own OpenEXR library): it is written by the job's Python; only the .blend is
built in this process, by the Blender adapter the entry points install (:mod:`pipeline.stages.adapters`).
"""
from __future__ import annotations

from pathlib import Path

from .adapters import ADAPTERS
from .base import Stage, StageContext, run_in_job


def job(ctx: StageContext) -> dict:
    from .report_writer import write_report

    ctx.reporter.progress(0, 1)
    path = write_report(ctx.ws, ctx.config)
    ctx.reporter.progress(1, 1)
    return {"report": str(path)}


def run(ctx: StageContext) -> dict:
    ws = ctx.ws
    path = Path(run_in_job(ctx, "report")["report"])
    if ADAPTERS.save_blend is None:
        blend = None
        ctx.log("[report] no .blend written (no Blender adapters installed in this process)")
    else:
        blend = ADAPTERS.save_blend(ws, ctx.config["scene"]["source"])
        if blend is None:
            ctx.log("[report] no .blend written (this Python has no bpy module)")
    outputs = [str(path.relative_to(ws.root))]
    if blend is not None:
        outputs.append(str(Path(blend).relative_to(ws.root)))
    return {"outputs": outputs, "report": str(path), "blend": str(blend) if blend else None}


STAGE = Stage("report", run, sections=(), depends=("evaluate",), description="write the report and .blend", job=job)
