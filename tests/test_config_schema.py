"""The config schema (pipeline/core/config.py): bad values and unknown keys are one-line
ConfigErrors naming the key (and the file), before anything is written; old key names still load;
SCR's defaults and the loss constants come from the schema; docs/config.md is generated from it."""
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.core import config as config_mod
from pipeline.core.config import DEFAULTS, SCHEMA, build_config, markdown, validate_config
from pipeline.core.errors import ConfigError, InputError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _fresh_warnings():
    config_mod._WARNED.clear()  # each test sees its own once-only warnings
    yield
    config_mod._WARNED.clear()


BAD_SETS = [
    ("scene.query_every=abc", r"^scene\.query_every: expected a whole number >= 0, got 'abc'$"),
    ("render.backend=banana", r"^render\.backend: must be one of auto, cpu, gsplat \(got 'banana'\)$"),
    ("scr.iterations=abc", r"^scr\.iterations: expected a whole number >= 1, got 'abc'$"),
    ("scr.iterations=0", r"^scr\.iterations: expected a whole number >= 1, got 0$"),
    ("novel.cuont=3", r"^unknown key novel\.cuont \(known: strategy, anchors, count, .*\)$"),
    ("scene.query_block=0", r"^scene\.query_block: expected a whole number >= 1, got 0$"),
    ("scene.query_block=2.5", r"^scene\.query_block: expected a whole number >= 1, got 2\.5$"),
    ("novel.min_coverage=1.5", r"^novel\.min_coverage: expected a number in \[0, 1\], got 1\.5$"),
    ("scr.mode=all", r"^scr\.mode: must be one of base, poa, por, poi \(got 'all'\)$"),
    ("scr.use_refined=yes", r"^scr\.use_refined: expected true or false, got 'yes'$"),
    ("scr.buffer.image_height=tall", r"^scr\.buffer\.image_height: expected a whole number >= 8, got 'tall'$"),
    ("scr.buffer.bogus=1", r"^unknown key scr\.buffer\.bogus \(known: image_height, .*\)$"),
    ("scr.buffer=5", r"^scr\.buffer: expected a table"),
    ("scr.lr_max=0", r"^scr\.lr_max: expected a number > 0, got 0\.0$"),
    # the schema's bound is SamplingSettings' (a gap is longer than the median step): 1 fails here, not later
    ("novel.gap_factor=1", r"^novel\.gap_factor: expected a number > 1, got 1\.0$"),
    ("scr.device=gpu", r"^scr\.device: expected a string matching"),
    ("render.refiner_options=3", r"^render\.refiner_options: expected a table, got 3$"),
    ("nosuch.key=1", r"unknown section nosuch \(known: scene, demo, "),
    ("scr=1", r"expects section\.key=value"),
]


@pytest.mark.parametrize("item,message", BAD_SETS, ids=[b[0] for b in BAD_SETS])
def test_bad_set_values_and_unknown_keys_are_one_line_config_errors(item, message):
    with pytest.raises(ConfigError, match=message) as info:
        build_config(overrides=[item])
    assert "\n" not in str(info.value)
    assert isinstance(info.value, InputError)  # what the add-on and run.py report


def test_values_from_a_file_name_the_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[scr]\niterations = "300"\n')  # text is never read as a number
    with pytest.raises(ConfigError, match=r"c\.toml: scr\.iterations: expected a whole number >= 1, got '300'$"):
        build_config(f)
    f.write_text("[novel]\ncuont = 3\n")
    with pytest.raises(ConfigError, match=r"c\.toml: unknown key novel\.cuont"):
        build_config(f)
    f.write_text('[render]\nbackend = "banana"\n')
    with pytest.raises(ConfigError, match=r"c\.toml: render\.backend: must be one of"):
        build_config(f)


def test_set_values_parse_as_json_and_string_keys_keep_their_text(tmp_path):
    cfg = build_config(overrides=["scr.iterations=300", "novel.max_translation=1", "scene.path=2024",
                                  "scr.por_count=null", "scr.encoder_weights=null", "novel.count=7.0",
                                  "render.refiner_options.device=cuda", "scr.use_refined=false"])
    assert cfg["scr"]["iterations"] == 300 and isinstance(cfg["scr"]["iterations"], int)
    assert cfg["novel"]["max_translation"] == 1.0 and isinstance(cfg["novel"]["max_translation"], float)
    assert cfg["scene"]["path"] == "2024"
    assert cfg["scr"]["por_count"] is None and cfg["scr"]["encoder_weights"] is None
    assert cfg["novel"]["count"] == 7 and isinstance(cfg["novel"]["count"], int)
    assert cfg["render"]["refiner_options"] == {"device": "cuda"}  # a free-form table
    assert cfg["scr"]["use_refined"] is False


def test_validate_config_normalises_and_fills_defaults():
    out = validate_config({"novel": {"count": 3.0, "max_rotation_deg": 5}})
    assert out["novel"]["count"] == 3 and out["novel"]["max_rotation_deg"] == 5.0
    assert out["scene"] == DEFAULTS["scene"] and out["scr"] == DEFAULTS["scr"]
    assert validate_config({"novel": {"count": 3}}, partial=True) == {"novel": {"count": 3}}
    assert validate_config(DEFAULTS) == DEFAULTS
    with pytest.raises(ConfigError, match="a config must be a table"):
        validate_config([1, 2])


def test_optional_keys_are_documented_but_not_written():
    # optional keys have no place in DEFAULTS / config.json: their readers apply the default
    # (scr.checkpoint_every and scr.buffer.image_height are computed by the train stage when unset)
    for key in ("scene.query_block", "gaussians.depth_weight", "scr.por_count", "scr.export_layers",
                "scr.use_refined", "scr.checkpoint_every", "scr.buffer.image_height"):
        assert SCHEMA[key].optional
        section, *rest = key.split(".")
        assert rest[0] not in DEFAULTS[section]
    assert DEFAULTS["scr"] == {"mode": "poi", "seed": 0, "iterations": 6000}
    assert "capture" not in DEFAULTS and "name" not in DEFAULTS["scene"] and "image_width" not in DEFAULTS["scene"]


def test_old_key_names_map_to_the_new_ones_with_one_warning(tmp_path, capsys):
    f = tmp_path / "old.toml"
    f.write_text("[gaussians]\nimage_width = 96\n[novel]\nmin_opacity = 0.5\n")
    cfg = build_config(f)
    assert cfg["gaussians"]["max_side"] == 96 and cfg["novel"]["min_coverage"] == 0.5
    assert "image_width" not in cfg["gaussians"] and "min_opacity" not in cfg["novel"]
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(line.startswith("warning: ") and "old.toml" in line for line in err)
    assert any("novel.min_opacity is now novel.min_coverage" in line for line in err)
    build_config(f)  # printed once per key
    assert capsys.readouterr().err == ""
    # --set with an old name
    assert build_config(overrides=["gaussians.image_width=64"])["gaussians"]["max_side"] == 64
    # an old workspace's config.json: every key the old defaults wrote, the unused ones included
    old = json.loads(json.dumps(DEFAULTS))
    old["scene"].update(name="demo room", image_width=0)
    old["capture"] = {"align_up": "none", "background_images": False}
    old["gaussians"]["image_width"] = old["gaussians"].pop("max_side")
    old["novel"]["min_opacity"] = old["novel"].pop("min_coverage")
    assert build_config(base=old) == DEFAULTS
    # both names in one layer: an error that names the new key
    f.write_text("[novel]\nmin_opacity = 0.5\nmin_coverage = 0.6\n")
    with pytest.raises(ConfigError, match=r"old\.toml: novel\.min_opacity: renamed to novel\.min_coverage"):
        build_config(f)


def test_defaults_and_shipped_configs_validate():
    assert build_config() == DEFAULTS
    for toml in sorted((ROOT / "benchmarks").glob("*.toml")):
        build_config(toml)
    from pipeline.runner.cli import DEMO, SMALL_DEMO

    build_config(extra=DEMO)
    build_config(extra=SMALL_DEMO)


def test_scr_defaults_and_loss_constants_come_from_the_schema():
    from pipeline.scr import loss
    from pipeline.scr.buffer import BufferConfig
    from pipeline.scr.train import SCRConfig

    scr, buf = SCRConfig(), BufferConfig()
    pipeline_only = {"scr.export_layers", "scr.use_refined", "scr.warped_only"}  # read by the train stage itself
    fields = {f"scr.{f.name}" for f in dataclasses.fields(SCRConfig) if f.name != "buffer"}
    bfields = {f"scr.buffer.{f.name}" for f in dataclasses.fields(BufferConfig)}
    assert fields | bfields | pipeline_only == {k for k in SCHEMA if k.startswith("scr.")}
    for key in fields:
        assert getattr(scr, key[4:]) == SCHEMA[key].default, key
    for key in bfields:
        assert getattr(buf, key[11:]) == SCHEMA[key].default, key
    c = config_mod.CONSTANTS
    assert (loss.MIN_DEPTH, loss.MAX_DEPTH, loss.MAX_REPROJECTION) == (
        c["scr.loss.min_depth"].value, c["scr.loss.max_depth"].value, c["scr.loss.max_reprojection"].value)
    assert loss.PSEUDO_DEPTH == SCHEMA["scr.pseudo_depth"].default == scr.pseudo_depth == 10.0  # ACE's 10 m
    assert loss.circle_tau(0, 10) == scr.tau_start + scr.tau_end and loss.circle_tau(10, 10) == scr.tau_end
    assert loss.novel_weight(0, 10) == scr.w_max and loss.novel_weight(10, 10) == pytest.approx(scr.w_min)
    # the job's own settings are checked like a config
    with pytest.raises(ConfigError, match=r"scr\.iterations: expected a whole number >= 1, got 'abc'"):
        SCRConfig.from_dict({"iterations": "abc"})
    assert SCRConfig.from_dict({"buffer": BufferConfig(image_height=96)}).buffer.image_height == 96


def test_choices_match_the_code_that_accepts_them():
    from pipeline.gaussians.render import BACKENDS
    from pipeline.scr.encoder import ENCODER_NAMES
    from pipeline.scr.localize import SOLVERS
    from pipeline.scr.poi_filter import MODES
    from pipeline.views.sampling import STRATEGIES

    assert SCHEMA["render.backend"].choices == SCHEMA["gaussians.backend"].choices == BACKENDS
    assert SCHEMA["scr.mode"].choices == MODES and SCHEMA["scr.encoder"].choices == ENCODER_NAMES
    assert SCHEMA["evaluate.ransac"].choices == SOLVERS and SCHEMA["novel.strategy"].choices == STRATEGIES


def test_docs_config_md_is_current():
    doc = (ROOT / "docs" / "config.md").read_text()
    assert doc == markdown(), "regenerate: .venv/bin/python -m pipeline.core.config --markdown > docs/config.md"
    for key in SCHEMA:
        assert f"`{key}`" in doc


def _run_cli(*args):
    return subprocess.run([sys.executable, str(ROOT / "pipeline" / "run.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def _one_error_line(proc):
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


@pytest.mark.parametrize("item,key", [("scene.query_every=abc", "scene.query_every"),
                                      ("render.backend=banana", "render.backend"),
                                      ("scr.iterations=abc", "scr.iterations"),
                                      ("novel.cuont=3", "novel.cuont"),
                                      ("scene.query_block=0", "scene.query_block"),
                                      ("nosuch.key=1", "nosuch"),
                                      ("scr", "--set")])
def test_cli_bad_set_exits_2_with_one_line_and_leaves_config_json_alone(tmp_path, item, key):
    ws = tmp_path / "ws"
    ws.mkdir()
    saved = ws / "config.json"
    saved.write_text(json.dumps(build_config(overrides=["novel.count=5"]), indent=1))
    before = saved.read_bytes()
    for command in ("capture", "all"):
        line = _one_error_line(_run_cli(command, "-w", str(ws), "--set", item))
        assert key in line
        assert saved.read_bytes() == before
        assert sorted(p.name for p in ws.iterdir()) == ["config.json"]


def test_cli_names_a_corrupt_or_invalid_saved_config(tmp_path):
    ws = tmp_path / "ws"
    ws.mkdir()
    saved = ws / "config.json"
    for text, problem in (("{", "cannot parse config"), ('{"scr": {"iterations": "abc"}}', "scr.iterations"),
                          ('{"novel": {"cuont": 3}}', "unknown key novel.cuont"), ("[1]", "table of sections")):
        saved.write_text(text)
        line = _one_error_line(_run_cli("train", "-w", str(ws)))
        assert str(saved) in line and problem in line, line
        assert saved.read_text() == text


def test_with_threads_sets_only_the_share_and_leaves_the_config_alone():
    from pipeline.core.config import with_threads
    cfg = {"scr": {"mode": "poi", "threads": 2}, "demo": {"n_query": 8}}
    assert with_threads(cfg, None) is cfg
    shared = with_threads(cfg, 1)
    assert shared == {"scr": {"mode": "poi", "threads": 1}, "demo": {"n_query": 8}}
    assert cfg["scr"]["threads"] == 2  # the caller's config (and so its keys) is untouched
    assert with_threads({"demo": {}}, 3)["scr"] == {"threads": 3}


def test_the_small_demo_sets_every_key_the_demo_sets():
    """A config file of SMALL_DEMO alone is ``demo --small`` (tests/test_pipeline_demo.py's batch
    test relies on it): every leaf key of DEMO is in SMALL_DEMO too."""
    from pipeline.runner.cli import DEMO, SMALL_DEMO

    def leaves(d, prefix=""):  # the dotted names of the non-table values
        out = set()
        for k, v in d.items():
            out |= leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
        return out

    missing = {k for k in leaves(DEMO) - leaves(SMALL_DEMO) if not k.startswith("scene.")}  # both run source demo
    assert not missing, missing
