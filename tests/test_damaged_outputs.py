"""A damaged output is never taken for current: a novel view's EXR cut short or with
its Beauty layer gone (header and render key kept) is reported by ``status``, re-rendered by
``render`` (with or without --force), and training then runs; a cut feature buffer or checkpoint
of the same key is named, set aside and made afresh instead of failing every run.

Real run.py commands on 8 redkitchen frames with a tiny 3DGS model and 3 novel views.
"""
import json
import subprocess

import numpy as np
import pytest

from cli_helpers import ONE_THREAD_ENV, PY, ROOT, run_cli, tiny_redkitchen_toml
from pipeline.io import exr as exr_io

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

ENV = ONE_THREAD_ENV
_cli = run_cli


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, redkitchen):
    root = tmp_path_factory.mktemp("damaged")
    conf = root / "rk.toml"
    conf.write_text(tiny_redkitchen_toml(redkitchen, """
[novel]
count = 3
min_coverage = 0.0
[scr]
iterations = 60
head_width = 32
autocast = false
[scr.buffer]
image_height = 60
samples_per_image = 64
passes = 1
"""))
    ws = root / "ws"
    for stage in ("capture", "gaussians", "sample", "render"):
        proc = _cli(stage, "-w", str(ws), "-c", str(conf))
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws, conf


def _status(ws) -> dict:
    proc = _cli("status", "-w", str(ws))
    assert proc.returncode == 0, proc.stderr
    return {line.split()[0]: line for line in proc.stdout.splitlines() if line.strip()}


def _render_summary(ws) -> dict:
    return json.loads((ws / "manifest.json").read_text())["stages"]["render"]["summary"]


def _whole(path):
    assert exr_io.verify_view_exr(path) is None
    view = exr_io.read_view_exr(path)
    assert view.layer("Beauty").shape[2] == 4 and np.isfinite(view.layer("Depth")).any()


def test_a_truncated_exr_is_reported_and_re_rendered(rendered):
    ws, conf = rendered
    path = ws / "novel" / "exr" / "novel_00001.exr"
    others = {p.name: p.stat().st_mtime_ns for p in path.parent.glob("*.exr") if p != path}
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    line = _status(ws)["render"]
    assert line.endswith("to run: novel/exr/novel_00001.exr is damaged: truncated: its pixel data ends early"), line
    proc = _cli("render", "-w", str(ws), "-c", str(conf))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "re-rendering 1 damaged EXR(s): novel_00001.exr (truncated" in proc.stdout, proc.stdout
    assert "1 of 3 views to render (2 current)" in proc.stdout
    assert {"rendered": 1, "kept": 2}.items() <= _render_summary(ws).items()
    _whole(path)
    assert {p.name: p.stat().st_mtime_ns for p in path.parent.glob("*.exr") if p != path} == others
    assert _status(ws)["render"].endswith("current")


def test_an_exr_without_its_beauty_layer_is_re_rendered_even_by_render_force(rendered):
    ws, conf = rendered
    path = ws / "novel" / "exr" / "novel_00002.exr"
    header, channels = exr_io._read_file(path)
    kept = {name: arr for name, arr in channels.items() if name not in ("R", "G", "B", "A")}
    exr_io.write_channels(path, header, kept)  # the header (its render key too) as it was
    recorded = json.loads((ws / "manifest.json").read_text())["stages"]["render"]["content"]
    assert exr_io.read_header(path)["poiRenderKey"] == recorded["novel_00002"]
    assert _status(ws)["render"].endswith("to run: novel/exr/novel_00002.exr is damaged: layer Beauty is missing "
                                          "(its header lists it)")
    proc = _cli("render", "-w", str(ws), "-c", str(conf), "--force")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "re-rendering 1 damaged EXR(s): novel_00002.exr (layer Beauty is missing" in proc.stdout, proc.stdout
    assert {"rendered": 1, "kept": 2}.items() <= _render_summary(ws).items()
    _whole(path)


def test_training_runs_and_a_cut_buffer_and_checkpoint_are_set_aside(rendered):
    ws, conf = rendered
    proc = _cli("train", "-w", str(ws), "-c", str(conf))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    scr = ws / "scr"
    (buffer,) = scr.glob("buffer-*.pt")
    (checkpoint,) = scr.glob("checkpoint-*.pt")
    for p in (buffer, checkpoint):
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 3])
    proc = _cli("train", "-w", str(ws), "-c", str(conf), "--force")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for p in (buffer, checkpoint):
        assert f"warning: {p}: damaged, does not load (" in proc.stdout, proc.stdout
        assert f"set aside as {p.name}.damaged, starting afresh" in proc.stdout
        assert (scr / f"{p.name}.damaged").is_file()
    import torch

    assert torch.load(buffer, weights_only=True) and torch.load(checkpoint, weights_only=True)["iteration"] == 60
    assert (scr / "head.pt").is_file() and _status(ws)["train"].endswith("current")


def test_a_refused_command_saves_none_of_its_settings(rendered):
    ws, conf = rendered
    before = (ws / "config.json").read_text()
    proc = _cli("render", "-w", str(ws), "-c", str(conf), "--set", "novel.count=2")
    assert proc.returncode == 2 and "needs the 'sample' stage, which is not current" in proc.stderr, proc.stderr
    assert (ws / "config.json").read_text() == before


def test_a_view_re_rendered_after_training_is_trained_again(rendered):
    """The render stage re-makes a damaged EXR without the PoI layers the train stage added (with
    the same render key): train is no longer current, and its rerun writes them back."""
    ws, conf = rendered
    if not _status(ws)["train"].endswith("current"):
        proc = _cli("train", "-w", str(ws), "-c", str(conf))
        assert proc.returncode == 0, proc.stdout + proc.stderr
    path = ws / "novel" / "exr" / "novel_00000.exr"
    assert "POI" in exr_io.read_view_exr(path).layers
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])
    proc = _cli("render", "-w", str(ws), "-c", str(conf))
    assert proc.returncode == 0 and "re-rendering 1 damaged EXR(s): novel_00000.exr" in proc.stdout, proc.stdout
    assert _status(ws)["train"].endswith("to run: novel/exr/novel_00000.exr has lost the PoI layers it added "
                                         "(the view was rendered again)")
    proc = _cli("train", "-w", str(ws), "-c", str(conf))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "POI" in exr_io.read_view_exr(path).layers and _status(ws)["train"].endswith("current")
    # the add-on judges the same in Blender's process, where the OpenEXR module must never load
    code = ("import json, sys; sys.modules['OpenEXR'] = None\n"
            "from pipeline.core.config import build_config\n"
            "from pipeline.stages import stage_status\n"
            f"cfg = build_config(base=json.load(open({str(ws / 'config.json')!r})))\n"
            f"print(json.dumps(stage_status({str(ws)!r}, cfg)))\n")
    path.write_bytes(path.read_bytes()[:-100])
    proc = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300, env=ENV)
    assert proc.returncode == 0, proc.stderr
    status = dict(json.loads(proc.stdout))
    assert status["render"].startswith("novel/exr/novel_00000.exr is damaged: truncated"), status
    assert status["train"].startswith("novel/exr/novel_00000.exr is damaged: truncated"), status
