"""One source for every setting: the config schema (pipeline/core/config.py). Each settings class
(sampling, warp, 3DGS training, demo room, SCR) takes its defaults from the schema and checks its
values with it (one error family: ConfigError); the values run.py builds from the default config
are the classes' defaults; and every add-on property made for a setting (addon.common.schema_property)
has, in Blender's own RNA, the schema's default, hard range, choices and words."""
from __future__ import annotations

import dataclasses
import math
import re

import pytest

from pipeline.core.config import DEFAULTS, REFINER_OPTIONS, SCHEMA, build_config, check_value, setting_spec
from pipeline.core.errors import ConfigError


def _field_defaults(cls) -> dict:
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _mirrors():
    """(settings class, {field: schema key}) of every class that mirrors schema keys."""
    from pipeline.core.demo_capture import SyntheticCaptureConfig
    from pipeline.gaussians.config import SCHEMA_FIELDS, TrainConfig
    from pipeline.scr.buffer import BufferConfig
    from pipeline.scr.train import SCRConfig
    from pipeline.views.sampling import SamplingSettings
    from pipeline.views.warp import WarpSettings

    def named(cls, prefix):
        return {f.name: f"{prefix}{f.name}" for f in dataclasses.fields(cls) if f"{prefix}{f.name}" in SCHEMA}

    return [
        (SamplingSettings, named(SamplingSettings, "novel.")),
        (SyntheticCaptureConfig, named(SyntheticCaptureConfig, "demo.")),
        (TrainConfig, dict(SCHEMA_FIELDS)),
        (SCRConfig, {k: v for k, v in named(SCRConfig, "scr.").items() if k != "buffer"}),
        (BufferConfig, named(BufferConfig, "scr.buffer.")),
        (WarpSettings, {f.name: f"refiner_options.warp.{f.name}" for f in dataclasses.fields(WarpSettings)}),
    ]


def test_every_settings_class_default_is_the_schema_default():
    for cls, fields in _mirrors():
        defaults = _field_defaults(cls)
        assert fields, cls
        for name, key in fields.items():
            assert defaults[name] == setting_spec(key).default, (cls.__name__, name, key)


def test_every_schema_key_of_a_settings_section_has_its_field():
    """No key the classes forget: every novel.*, demo.*, gaussians.* key is a field of its class
    (the keys the stages read themselves listed)."""
    read_by_stage = {"novel.anchors", "gaussians.ply"}
    covered = {key for _, fields in _mirrors() for key in fields.values()}
    for section in ("novel", "demo", "gaussians"):
        keys = {k for k in SCHEMA if k.startswith(section + ".")}
        assert keys - read_by_stage <= covered, sorted(keys - read_by_stage - covered)
    assert {f"refiner_options.warp.{k}" for k in REFINER_OPTIONS["warp"]} <= covered


def test_run_py_defaults_build_the_classes_defaults():
    """The default config, through the code the stages use, gives the classes' defaults: the
    panel (which starts from the classes' and the properties' defaults) and run.py agree."""
    from pipeline.core.demo_capture import SyntheticCaptureConfig
    from pipeline.gaussians.config import TrainConfig
    from pipeline.stages.capture import demo_capture_config
    from pipeline.stages.sample import sampling_settings
    from pipeline.views.sampling import SamplingSettings

    cfg = build_config()
    assert sampling_settings(cfg) == SamplingSettings()
    assert SamplingSettings().min_coverage == SCHEMA["novel.min_coverage"].default == 0.7
    assert demo_capture_config(cfg["demo"]) == SyntheticCaptureConfig()
    assert (SyntheticCaptureConfig().n_mapping, SyntheticCaptureConfig().width, SyntheticCaptureConfig().gap_views) \
        == (DEFAULTS["demo"]["n_mapping"], DEFAULTS["demo"]["width"], DEFAULTS["demo"]["gap_views"])
    assert TrainConfig.from_config(cfg["gaussians"]) == TrainConfig()
    assert (TrainConfig().iterations, TrainConfig().sh_degree) == (DEFAULTS["gaussians"]["iterations"],
                                                                   DEFAULTS["gaussians"]["sh_degree"])


def _bad_values(spec):
    """Values the spec rejects: past each bound, off the choices, of the wrong type."""
    out = []
    if spec.min is not None:
        out.append(spec.type(spec.min) - 1)
    if spec.max is not None:
        out.append(spec.type(spec.max) + 1)
    if spec.gt is not None:
        out.append(spec.type(spec.gt))
    if spec.choices:
        out.append("no such choice")
    if spec.type in (int, float):
        out.append("3")  # text is never a number
    if spec.type is int:
        out.append(1.5)
    return out


def _build(cls, name, value):
    """Make ``cls`` with one field set the way the pipeline does (validating where it validates)."""
    from pipeline.core.demo_capture import SyntheticCaptureConfig
    from pipeline.gaussians.config import TrainConfig
    from pipeline.scr.train import SCRConfig
    from pipeline.views.sampling import SamplingSettings

    if cls is SamplingSettings:
        return SamplingSettings(**{name: value}).validate()
    if cls is SyntheticCaptureConfig:
        return SyntheticCaptureConfig.from_config({name: value})
    if cls in (TrainConfig, SCRConfig):
        return cls.from_dict({name: value})
    if cls.__name__ == "BufferConfig":
        return SCRConfig.from_dict({"buffer": {name: value}})
    return cls(**{name: value})


def test_every_range_check_is_the_schema_s_with_its_message():
    """A value outside a key's type or range is the one ConfigError the schema gives, whichever
    class is handed it (no second validator with other bounds or another error type)."""
    checked = 0
    for cls, fields in _mirrors():
        for name, key in fields.items():
            spec = setting_spec(key)
            for bad in _bad_values(spec):
                with pytest.raises(ConfigError) as expected:
                    check_value(key, bad) if key in SCHEMA else _check_option(key, bad)
                with pytest.raises(ConfigError) as got:
                    _build(cls, name, bad)
                assert str(got.value).endswith(str(expected.value).split(": ", 1)[1]), (cls.__name__, name, bad)
                checked += 1
    assert checked > 60, checked


def _check_option(key, value):
    from pipeline.core.config import check_setting

    return check_setting(key, setting_spec(key), value)


def test_unknown_training_settings_are_config_errors():
    from pipeline.gaussians.config import TrainConfig, config_from_params

    for make in (TrainConfig.from_dict, config_from_params):
        with pytest.raises(ConfigError, match="unknown training settings: bogus"):
            make({"bogus": 1})
    # the schedule follows iterations unless told not to scale it (INRIA's 30k schedule as it is)
    assert config_from_params({"iterations": 3000}).densify_until == 1500
    assert config_from_params({"iterations": 3000, "scale_schedule": False}).densify_until == 15_000


WALK = r"""
import re
addon = sys.modules[MODULE + ".addon"]
common = sys.modules[MODULE + ".addon.common"]
records, loose = [], []


def probe(prop, key, *, scale=1.0, **keywords):
    return ("schema", key, scale, "description" in keywords)


for cls in addon._registered:
    if not (isinstance(cls, type) and hasattr(cls, "bl_rna")):
        continue
    module = sys.modules[cls.__module__]
    for name, text in cls.__dict__.get("__annotations__", {}).items():
        if not isinstance(text, str):
            continue
        if not text.startswith("schema_property("):
            if re.search(r"DEFAULTS|SCHEMA\[|schema_default", text):
                loose.append(f"{cls.__name__}.{name}")
            continue
        _, key, scale, own = eval(text, {**vars(module), "schema_property": probe})
        p = cls.bl_rna.properties[name]
        rec = {"where": f"{cls.__name__}.{name}", "key": key, "scale": scale, "own_description": own,
               "type": p.type, "description": p.description}
        if p.type in ("INT", "FLOAT"):
            rec.update(default=p.default, hard_min=p.hard_min, hard_max=p.hard_max)
        elif p.type == "ENUM":
            rec.update(default=p.default, items=[i.identifier for i in p.enum_items])
        else:
            rec.update(default=p.default)
        records.append(rec)
RESULT.update(records=records, loose=loose)
"""

# The add-on's settings that mirror a key (the test fails when one is dropped or loses its key).
MIRRORED = {
    "PoINovelViews": {"novel.strategy", "novel.count", "novel.seed", "novel.neighbours", "novel.gap_factor",
                      "novel.max_translation", "novel.max_rotation_deg", "novel.margin", "novel.min_distance",
                      "novel.min_coverage", "novel.candidates"},
    "PoITrainJob": {"gaussians.iterations", "scr.mode", "scr.iterations", "scr.seed"},
    "PoIRefineSettings": {"render.refiner", "refiner_options.warp.k", "refiner_options.warp.depth_tolerance",
                          "refiner_options.warp.blend"},
    "PoIPreferences": {"job.python"},
}


def test_every_addon_property_of_a_setting_is_its_schema_key(tmp_path):
    pytest.importorskip("bpy")
    from addon_helpers import run_addon_script

    r = run_addon_script(WALK, tmp_path)
    assert r["loose"] == [], f"properties that read the schema without schema_property: {r['loose']}"
    found: dict = {}
    for rec in r["records"]:
        found.setdefault(rec["where"].split(".")[0], set()).add(rec["key"])
    assert found == MIRRORED, found
    for rec in r["records"]:
        spec, where, scale = setting_spec(rec["key"]), rec["where"], rec["scale"]
        if spec.type in (int, float):
            assert rec["type"] == {int: "INT", float: "FLOAT"}[spec.type], where
            # Blender keeps floats in single precision
            assert rec["default"] == pytest.approx(spec.default * scale, rel=1e-6), where
            if spec.min is not None:
                assert rec["hard_min"] == pytest.approx(spec.min * scale, rel=1e-6), where
            elif spec.gt is not None:  # an exclusive bound: the property starts just above it
                assert spec.gt * scale < rec["hard_min"] <= (spec.gt + (1 if spec.type is int else 0.01)) * scale, where
            else:
                assert rec["hard_min"] <= -2 ** 31, where
            if spec.max is not None:
                assert rec["hard_max"] == pytest.approx(spec.max * scale, rel=1e-6), where
            else:
                assert rec["hard_max"] >= 2 ** 31 - 1, where
        elif rec["type"] == "ENUM":
            assert rec["default"] == spec.default, where
            if spec.choices:  # the panel offers exactly the choices the schema accepts
                assert set(rec["items"]) == set(spec.choices), where
            else:
                assert spec.default in rec["items"], where
        else:
            assert rec["default"] == spec.default, where
        if not rec["own_description"]:  # the schema's words, as schema_description makes them
            words = re.sub(r"\s*\([^)]*\)", "", spec.meaning.split(";")[0]).split(". ")[0].strip().rstrip(".")
            assert words[1:25].lower() in rec["description"].lower(), (where, rec["description"])
    assert math.isclose(next(x["default"] for x in r["records"] if x["where"] == "PoINovelViews.min_coverage"),
                        0.7, rel_tol=1e-6)

