"""``scr.warped_only``: the pixels that the warp refiner left as the Gaussian render (WarpWeight 0)
count as invalid for SCR, like transparent ones, so a novel cell enters the buffer only where at
least ``scr.buffer.alpha_threshold`` of it is opaque and warped. Real EXR files written and read back."""
import numpy as np
import pytest

from pipeline.core.camera import PinholeCamera
from pipeline.core.capture import Capture, View, write_capture_json
from pipeline.core.config import ConfigError, build_config
from pipeline.io.exr import write_view_exr
from pipeline.workspace.workspace import Workspace
from pipeline.scr.buffer import cell_validity
from pipeline.stages.train import novel_view_images

H = W = 32


def _workspace(tmp_path):
    ws = Workspace(tmp_path / "ws")
    cam = PinholeCamera(W, H, 30.0, 30.0, W / 2, H / 2)
    views = [View(n, cam, np.eye(3), np.zeros(3), kind="novel") for n in ("warped", "plain")]
    ws.novel_dir.mkdir(parents=True, exist_ok=True)
    ws.exr_dir.mkdir(parents=True, exist_ok=True)
    write_capture_json(ws.novel_dir / "views.json", Capture(views=views))
    alpha = np.ones((H, W), np.float32)
    alpha[:, :8] = 0.0  # the left quarter is empty space
    weight = np.zeros((H, W), np.float32)
    weight[:16] = 0.7  # the top half was warped, the bottom half kept the render
    render, refined = np.full((H, W, 3), 0.2, np.float32), np.full((H, W, 3), 0.6, np.float32)
    write_view_exr(ws.exr_dir / "warped.exr", rgb=render, alpha=alpha, depth=np.ones((H, W), np.float32),
                   refined=refined, camera=cam, R=np.eye(3), t=np.zeros(3),
                   refiner_layers={"WarpWeight": weight, "WarpSource": np.zeros((H, W), np.float32)})
    write_view_exr(ws.exr_dir / "plain.exr", rgb=render, alpha=alpha, depth=np.ones((H, W), np.float32),
                   camera=cam, R=np.eye(3), t=np.zeros(3))
    return ws, alpha, weight


def test_warped_only_makes_the_unwarped_pixels_invalid_and_leaves_other_views_alone(tmp_path):
    ws, alpha, weight = _workspace(tmp_path)
    every = {i.view.name: i for i in novel_view_images(ws, True, False)}
    only = {i.view.name: i for i in novel_view_images(ws, True, True)}
    # off (the default): validity is the render's opacity alone, on both views
    np.testing.assert_array_equal(every["warped"].valid, alpha)
    np.testing.assert_array_equal(every["plain"].valid, alpha)
    # on: opaque and warped; a view without a WarpWeight layer keeps its opacity
    np.testing.assert_array_equal(only["warped"].valid, alpha * (weight > 0))
    np.testing.assert_array_equal(only["plain"].valid, alpha)
    # SCR trains on the refined colour either way (0.6 linear, sRGB 203)
    assert int(only["warped"].rgb[0, 0, 0]) == int(every["warped"].rgb[0, 0, 0]) == 203
    # the cells the buffer takes (threshold 0.5, 8x8 cells): the top half's right three quarters
    cells = cell_validity(only["warped"].valid, 0.5)
    expected = np.zeros((4, 4), bool)
    expected[:2, 1:] = True
    np.testing.assert_array_equal(cells, expected)
    assert cell_validity(every["warped"].valid, 0.5).sum() == 12


def test_warped_only_is_a_validated_config_key_off_by_default():
    assert build_config()["scr"].get("warped_only", False) is False
    assert build_config(overrides=["scr.warped_only=true"])["scr"]["warped_only"] is True
    with pytest.raises(ConfigError, match=r"scr\.warped_only: expected true or false"):
        build_config(overrides=["scr.warped_only=maybe"])
