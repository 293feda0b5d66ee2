"""The configuration layering (when a stage reruns: tests/test_stage_currency.py)."""
import json

import pytest

from pipeline.core.config import DEFAULTS, build_config
from pipeline.core.errors import ConfigError, InputError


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
    with pytest.raises(InputError, match="unk.json: unknown section nosuch"):
        build_config(unk)
    # --set errors are ConfigErrors (an InputError: run.py prints one line), no longer ValueErrors
    with pytest.raises(ConfigError, match="unknown section nosuch"):
        build_config(overrides=["nosuch.key=1"])
    with pytest.raises(ConfigError, match="is a value, not a section"):
        build_config(overrides=["scr.iterations.x=1"])
    with pytest.raises(ConfigError, match="expects section.key"):
        build_config(overrides=["scr=1"])


def test_override_reaches_a_sub_table_the_defaults_leave_out():
    # scr.buffer is not spelled in DEFAULTS; --set scr.buffer.image_height=240 must still land
    cfg = build_config(overrides=["scr.buffer.image_height=240", "scr.buffer.samples_per_image=512"])
    assert cfg["scr"]["buffer"] == {"image_height": 240, "samples_per_image": 512}
    assert cfg["scr"]["iterations"] == DEFAULTS["scr"]["iterations"]


def test_a_later_layer_replaces_a_free_form_table_whole(tmp_path):
    # render.refiner_options is one value (a table passed to the backend as it is): a config file
    # that says {} must clear the options a workspace's saved config.json had. Merged key by key,
    # the saved {"blend": "best"} survived, and `run.py render -c file` reported the stage current
    # under the file's settings while its EXRs held the old refiner's output.
    from argparse import Namespace

    from pipeline.runner.cli import config_from_args

    ws = tmp_path / "ws"
    ws.mkdir()
    saved = build_config(overrides=["render.refiner=warp", 'render.refiner_options={"blend": "best", "k": 2}'])
    (ws / "config.json").write_text(json.dumps(saved))
    cleared = tmp_path / "cleared.json"
    cleared.write_text(json.dumps({"render": {"refiner": "warp", "refiner_options": {}}}))
    other = tmp_path / "other.toml"
    other.write_text('[render]\nrefiner_options = {k = 8}\n')

    def layered(config, overrides=()):
        return config_from_args(Namespace(workspace=str(ws), config=config, overrides=list(overrides)),
                                use_workspace=True)

    assert layered(None)["render"]["refiner_options"] == {"blend": "best", "k": 2}  # nothing said: kept
    assert layered(cleared)["render"]["refiner_options"] == {}
    assert layered(other)["render"]["refiner_options"] == {"k": 8}
    # --set into the table still sets one entry of whatever the layers below gave
    assert layered(other, ["render.refiner_options.blend=angle"])["render"]["refiner_options"] == {"k": 8, "blend": "angle"}
    # sections still merge key by key
    assert layered(other)["render"]["refiner"] == "warp"


def test_a_setting_the_config_file_leaves_out_goes_on_from_the_workspace_and_is_named(tmp_path, capsys):
    # A workspace made with scr.warped_only = true, then `ablation -c file.toml` whose file does not
    # mention it: the run keeps the workspace's value (the documented layering), and the command says
    # so on stderr, naming the saved file, the key and both values (it bit a benchmark session).
    from argparse import Namespace

    from pipeline.runner.cli import config_from_args

    ws = tmp_path / "ws"
    ws.mkdir()
    saved = build_config(overrides=["scr.warped_only=true", "scr.iterations=500", "novel.count=7"])
    (ws / "config.json").write_text(json.dumps(saved))
    f = tmp_path / "bench.toml"
    f.write_text("[scr]\niterations = 6000\n")
    cfg = config_from_args(Namespace(workspace=str(ws), config=str(f), overrides=["novel.count=9"]),
                           use_workspace=True)
    assert cfg["scr"]["warped_only"] is True and cfg["scr"]["iterations"] == 6000 and cfg["novel"]["count"] == 9
    notes = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note:")]
    assert notes == [f"note: {ws / 'config.json'} keeps scr.warped_only = true (not set by {f}, whose run would "
                     "have false; --set scr.warped_only=... changes it)"]
    # without a config file a single-stage command goes on with the workspace's settings, silently
    config_from_args(Namespace(workspace=str(ws), config=None, overrides=[]), use_workspace=True)
    assert "note:" not in capsys.readouterr().err
