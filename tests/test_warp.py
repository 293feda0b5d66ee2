"""The warp refiner's core (pipeline.views.warp) on the demo room's real renders and exact depth.

Nothing is mocked: the novel view is a query view of the demo room (Cycles on the CPU), its
references are its nearest mapping views with their photos and ray-cast depth maps.
"""
import json
import math

import numpy as np
import pytest

from pipeline.core.camera import look_at_pose
from pipeline.core.depth import load_depth
from pipeline.core.errors import ConfigError, InputError, StageError
from pipeline.views.refiner_base import ReferenceView, RefineRequest
from pipeline.views.refiner_base import pose_scores
from pipeline.views.warp import WarpRefiner, WarpSettings, select_references, warp_view

GREY = 0.5  # the stand-in "render": kept pixels are recognisable


def psnr(a, b):
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """The demo room: 24 mapping and 4 query views at 160 x 120, photos as float 0..1, exact depth.
    32 samples per pixel: the walls' photographs hold ~3 texels per pixel at this size, and with 4
    samples each view would alias them differently (26-30 dB for a warp that is geometrically exact)."""
    pytest.importorskip("bpy")
    import cv2

    from pipeline.blender.demo_room import render_synthetic_capture
    from pipeline.core.demo_capture import SyntheticCaptureConfig

    out = tmp_path_factory.mktemp("warp_room")
    cap = render_synthetic_capture(out, SyntheticCaptureConfig(n_mapping=24, n_query=4, width=160, height=120,
                                                               samples=32, gap_views=0))
    images = {v.name: cv2.imread(str(out / v.image_path))[..., ::-1].astype(np.float32) / 255.0 for v in cap.views}
    depths = {v.name: load_depth(cap, v) for v in cap.views}
    mapping = cap.views_of_kind("mapping")
    query = cap.views_of_kind("query")
    return cap, images, depths, mapping, query


def reference(room, i, image=None, depth="exact", camera=None, index=None):
    _, images, depths, mapping, _ = room
    v = mapping[i]
    return ReferenceView(v.name, i if index is None else index, images[v.name] if image is None else image,
                         v.camera if camera is None else camera, v.R, v.t,
                         depths[v.name] if isinstance(depth, str) else depth)


def novel(room, j=0):
    _, images, depths, mapping, query = room
    q = query[j]
    render = np.full(images[q.name].shape, GREY, np.float32)
    return q, render, depths[q.name], images[q.name]


def nearest(room, q, k=4):
    return [reference(room, i) for i in select_references(q, room[3], k)]


# ---------------------------------------------------------------- the demo room: exact depth


def view_dependent_pixels(cam, R, t, depth, margin=0.03):
    """Pixels whose exact 3D point lies on the demo room's view-dependent ("glossy-looking") panel:
    no warp from another viewpoint can reproduce them, by design (the filter's work)."""
    from pipeline.blender.demo_room import GLOSS_PANEL

    (cx, cy, cz), (sx, sy, sz) = GLOSS_PANEL
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64) + 0.5
    d = np.nan_to_num(np.asarray(depth, np.float64))
    x_cam = np.stack([(u - cam.cx) / cam.fx * d, (v - cam.cy) / cam.fy * d, d], -1)
    world = (x_cam - np.asarray(t, np.float64).reshape(3)) @ np.asarray(R, np.float64).reshape(3, 3)
    half = np.array([sx, sy, sz]) / 2 + margin
    return (np.abs(world - np.array([cx, cy, cz])) <= half).all(-1) & (d > 0)


def depth_edge_pixels(depth, ratio=1.05):
    """Pixels within one pixel of a depth step of more than 5 %: Blender's anti-aliased render mixes
    both surfaces there (the room's 2 cm rods are 1-2 px wide at 160 x 120), so no per-pixel depth
    is exact for them."""
    import cv2

    d = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0)
    k = np.ones((3, 3), np.uint8)
    hi, lo = cv2.dilate(d, k), cv2.erode(d, k)
    return (hi > lo * ratio) | (lo <= 0)


def test_warp_with_exact_depth_matches_blender_render(room):
    """A query view warped with its exact depth from its 4 nearest mapping views matches Blender's
    render of that pose to >= 30 dB on the pixels a reference accepts, leaving out the room's
    deliberately view-dependent panel (it looks different from every side, so no warp reproduces
    it; it is there for the filter to reject) and the mixed pixels on depth steps (the thin rods)."""
    results = []
    for j in range(len(room[4])):
        q, render, depth, truth = novel(room, j)
        refined, weight, source = warp_view(render, depth, q.camera, q.R, q.t, nearest(room, q), WarpSettings())
        seen = weight > 0
        assert refined.dtype == np.float32 and weight.dtype == np.float32 and source.dtype == np.int32
        assert refined.shape == truth.shape and weight.shape == source.shape == truth.shape[:2]
        assert ((source >= 0) == seen).all()
        np.testing.assert_array_equal(refined[~seen], render[~seen])
        panel = view_dependent_pixels(q.camera, q.R, q.t, depth)
        ok = seen & ~panel & ~depth_edge_pixels(depth)
        results.append((q.name, psnr(refined[ok], truth[ok]), float(seen.mean()), psnr(render, truth),
                        float(panel.mean())))
    report = ", ".join(f"{n}: {p:.1f} dB on {f * 100:.0f} % warped (grey render {r:.1f} dB, panel {g * 100:.0f} %)"
                       for n, p, f, r, g in results)
    print("warp PSNR against Blender:", report)
    for name, p, frac, _, _ in results:
        assert frac > 0.5, f"{name}: only {frac * 100:.0f} % of the pixels warped ({report})"
        assert p >= 30.0, f"{name}: warp PSNR {p:.2f} dB < 30 dB on the warped pixels ({report})"


def test_best_and_angle_blends(room):
    """Both blends are valid: ``best`` takes exactly the sample of the source reference, ``angle``
    a convex combination of the accepted samples; weight and source do not depend on the blend."""
    q, render, depth, truth = novel(room, 1)
    refs = nearest(room, q)
    ang = warp_view(render, depth, q.camera, q.R, q.t, refs, WarpSettings(blend="angle"))
    best = warp_view(render, depth, q.camera, q.R, q.t, refs, WarpSettings(blend="best"))
    np.testing.assert_array_equal(ang[1], best[1])
    np.testing.assert_array_equal(ang[2], best[2])
    single = {r.index: warp_view(render, depth, q.camera, q.R, q.t, [r], WarpSettings()) for r in refs}
    seen = ang[1] > 0
    lo = np.full(truth.shape, np.inf, np.float32)
    hi = np.full(truth.shape, -np.inf, np.float32)
    for r in refs:
        mask = best[2] == r.index
        np.testing.assert_allclose(best[0][mask], single[r.index][0][mask], atol=1e-6)
        ok = single[r.index][1] > 0
        lo = np.where(ok[..., None], np.minimum(lo, single[r.index][0]), lo)
        hi = np.where(ok[..., None], np.maximum(hi, single[r.index][0]), hi)
        # the weight of a pixel only one reference sees is that reference's w_k, at most 1
        assert (single[r.index][1] <= 1.0).all()
    assert (ang[0][seen] >= lo[seen] - 1e-5).all() and (ang[0][seen] <= hi[seen] + 1e-5).all()
    assert np.isclose(ang[1][seen], sum(single[r.index][1] for r in refs)[seen], atol=1e-5).all()
    p_ang, p_best = psnr(ang[0][seen], truth[seen]), psnr(best[0][seen], truth[seen])
    print(f"{q.name}: angle blend {p_ang:.1f} dB, best {p_best:.1f} dB")
    assert p_ang >= 30.0 and p_best >= 30.0


def test_occluder_in_front_of_a_reference_is_rejected(room):
    """A reference whose depth says something is in front (half the true depth, and the occluder's
    magenta colour in its photo, over its left half) gives none of those pixels its colour: they
    come from the other reference (exactly its sample) or keep the render with weight 0."""
    q, render, depth, _ = novel(room, 0)
    i_a, i_b = select_references(q, room[3], 2)
    a = reference(room, i_a)
    occ_depth = a.depth.copy()
    occ_photo = a.image.copy()
    h, w = occ_depth.shape
    occ_depth[:, : w // 2] *= 0.5
    occ_photo[:, : w // 2] = (1.0, 0.0, 1.0)
    a_occ = reference(room, i_a, image=occ_photo, depth=occ_depth, index=1000)
    b = reference(room, i_b)
    s = WarpSettings()
    only_a = warp_view(render, depth, q.camera, q.R, q.t, [a], s)
    only_occ = warp_view(render, depth, q.camera, q.R, q.t, [a_occ], s)
    only_b = warp_view(render, depth, q.camera, q.R, q.t, [b], s)
    behind = (only_a[1] > 0) & (only_occ[1] == 0)
    assert behind.sum() > 0.1 * behind.size, "the occluder should hide a good part of the view from a"
    refined, weight, source = warp_view(render, depth, q.camera, q.R, q.t, [a_occ, b], s)
    assert not (source[behind] == 1000).any()
    from_b = behind & (source == b.index)
    kept = behind & (source == -1)
    assert from_b.sum() + kept.sum() == behind.sum() and from_b.any()
    np.testing.assert_allclose(refined[from_b], only_b[0][from_b], atol=1e-6)
    np.testing.assert_array_equal(refined[kept], render[kept])
    assert (weight[kept] == 0).all()
    # the occluder's colour leaks nowhere behind it
    magenta = (refined[..., 0] > 0.9) & (refined[..., 1] < 0.1) & (refined[..., 2] > 0.9)
    assert not magenta[behind].any()


def test_pixels_no_reference_sees_keep_the_render(room):
    """References facing away (the mapping view opposite on the ring), a camera behind the novel
    one, and a depth far outside the room: the render is kept, weight 0, source -1."""
    q, render, depth, _ = novel(room, 0)
    mapping = room[3]
    i = select_references(q, mapping, 1)[0]
    away = reference(room, (i + 12) % 24)
    # a camera 1 m behind the query looking backwards
    c = -q.R.T @ q.t
    fwd = q.R[2]
    R_b, t_b = look_at_pose(c - fwd, c - 2 * fwd, up=(0, 0, 1))
    behind = ReferenceView("behind", 99, room[1][mapping[i].name], mapping[i].camera, R_b, t_b, None)
    refined, weight, source = warp_view(render, depth, q.camera, q.R, q.t, [away, behind], WarpSettings())
    seen = weight > 0
    assert seen.mean() < 0.01, f"{seen.mean() * 100:.1f} % warped from views that do not see the query's walls"
    np.testing.assert_array_equal(refined[~seen], render[~seen])
    assert (source[~seen] == -1).all()
    # depth far outside the room: no reference's own depth agrees
    refined, weight, source = warp_view(render, depth * 10.0, q.camera, q.R, q.t, nearest(room, q), WarpSettings())
    assert (weight == 0).all() and (source == -1).all()
    np.testing.assert_array_equal(refined, render)


# ---------------------------------------------------------------- bad inputs


def test_references_of_another_size(room):
    """A reference photo at twice the size (its camera scaled with it) and its depth at the
    original size (resampled nearest to the photo) still warps at >= 30 dB."""
    import cv2

    q, render, depth, truth = novel(room, 2)
    refs = []
    for r in nearest(room, q):
        big = np.clip(cv2.resize(r.image, (320, 240), interpolation=cv2.INTER_CUBIC), 0, 1)
        refs.append(ReferenceView(r.name, r.index, big, r.camera.scaled(320, 240), r.R, r.t, r.depth))
    assert refs[0].depth.shape != refs[0].image.shape[:2]
    base = warp_view(render, depth, q.camera, q.R, q.t, nearest(room, q), WarpSettings())
    refined, weight, source = warp_view(render, depth, q.camera, q.R, q.t, refs, WarpSettings())
    seen = weight > 0
    p = psnr(refined[seen], truth[seen])
    print(f"{q.name}: 2x references {p:.1f} dB on {seen.mean() * 100:.0f} % (same size: "
          f"{psnr(base[0][base[1] > 0], truth[base[1] > 0]):.1f} dB on {(base[1] > 0).mean() * 100:.0f} %)")
    assert abs(seen.mean() - (base[1] > 0).mean()) < 0.05
    assert p >= 30.0


def test_alpha_zero_everywhere_keeps_the_render(room):
    q, render, depth, _ = novel(room, 0)
    render = np.random.default_rng(0).uniform(0, 1, render.shape).astype(np.float32)
    refined, weight, source = warp_view(render, depth, q.camera, q.R, q.t, nearest(room, q), WarpSettings(),
                                        alpha=np.zeros(depth.shape, np.float32))
    np.testing.assert_array_equal(refined, render)
    assert (weight == 0).all() and (source == -1).all()


def test_nan_depth_is_no_depth(room):
    q, render, depth, _ = novel(room, 0)
    d = depth.copy()
    d[:, :40] = np.nan
    d[:10] = 0.0
    d[-10:] = np.inf
    refined, weight, source = warp_view(render, d, q.camera, q.R, q.t, nearest(room, q), WarpSettings())
    hole = ~np.isfinite(d) | (d == 0)
    assert (weight[hole] == 0).all() and (source[hole] == -1).all()
    np.testing.assert_array_equal(refined[hole], render[hole])
    assert (weight[~hole] > 0).mean() > 0.5
    all_nan = warp_view(render, np.full(d.shape, np.nan, np.float32), q.camera, q.R, q.t, nearest(room, q))
    np.testing.assert_array_equal(all_nan[0], render)
    assert (all_nan[1] == 0).all()


def test_no_references_returns_the_render(room):
    q, render, depth, _ = novel(room, 0)
    refined, weight, source = warp_view(render, depth, q.camera, q.R, q.t, [], WarpSettings())
    np.testing.assert_array_equal(refined, render)
    assert (weight == 0).all() and (source == -1).all()
    result = WarpRefiner().refine_view(RefineRequest(render, q.camera, q.R, q.t, median_depth=depth, name=q.name))
    np.testing.assert_array_equal(result.image, render)
    assert json.loads(result.attributes["poiWarpReferences"]) == []


def test_shape_mismatch_names_the_view_and_shapes(room):
    q, render, depth, _ = novel(room, 0)
    refs = nearest(room, q, 1)
    r = WarpRefiner()
    with pytest.raises(InputError, match=r"query_000: render image has shape \(120, 161, 3\), the camera is 160 x 120"):
        r.refine_view(RefineRequest(np.zeros((120, 161, 3), np.float32), q.camera, q.R, q.t,
                                    median_depth=depth, references=refs, name=q.name))
    with pytest.raises(InputError, match=r"query_000: depth has shape \(60, 80\).*\(120, 160\)"):
        r.refine_view(RefineRequest(render, q.camera, q.R, q.t, median_depth=depth[::2, ::2],
                                    references=refs, name=q.name))
    with pytest.raises(InputError, match=r"query_000: alpha has shape \(120, 159\)"):
        r.refine_view(RefineRequest(render, q.camera, q.R, q.t, median_depth=depth, alpha=np.ones((120, 159)),
                                    references=refs, name=q.name))


# ---------------------------------------------------------------- the refiner and its options


def test_refiner_outputs_and_depth_choice(room):
    q, render, depth, truth = novel(room, 3)
    refs = nearest(room, q)
    r = WarpRefiner()
    assert (r.name, r.licence, r.uses_references, r.needs_geometry, r.reference_count) == ("warp", None, True, True, 4)
    res = r.refine_view(RefineRequest(render, q.camera, q.R, q.t, alpha=np.ones(depth.shape, np.float32),
                                      depth=depth * 10.0, median_depth=depth, references=refs, name=q.name))
    direct = warp_view(render, depth, q.camera, q.R, q.t, refs, WarpSettings())
    np.testing.assert_array_equal(res.image, direct[0])
    np.testing.assert_array_equal(res.layers["WarpWeight"], direct[1])
    assert res.layers["WarpSource"].dtype == np.float32
    np.testing.assert_array_equal(res.layers["WarpSource"], direct[2].astype(np.float32))
    assert json.loads(res.attributes["poiWarpReferences"]) == [x.name for x in refs]
    assert json.loads(res.attributes["poiWarpSettings"]) == {
        "k": 4, "depth_tolerance": 0.05, "blend": "angle", "min_depth": 0.05, "depth": "median"}
    # depth="mean" warps with request.depth (here wrong: nothing agrees), median is the fallback
    mean = WarpRefiner(depth="mean").refine_view(RefineRequest(render, q.camera, q.R, q.t, depth=depth * 10.0,
                                                               median_depth=depth, references=refs))
    assert (mean.layers["WarpWeight"] == 0).all()
    fallback = WarpRefiner(depth="mean").refine_view(RefineRequest(render, q.camera, q.R, q.t,
                                                                   median_depth=depth, references=refs))
    np.testing.assert_array_equal(fallback.image, direct[0])
    with pytest.raises(StageError, match="query_003.*depth"):
        r.refine_view(RefineRequest(render, q.camera, q.R, q.t, references=refs, name=q.name))
    with pytest.raises(StageError, match="needs the view's geometry"):
        r.refine([render])


def test_k_option_is_respected(room):
    q, render, depth, _ = novel(room, 0)
    refs = nearest(room, q, 4)
    r = WarpRefiner(k=2)
    assert r.reference_count == 2 and r.settings.k == 2
    res = r.refine_view(RefineRequest(render, q.camera, q.R, q.t, median_depth=depth, references=refs))
    assert json.loads(res.attributes["poiWarpReferences"]) == [x.name for x in refs[:2]]
    used = set(np.unique(res.layers["WarpSource"]).astype(int)) - {-1}
    assert used and used <= {refs[0].index, refs[1].index}


@pytest.mark.parametrize("options, key", [
    ({"k": 0}, "k"), ({"k": 1.5}, "k"), ({"k": True}, "k"), ({"depth_tolerance": 0}, "depth_tolerance"),
    ({"depth_tolerance": "5%"}, "depth_tolerance"), ({"min_depth": float("nan")}, "min_depth"),
    ({"min_depth": -1}, "min_depth"), ({"blend": "mean"}, "blend"), ({"depth": "expected"}, "depth"),
    ({"tolerance": 0.1}, "tolerance"),
])
def test_bad_options_are_rejected(options, key):
    with pytest.raises(ConfigError, match=rf"render\.refiner_options\.{key}: "):
        WarpRefiner(**options)


def test_registry_builds_the_warp_refiner():
    from pipeline.views.refine import get_refiner

    r = get_refiner("warp", k=3, blend="best")
    assert isinstance(r, WarpRefiner) and r.reference_count == 3 and r.settings.blend == "best"


def test_select_references(room):
    from pipeline.views.refine import nearest_reference_view

    _, _, _, mapping, query = room
    for q in query:
        sel = select_references(q, mapping, 4)
        scores = pose_scores(q, mapping)
        assert len(sel) == 4 == len(set(sel))
        assert sel[0] == nearest_reference_view(q, mapping)
        assert list(scores[sel]) == sorted(scores[sel]) and scores[sel].max() <= np.delete(scores, sel).min()
    assert len(select_references(query[0], mapping[:3], 10)) == 3
    with pytest.raises(InputError, match="no mapping views"):
        select_references(query[0], [], 4)
    with pytest.raises(InputError, match="k >= 1"):
        select_references(query[0], mapping, 0)
