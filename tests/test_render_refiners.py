"""How the render stage drives a refiner (pipeline.stages.render, pipeline.views.reference): the
geometry request, the references it builds, old image-only backends, and the errors a user sees."""
import numpy as np
import pytest

from pipeline.core.camera import PinholeCamera
from pipeline.core.capture import Capture, View
from pipeline.core.errors import StageError
from pipeline.stages.render import refine_view
from pipeline.views.reference import references_for
from pipeline.views.refine import get_refiner
from pipeline.views.refiner_base import IdentityRefiner, RefineRequest, ReferenceView


def _request(H=6, W=8, refs=()):
    cam = PinholeCamera(W, H, 10.0, 10.0, W / 2, H / 2)
    rng = np.random.default_rng(0)
    return RefineRequest(image=rng.random((H, W, 3), dtype=np.float32), camera=cam, R=np.eye(3), t=np.zeros(3),
                         alpha=np.ones((H, W), np.float32), depth=np.full((H, W), 2.0, np.float32),
                         references=list(refs), name="novel_0000")


def test_identity_and_image_only_backends_go_through_refine_view():
    req = _request()
    out = refine_view(IdentityRefiner(), req)
    np.testing.assert_array_equal(out.image, req.image)
    assert out.layers == {}

    class OldStyle:  # a user backend written before refine_view existed: refine(images, references) only
        uses_references = True

        def __init__(self):
            self.seen = None

        def refine(self, images, references=None):
            self.seen = references
            return [1.0 - im for im in images]

    ref = ReferenceView("frame-000000.color.jpg", 0, np.zeros((6, 8, 3), np.float32), req.camera, np.eye(3), np.zeros(3))
    old = OldStyle()
    out = refine_view(old, _request(refs=[ref]))
    np.testing.assert_allclose(out.image, 1.0 - _request().image)
    assert len(old.seen) == 1 and old.seen[0] is ref.image


def test_a_backend_without_either_method_or_with_a_wrong_size_is_a_clear_error():
    with pytest.raises(StageError, match="has neither refine_view"):
        refine_view(object(), _request())

    class Shrinks(IdentityRefiner):
        name = "shrinks"

        def _refine_batch(self, images, references):
            return [im[:3] for im in images]

    with pytest.raises(StageError, match="'shrinks' returned a .* image for the .* render of novel_0000"):
        refine_view(Shrinks(), _request())


def test_references_are_the_k_nearest_mapping_views_and_none_is_an_error_naming_the_stage(tmp_path):
    from PIL import Image

    cam = PinholeCamera(16, 12, 20.0, 20.0, 8.0, 6.0)
    mapping = []
    for i in range(6):
        path = tmp_path / f"m{i}.png"
        Image.fromarray(np.full((12, 16, 3), 40 * i, np.uint8)).save(path)
        mapping.append(View(f"m{i}.png", cam, np.eye(3), np.array([-0.1 * i, 0.0, 0.0]), image_path=str(path)))
    capture = Capture(views=mapping)
    novel = View("novel_0000", cam, np.eye(3), np.array([-0.32, 0.0, 0.0]), kind="novel")
    warp = get_refiner("warp", k=3)
    refs = references_for(warp, novel, mapping, capture, None)
    assert [r.name for r in refs] == ["m3.png", "m4.png", "m2.png"]  # centres 0.3, 0.4, 0.2 from x = 0.32
    assert refs[0].image.shape == (12, 16, 3) and abs(float(refs[0].image.mean()) - 120 / 255) < 1e-6
    with pytest.raises(StageError, match=r"\[render\] the refiner 'warp' takes its references from the mapping views"):
        references_for(warp, novel, [], capture, None)
    assert references_for(IdentityRefiner(), novel, [], capture, None) == []


def test_a_shared_reference_pool_takes_each_views_nearest_and_at_most_one_reference_per_view():
    """render.reference_pool = "shared": references come from the views that are some novel view's
    nearest, so the reference depths to render are at most one per novel view; each view keeps its
    own nearest first. The names of the chosen references enter the view's render key."""
    from pipeline.stages.render import view_render_key
    from pipeline.views.reference import reference_choice

    cam = PinholeCamera(16, 12, 20.0, 20.0, 8.0, 6.0)
    mapping = [View(f"m{i:02d}.png", cam, np.eye(3), np.array([-0.05 * i, 0.0, 0.0])) for i in range(40)]
    novel = [View(f"novel_{j:04d}", cam, np.eye(3), np.array([-0.5 * j - 0.01, 0.0, 0.0]), kind="novel")
             for j in range(4)]  # centres at x = 0.01, 0.51, 1.01, 1.51: nearest m00, m10, m20, m30
    warp = get_refiner("warp", k=3)
    nearest = reference_choice(warp, novel, mapping, "nearest")
    shared = reference_choice(warp, novel, mapping, "shared")
    assert nearest["novel_0001"] == [10, 11, 9]
    assert sorted({i for refs in nearest.values() for i in refs}) == [0, 1, 2, 9, 10, 11, 19, 20, 21, 29, 30, 31]
    assert shared["novel_0001"] == [10, 20, 0]  # its nearest, then the nearest of the pool {0, 10, 20, 30}
    assert sorted({i for refs in shared.values() for i in refs}) == [0, 10, 20, 30]
    assert all(shared[v.name][0] == nearest[v.name][0] for v in novel)
    with pytest.raises(StageError, match="reference_pool: expected nearest or shared"):
        reference_choice(warp, novel, mapping, "all")
    assert reference_choice(IdentityRefiner(), novel, mapping, "shared") == {}
    key = view_render_key(novel[1], "model", {"refiner": "warp"})
    assert view_render_key(novel[1], "model", {"refiner": "warp"}, ["m10.png", "m00.png", "m20.png"]) != key
