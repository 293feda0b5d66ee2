"""Stage ``evaluate``: localise every query view with the trained head (PnP-RANSAC) and compare
with its reference pose.

Writes ``eval/poses.csv`` (per query), ``eval/summary.json`` (medians and recalls) and
``eval/errors.png`` (error CDF and trajectory). Background job (torch).
"""
from __future__ import annotations

from ..core.errors import StageError
from .base import Stage, StageContext, load_capture, run_in_job
from .train import scr_config


def job(ctx: StageContext) -> dict:
    import torch

    from ..scr.encoder import load_encoder
    from ..scr.evaluate import evaluate
    from ..scr.head import load_head
    from ..scr.localize import localize
    from ..scr.train import SCRConfig

    ws, cfg, reporter = ctx.ws, ctx.config, ctx.reporter
    capture = load_capture(ws)
    queries = capture.views_of_kind("query")
    if not queries:
        raise StageError(f"{ws.capture_dir / 'capture.json'}: no query views to evaluate")
    head_path = ws.scr_dir / "head.pt"
    if not head_path.is_file():
        raise StageError(f"{head_path}: no trained head; run the 'train' stage first")
    sc = SCRConfig.from_dict(scr_config(cfg, capture))
    torch.set_num_threads(max(1, sc.threads))
    head = load_head(head_path)
    encoder = load_encoder(sc.encoder, sc.encoder_weights)
    estimates = []
    for i, q in enumerate(queries):
        if reporter.should_stop():
            return {"status": "cancelled"}
        estimates += localize(head, encoder, [q], image_root=capture.image_dir, image_height=sc.buffer.image_height,
                              solver=cfg["evaluate"]["ransac"], autocast=sc.autocast)
        reporter.progress(i + 1, len(queries), inliers=estimates[-1].inliers)
    return evaluate(estimates, {v.name: v for v in queries}, out_dir=ws.eval_dir,
                    title=f"{cfg['scene']['source']} ({sc.mode})")


def run(ctx: StageContext) -> dict:
    r = run_in_job(ctx, "evaluate")
    return {"outputs": ["eval/summary.json"], **r}


STAGE = Stage("evaluate", run, sections=("evaluate",), depends=("capture", "train"),
              description="localise the query images", job=job)
