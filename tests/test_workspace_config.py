"""Workspace manifest (skip / rerun / resume rules) and the configuration layering."""
import json

import pytest

from pipeline.core.config import DEFAULTS, build_config
from pipeline.core.errors import InputError
from pipeline.runner.workspace import Stage, Workspace, is_stage_current, run_stage


def _counting_stage(name, calls, depends=(), sections=("novel",), fail=False):
    def run(ws, cfg):
        calls.append(name)
        if fail:
            raise RuntimeError("boom")
        out = ws.root / f"{name}.txt"
        out.write_text(str(cfg["novel"]["count"]))
        return {"outputs": [out.name], "value": cfg["novel"]["count"]}

    return Stage(name, run, sections=sections, depends=depends)


def test_stage_skips_when_unchanged_and_reruns_when_settings_change(tmp_path):
    ws = Workspace(tmp_path)
    calls = []
    a = _counting_stage("a", calls)
    b = _counting_stage("b", calls, depends=("a",), sections=())
    cfg = build_config()
    assert not run_stage(ws, a, cfg, log=lambda m: None).skipped
    assert not run_stage(ws, b, cfg, log=lambda m: None).skipped
    assert run_stage(ws, a, cfg, log=lambda m: None).skipped
    assert run_stage(ws, b, cfg, log=lambda m: None).skipped
    assert calls == ["a", "b"]
    # a setting of a's section changes: a reruns, and b (which reads a) reruns too
    cfg2 = build_config(overrides=["novel.count=7"])
    assert not run_stage(ws, a, cfg2, log=lambda m: None).skipped
    assert not is_stage_current(ws, b, cfg2)
    assert not run_stage(ws, b, cfg2, log=lambda m: None).skipped
    assert calls == ["a", "b", "a", "b"]
    m = json.loads(ws.manifest_path.read_text())
    assert m["stages"]["a"]["summary"]["value"] == 7 and m["stages"]["a"]["status"] == "done"
    assert m["stages"]["a"]["seconds"] >= 0 and "peak_rss_mb" in m["stages"]["a"]


def test_missing_output_and_failure_rerun(tmp_path):
    ws = Workspace(tmp_path)
    calls = []
    a = _counting_stage("a", calls)
    cfg = build_config()
    run_stage(ws, a, cfg, log=lambda m: None)
    (tmp_path / "a.txt").unlink()
    assert not run_stage(ws, a, cfg, log=lambda m: None).skipped  # output gone: redo
    bad = _counting_stage("bad", calls, fail=True)
    with pytest.raises(RuntimeError):
        run_stage(ws, bad, cfg, log=lambda m: None)
    entry = ws.stage_entry("bad")
    assert entry["status"] == "failed" and "boom" in entry["error"]
    assert not is_stage_current(ws, bad, cfg)


def test_config_layers_file_then_options_then_set(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[novel]\ncount = 5\nstrategy = "fisher"\n[scr]\nmode = "base"\n')
    cfg = build_config(f, overrides=["scr.mode=poa", "novel.max_translation=0.3"], extra={"novel": {"count": 9}})
    assert cfg["novel"]["count"] == 9 and cfg["novel"]["strategy"] == "fisher"
    assert cfg["scr"]["mode"] == "poa" and cfg["novel"]["max_translation"] == 0.3
    assert cfg["render"] == DEFAULTS["render"]


def test_config_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        build_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[novel\n")
    with pytest.raises(InputError, match="bad.toml: cannot parse"):
        build_config(bad)
    unk = tmp_path / "unk.json"
    unk.write_text('{"nosuch": {}}')
    with pytest.raises(InputError, match="unknown config section"):
        build_config(unk)
    with pytest.raises(ValueError, match="unknown section"):
        build_config(overrides=["nosuch.key=1"])
    with pytest.raises(ValueError, match="is a value, not a section"):
        build_config(overrides=["scr.iterations.x=1"])
    with pytest.raises(ValueError, match="expects section.key"):
        build_config(overrides=["scr=1"])


def test_override_reaches_a_sub_table_the_defaults_leave_out():
    # scr.buffer is not spelled in DEFAULTS; --set scr.buffer.image_height=240 must still land
    cfg = build_config(overrides=["scr.buffer.image_height=240", "scr.buffer.samples_per_image=512"])
    assert cfg["scr"]["buffer"] == {"image_height": 240, "samples_per_image": 512}
    assert cfg["scr"]["iterations"] == DEFAULTS["scr"]["iterations"]
