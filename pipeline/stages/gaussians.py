"""Stage ``gaussians``: train the 3D Gaussian Splatting model on the mapping views (or import a .ply).

Writes ``gaussians/model.ply`` (INRIA layout) and, when trained with exposure codes,
``gaussians/exposure.pt``. Background job (torch); resumes from ``checkpoint-<key>.pt``.
"""
from __future__ import annotations

from pathlib import Path

from ..core.capture import views_digest
from ..core.depth import registered_depths
from ..workspace.workspace import fingerprint
from .base import Stage, StageContext, load_capture, run_in_job


def job(ctx: StageContext) -> dict:
    from ..gaussians.model import read_ply, write_ply
    from ..gaussians.config import TrainConfig
    from ..gaussians.train import evaluate_views, train_gaussians
    from ..io.images import load_image

    ws, reporter = ctx.ws, ctx.reporter
    g = ctx.section("gaussians")
    ws.gaussians_dir.mkdir(parents=True, exist_ok=True)
    if g.get("ply"):
        model = read_ply(g["ply"])
        write_ply(ws.gaussians_ply, model)
        return {"imported": str(g["ply"]), "gaussians": int(model.num_gaussians)}
    capture = load_capture(ws)
    it = int(g["iterations"])
    # the [gaussians] keys, the schedule scaled to the run (gaussians.config.schedule), checkpoints
    # every tenth of the run
    tc = TrainConfig.from_config(g, num_threads=2, checkpoint_every=max(100, it // 10))
    # The checkpoint is keyed by the settings and the training views (names, poses, image files:
    # views_digest): a run with other settings or another capture under the same names starts
    # afresh instead of resuming someone else's model.
    mapping = capture.views_of_kind("mapping")
    key = fingerprint(g, sorted(v.name for v in mapping),
                      views_digest(sorted(mapping, key=lambda v: v.name), capture.image_dir))[:16]
    for old in ws.gaussians_dir.glob("checkpoint*.pt"):
        if old.name != f"checkpoint-{key}.pt":
            old.unlink()
    depths = None
    if tc.lambda_depth > 0:
        depths = registered_depths(capture, capture.views_of_kind("mapping")) or None
        reporter.log(f"depth supervision: {len(depths)} of {len(capture.views_of_kind('mapping'))} mapping views "
                     "have registered depth maps" if depths else
                     "gaussians.depth_weight is set but the capture has no registered depth maps (only the demo "
                     "room's exact depth qualifies; 7-Scenes depth is not registered to colour): trained without")
    model, exposure, stats = train_gaussians(capture, tc, progress=reporter.progress, should_stop=reporter.should_stop,
                                             log=reporter.log, checkpoint_path=ws.gaussians_dir / f"checkpoint-{key}.pt",
                                             depths=depths)
    if stats.get("status") == "cancelled":
        return {"status": "cancelled"}
    write_ply(ws.gaussians_ply, model)
    exposure_path = ws.gaussians_dir / "exposure.pt"
    if exposure is not None:
        from ..gaussians.exposure import save_exposure_model

        save_exposure_model(exposure, exposure_path)
    elif exposure_path.exists():  # a previous model's exposure codes do not belong to this one
        exposure_path.unlink()
    result = {"gaussians": int(model.num_gaussians), "seconds": stats.get("seconds")}
    queries = capture.views_of_kind("query")
    if queries:  # held-out quality: the queries were never trained on
        images = [load_image(capture.image_path(v), camera=v.camera, camera_id=v.camera_id) for v in queries]
        result["heldout"] = evaluate_views(model, None, queries, images, tc)
    return result


def inputs(ctx: StageContext) -> list[Path]:
    ply = ctx.section("gaussians").get("ply")
    return [Path(ply).expanduser()] if ply else []


def run(ctx: StageContext) -> dict:
    r = run_in_job(ctx, "gaussians")
    return {"outputs": ["gaussians/model.ply"], **r}


STAGE = Stage("gaussians", run, sections=("gaussians",), depends=("capture",),
              description="train (or import) the Gaussian model", job=job, inputs=inputs)
