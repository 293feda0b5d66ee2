"""Novel cameras in real Blender (bpy 5.0): sample into the collection, locks, hand edits, preview
stepping, coverage attribute, COLMAP export read back by pycolmap, bad input leaves the scene as it was.

The scene is built by the real COLMAP path: the 7-Scenes redkitchen poses and a sparse point cloud
back-projected from its depth frames, written as a COLMAP model (pipeline.io.colmap) and imported
with pipeline.blender.capture (mapping cameras ``poi_role = "colmap_camera"``, point cloud
``"colmap_points"`` with its ``observations`` attribute).
"""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.blender import novel_views as bnv
from pipeline.core.camera import rotation_angle_deg
from pipeline.core.errors import InputError
from pipeline.views.sampling import SamplingSettings, sample_novel_views

from test_novel_views import kitchen_capture  # tests/ is on sys.path (pytest rootdir conftest)

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
SETTINGS = dict(count=8, seed=4, max_translation=0.15, max_rotation_deg=10, min_distance=0.3, min_coverage=0.3)


@pytest.fixture(scope="module")
def kitchen(redkitchen):
    return kitchen_capture(redkitchen, frames=range(0, 60, 6))


def build_scene(bpy, capture, folder):
    """Write the capture as a COLMAP model and import it the way the add-on does."""
    from pipeline.blender.capture import import_colmap_model
    from pipeline.io.colmap import write_model

    write_model(capture, folder / "model", binary=True)
    scene = bpy.context.scene
    result = import_colmap_model(folder / "model", scene, point_cloud=True)
    assert len(result.cameras) == len(capture.views) and result.points is not None
    attr = result.points.data.attributes[bnv.OBSERVATIONS_ATTRIBUTE]  # stand-in for real track lengths
    attr.data.foreach_set("value", (np.arange(len(capture.points)) % 5).astype(np.int32))
    return scene


@pytest.fixture
def scene(fresh_bpy, kitchen, tmp_path):
    return build_scene(fresh_bpy, kitchen, tmp_path)


def pose_of(obj, scene):
    v = bnv.view_from_camera_object(obj, scene)
    return v.R, v.t


def test_sampling_fills_the_collection_with_the_pipelines_poses(scene, kitchen):
    cams = bnv.sample_novel_cameras(scene, SamplingSettings(**SETTINGS))
    expected = sample_novel_views(bnv.scene_capture(scene), SamplingSettings(**SETTINGS))
    # the mapping cameras read back from Blender are the capture's (float32 object matrices)
    for back, v in zip(bnv.scene_capture(scene).views, kitchen.views):
        assert back.name == v.name and rotation_angle_deg(back.R, v.R) < 1e-3
        assert np.abs(back.centre - v.centre).max() < 1e-5
    coll = bpy_data().collections[bnv.NOVEL_COLLECTION]
    assert sorted(o.name for o in coll.objects) == sorted(o.name for o in cams) and len(cams) == 8
    assert all(o[bnv.ROLE_KEY] == "novel" for o in cams)
    # Blender round trip of pose and intrinsics (conventions.md)
    for obj, v in zip(bnv.novel_camera_objects(scene), expected):
        back = bnv.view_from_camera_object(obj, scene)
        assert rotation_angle_deg(back.R, v.R) < 1e-4 and np.abs(back.centre - v.centre).max() < 1e-5
        assert back.camera.fx == pytest.approx(v.camera.fx, rel=1e-6)
        assert back.camera.cx == pytest.approx(v.camera.cx, abs=1e-4)


def bpy_data():
    import bpy

    return bpy.data


def test_resample_keeps_locked_cameras(scene):
    cams = bnv.sample_novel_cameras(scene, SamplingSettings(**SETTINGS))
    by_prop, by_flag = cams[2], cams[5]
    by_prop[bnv.LOCK_KEY] = True
    by_flag.lock_location = (True, True, True)
    kept = {o.name: pose_of(o, scene) for o in (by_prop, by_flag)}
    others = {o.name: pose_of(o, scene)[1] for o in cams if o.name not in kept}
    new = bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "seed": 99}))
    now = bnv.novel_camera_objects(scene)
    assert len(now) == 8 and len(new) == 6
    names = {o.name for o in now}
    assert set(kept) <= names
    for name, (R, t) in kept.items():
        R2, t2 = pose_of(bpy_data().objects[name], scene)
        np.testing.assert_allclose(t2, t, atol=1e-6)
    assert all(not np.allclose(pose_of(o, scene)[1], t, atol=1e-3) for o in new for t in others.values())


def test_hand_edits_define_the_novel_set(scene, fresh_bpy):
    bpy = fresh_bpy
    cams = bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "count": 3}))
    coll = bpy.data.collections[bnv.NOVEL_COLLECTION]
    cams[0].name = "my favourite shot"  # renamed: still novel
    bpy.data.objects.remove(cams[1], do_unlink=True)  # deleted: gone
    hand = bpy.data.objects.new("hand placed", bpy.data.cameras.new("hand"))  # no role, in the collection
    coll.objects.link(hand)
    hand.matrix_world = bpy.data.objects[cams[2].name].matrix_world.copy()
    mapping = bnv.mapping_camera_objects(scene)[0]
    coll.objects.link(mapping)  # a mapping camera linked into the collection stays a mapping camera
    elsewhere = bpy.data.objects.new("tagged elsewhere", bpy.data.cameras.new("tagged"))
    elsewhere[bnv.ROLE_KEY] = "novel"
    scene.collection.objects.link(elsewhere)
    names = [o.name for o in bnv.novel_camera_objects(scene)]
    assert sorted(names) == sorted(["my favourite shot", cams[2].name, "hand placed", "tagged elsewhere"])
    added = bnv.add_novel_camera(scene, cams[2].matrix_world, like=mapping)
    assert added.name == "novel_00003" and added[bnv.ROLE_KEY] == "novel"
    assert bnv.view_from_camera_object(added, scene).camera == bnv.view_from_camera_object(mapping, scene).camera


def test_next_and_previous_step_through_the_novel_cameras(scene):
    bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "count": 3}))
    names = [o.name for o in bnv.novel_camera_objects(scene)]
    seen = [bnv.step_novel_camera(scene, 1).name for _ in range(4)]
    assert seen == [names[0], names[1], names[2], names[0]] and scene.camera.name == names[0]
    assert bnv.step_novel_camera(scene, -1).name == names[2]


def test_coverage_attribute_counts_novel_cameras_seeing_each_point(scene, fresh_bpy):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    bpy = fresh_bpy
    cams = bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "count": 4}))
    counts = bnv.update_coverage(scene)
    cloud = bnv.point_cloud_object(scene)
    stored = np.empty(len(cloud.data.vertices), dtype=np.int64)
    cloud.data.attributes[bnv.COVERAGE_ATTRIBUTE].data.foreach_get("value", stored)
    base = np.arange(len(stored)) % 5
    np.testing.assert_array_equal(stored, counts)
    # Independent check with Blender's own projection, on a sample of points.
    idx = np.random.default_rng(0).choice(len(stored), 300, replace=False)
    for k in idx:
        p = Vector(cloud.data.vertices[int(k)].co)
        seen = 0
        for cam in cams:
            s = world_to_camera_view(scene, cam, p)
            seen += (0 <= s.x < 1) and (0 <= s.y < 1) and s.z > 0
        assert stored[k] - base[k] == seen
    assert (stored > base).any() and (stored == base).any()
    # the original observation counts are left alone
    orig = np.empty(len(stored), dtype=np.int64)
    cloud.data.attributes[bnv.OBSERVATIONS_ATTRIBUTE].data.foreach_get("value", orig)
    np.testing.assert_array_equal(orig, base)


def test_export_writes_a_colmap_model_of_the_novel_set(scene, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "count": 3}))
    hand = bnv.add_novel_camera(scene, bnv.novel_camera_objects(scene)[0].matrix_world)
    hand.location.x += 0.05
    bnv.export_novel_colmap(scene, tmp_path / "novel")
    rec = pycolmap.Reconstruction(str(tmp_path / "novel"))
    objs = {o.name: o for o in bnv.novel_camera_objects(scene)}
    assert sorted(img.name for img in rec.images.values()) == sorted(f"{name}.png" for name in objs)
    for img in rec.images.values():
        v = bnv.view_from_camera_object(objs[img.name[:-4]], scene)
        pose = img.cam_from_world()
        assert rotation_angle_deg(pose.rotation.matrix(), v.R) < 1e-4
        np.testing.assert_allclose(pose.translation, v.t, atol=1e-5)
        cam = rec.cameras[img.camera_id]
        assert (cam.width, cam.height) == (640, 480)
        np.testing.assert_allclose(cam.calibration_matrix(), v.camera.K, atol=1e-4)


# ---------------------------------------------------------------- bad input creates nothing

def snapshot(bpy):
    return sorted(o.name for o in bpy.data.objects), sorted(c.name for c in bpy.data.collections)


def test_zero_mapping_cameras_creates_nothing(fresh_bpy):
    bpy = fresh_bpy
    scene = bpy.context.scene
    before = snapshot(bpy)
    with pytest.raises(InputError, match="has no mapping cameras"):
        bnv.sample_novel_cameras(scene, SamplingSettings(count=3))
    assert snapshot(bpy) == before


def test_bounds_that_admit_no_view_leave_the_novel_set_alone(scene, fresh_bpy):
    bpy = fresh_bpy
    bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "count": 3}))
    before = snapshot(bpy)
    poses = [pose_of(o, scene)[1] for o in bnv.novel_camera_objects(scene)]
    with pytest.raises(InputError, match="bounds admit no novel view"):
        bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "box_min": (50, 50, 50),
                                                            "box_max": (51, 51, 51), "max_tries_per_view": 5}))
    assert snapshot(bpy) == before
    np.testing.assert_array_equal([pose_of(o, scene)[1] for o in bnv.novel_camera_objects(scene)], poses)


def test_fisher_without_a_model_starts_nothing(scene, fresh_bpy, tmp_path):
    bpy = fresh_bpy
    before = snapshot(bpy)
    with pytest.raises(InputError, match="Fisher sampling needs a Gaussian model"):
        bnv.start_fisher_job(scene, None, SamplingSettings(count=3), str(tmp_path / "missing.ply"), tmp_path / "job")
    assert snapshot(bpy) == before and not (tmp_path / "job").exists()


# ---------------------------------------------------------------- the add-on's operators (extension enabled in place)

REPO_MODULE = "poi_novel_test"
ADDON = f"bl_ext.{REPO_MODULE}.poi_filter"


@pytest.fixture(scope="module")
def extension(tmp_path_factory):
    import bpy  # first: addon_utils comes with it
    import addon_utils

    repo_dir = tmp_path_factory.mktemp("extensions")
    (repo_dir / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    prefs = bpy.context.preferences
    repo = prefs.extensions.repos.new(name=REPO_MODULE, module=REPO_MODULE, custom_directory=str(repo_dir), source="USER")
    module = addon_utils.enable(ADDON, default_set=True, handle_error=None)
    assert module is not None and hasattr(bpy.types.Scene, "poi_novel_views")
    yield bpy
    addon_utils.disable(ADDON, default_set=True)
    prefs = bpy.context.preferences  # other tests may have reset the preferences meanwhile
    for repo in list(prefs.extensions.repos):
        if repo.module == REPO_MODULE:
            prefs.extensions.repos.remove(repo)


@pytest.fixture
def ui_scene(extension, kitchen, tmp_path):
    bpy = extension
    import addon_utils

    bpy.ops.wm.read_homefile(use_empty=True)
    if not hasattr(bpy.types.Scene, "poi_novel_views"):
        addon_utils.enable(ADDON, default_set=True, handle_error=None)
    scene = build_scene(bpy, kitchen, tmp_path)
    props = scene.poi_novel_views
    props.count, props.seed, props.max_translation, props.min_distance = 5, 1, 0.1, 0.3
    return scene


def test_operators_sample_step_cover_and_export(ui_scene, tmp_path):
    import bpy

    pycolmap = pytest.importorskip("pycolmap")
    scene = ui_scene
    assert bpy.ops.poi.novel_sample() == {"FINISHED"}
    cams = bnv.novel_camera_objects(scene)
    assert len(cams) == 5
    expected = sample_novel_views(bnv.scene_capture(scene), scene.poi_novel_views.sampling_settings())
    np.testing.assert_allclose([bnv.view_from_camera_object(o, scene).t for o in cams], [v.t for v in expected],
                               atol=1e-5)
    assert bpy.ops.poi.novel_step(step=1) == {"FINISHED"} and scene.camera == cams[0]
    assert bpy.ops.poi.novel_step(step=-1) == {"FINISHED"} and scene.camera == cams[-1]
    assert bpy.ops.poi.novel_coverage() == {"FINISHED"}
    assert bnv.COVERAGE_ATTRIBUTE in bnv.point_cloud_object(scene).data.attributes
    scene.poi_novel_views.export_dir = str(tmp_path / "novel")
    assert bpy.ops.poi.novel_export() == {"FINISHED"}
    assert len(pycolmap.Reconstruction(str(tmp_path / "novel")).images) == 5
    cams[0][bnv.LOCK_KEY] = True
    assert bpy.ops.poi.novel_clear(keep_locked=True) == {"FINISHED"}
    assert [o.name for o in bnv.novel_camera_objects(scene)] == [cams[0].name]


def test_operator_bad_input_reports_and_creates_nothing(ui_scene):
    import bpy

    scene = ui_scene
    props = scene.poi_novel_views
    props.use_box, props.box_min, props.box_max = True, (90, 90, 90), (91, 91, 91)
    before = snapshot(bpy)
    with pytest.raises(RuntimeError, match="bounds admit no novel view"):  # bpy.ops turns ERROR reports into this
        bpy.ops.poi.novel_sample()
    props.use_box, props.strategy, props.model_path = False, "fisher", ""
    with pytest.raises(RuntimeError, match="Fisher sampling needs a Gaussian model"):
        bpy.ops.poi.novel_sample()
    assert snapshot(bpy) == before


def test_the_panel_offers_every_strategy_the_pipeline_has(ui_scene):
    """The Strategy menu lists the sampler's strategies, in its order (gaps+neighbourhood included)."""
    from pipeline.views.sampling import STRATEGIES

    props = ui_scene.poi_novel_views
    assert tuple(i.identifier for i in props.bl_rna.properties["strategy"].enum_items) == STRATEGIES
    props.strategy = "gaps+neighbourhood"
    assert props.sampling_settings().strategy == "gaps+neighbourhood"


def test_auto_samples_the_strategy_it_names_and_picks_fisher_only_with_a_model(ui_scene, tmp_path):
    """Strategy Auto on the 10 kitchen cameras: without a Gaussian model file Fisher cannot run, so the
    set is judged as a path (evenly spaced: neighbourhood) and sampled so; with a model file it is
    a sparse set (Fisher, which the operator runs as a background job)."""
    import bpy
    from dataclasses import replace

    scene = ui_scene
    props = scene.poi_novel_views
    props.strategy, props.model_path = "auto", ""
    settings, why = bnv.resolve_auto_strategy(scene, props.sampling_settings(), "")
    assert settings.strategy == "neighbourhood" and why.startswith("10 anchors on a path without gaps"), why
    assert bpy.ops.poi.novel_sample() == {"FINISHED"}
    expected = sample_novel_views(bnv.scene_capture(scene), replace(props.sampling_settings(), strategy="neighbourhood"))
    np.testing.assert_allclose([bnv.view_from_camera_object(o, scene).t for o in bnv.novel_camera_objects(scene)],
                               [v.t for v in expected], atol=1e-5)
    model = tmp_path / "model.ply"
    model.write_bytes(b"ply\n")  # only its presence is read here; the Fisher job reads it
    settings, why = bnv.resolve_auto_strategy(scene, props.sampling_settings(), str(model))
    assert settings.strategy == "fisher" and why == "10 anchors, a sparse set (under 20)", why


@pytest.mark.blender_binary
def test_panel_operators_under_blender_3_4(tmp_path):
    """Debian's Blender 3.4 (legacy add-on): the UI registers and samples with the venv's numpy."""
    import shutil
    import subprocess
    import sys

    blender = shutil.which("blender")
    if blender is None:
        pytest.fail("blender executable not found on PATH (Debian package 'blender')")
    site = next(p for p in sys.path if p.endswith("site-packages") and "venv" in p)
    (tmp_path / "addons").mkdir()
    (tmp_path / "addons" / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    script = tmp_path / "novel.py"
    script.write_text(
        "import sys, bpy\n"
        f"sys.path.insert(0, {str(tmp_path / 'addons')!r}); sys.path.append({site!r})\n"
        "import poi_filter\npoi_filter.register()\n"
        "s = bpy.context.scene\n"
        "try:\n    bpy.ops.poi.novel_sample()\nexcept RuntimeError as e:\n    print('ERR', e)\n"
        "from poi_filter.pipeline.core.camera import look_at_pose, blender_matrix_from_pose\n"
        "from mathutils import Matrix\n"
        "for i in range(3):\n"
        "    cam = bpy.data.objects.new(f'm{i}', bpy.data.cameras.new(f'm{i}')); cam['poi_role'] = 'mapping'\n"
        "    cam.matrix_world = Matrix(blender_matrix_from_pose(*look_at_pose([i * 0.2, 0, 0], [0, 5, 0])).tolist())\n"
        "    s.collection.objects.link(cam)\n"
        "p = s.poi_novel_views; p.count, p.min_distance, p.min_coverage = 4, 0.0, 0.0\n"
        "print('RESULT', bpy.ops.poi.novel_sample(), len(bpy.data.collections['PoI Novel Cameras'].objects))\n"
        "print('STEP', bpy.ops.poi.novel_step(step=1), s.camera.get('poi_role'))\n")
    done = subprocess.run([blender, "-b", "--factory-startup", "-noaudio", "--python-exit-code", "1", "-P", str(script)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "ERR Error: scene 'Scene': has no mapping cameras" in done.stdout
    assert "RESULT {'FINISHED'} 4" in done.stdout and "STEP {'FINISHED'} novel" in done.stdout


def test_stepping_shows_the_gaussian_render_through_the_novel_camera(scene, tmp_path):
    """With a Gaussian object in the scene, the preview renders it (real subprocess) at the camera's size."""
    import torch

    from pipeline.blender.gaussians import import_gaussians
    from pipeline.gaussians.model import GaussianModel, write_ply

    assert bnv.preview_gaussian_render(scene, bnv.mapping_camera_objects(scene)[0]) is None  # no Gaussians yet
    pts = bnv.scene_capture(scene).points[::40]
    write_ply(tmp_path / "g.ply", GaussianModel.from_points(pts, np.full((len(pts), 3), 0.8), sh_degree=0,
                                                            opacity=0.9))
    import_gaussians(tmp_path / "g.ply")
    cams = bnv.sample_novel_cameras(scene, SamplingSettings(**{**SETTINGS, "count": 2}))
    obj = bnv.step_novel_camera(scene, 1)
    assert obj == cams[0] and torch is not None
    rgba = bnv.preview_gaussian_render(scene, obj)
    assert rgba.shape == (480, 640, 4)
    assert rgba[..., 3].mean() > 0.05  # the model covers part of the view

