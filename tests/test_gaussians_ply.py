"""INRIA .ply layout of Gaussian models: round trips, the exact layout other readers expect, bad files."""
from __future__ import annotations

import numpy as np
import pytest
import torch

plyfile = pytest.importorskip("plyfile")  # the reader INRIA's reference code and most tools use

from pipeline.core.errors import InputError
from pipeline.gaussians.model import (GaussianArrays, GaussianModel, nearest_neighbour_distance, ply_property_names,
                                read_ply, read_ply_arrays, sh_dc_to_rgb, write_ply, write_ply_arrays)


def random_arrays(n=7, degree=3, seed=0) -> GaussianArrays:
    rng = np.random.default_rng(seed)
    K = (degree + 1) ** 2
    return GaussianArrays(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        log_scales=rng.normal(-3, 1, size=(n, 3)).astype(np.float32),
        opacity_logits=rng.normal(size=n).astype(np.float32),
        sh=rng.normal(size=(n, K, 3)).astype(np.float32),
    )


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("normals", [True, False])
def test_round_trip_is_exact(tmp_path, degree, normals):
    g = random_arrays(degree=degree)
    path = write_ply_arrays(tmp_path / "m.ply", g, normals=normals)
    back = read_ply_arrays(path)
    assert back.sh_degree == degree
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(back, name), getattr(g, name), err_msg=name)
    assert (back.normals is not None) == normals


def test_written_layout_matches_inria_reader(tmp_path):
    """Property names/order/type as INRIA writes them; f_rest channel-major (read with plyfile)."""
    g = random_arrays(n=5, degree=2)
    K = 9
    # Tag each coefficient with a unique value: 100*k + channel
    g.sh = (100.0 * np.arange(K)[None, :, None] + np.arange(3)[None, None, :] + 1000.0 * np.arange(5)[:, None, None]).astype(np.float32)
    path = write_ply_arrays(tmp_path / "m.ply", g)
    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(24)]
                + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert names == expected == ply_property_names(2)
    assert all(p.val_dtype in ("f4", "<f4", "float32", "float") for p in v.properties)
    assert ply.text is False and ply.byte_order in ("<", "=")
    # INRIA's load_ply: f_rest_* sorted by index, reshaped (N, 3, K-1): channel-major
    rest = np.stack([np.asarray(v[f"f_rest_{i}"]) for i in range(24)], axis=1).reshape(5, 3, K - 1)
    for c in range(3):
        for k in range(1, K):
            np.testing.assert_array_equal(rest[:, c, k - 1], g.sh[:, k, c])
    assert float(v["f_rest_0"][0]) == 100.0  # channel 0, coefficient 1
    assert float(v["f_rest_8"][0]) == 1.0 + 100.0  # channel 1, coefficient 1
    np.testing.assert_array_equal(np.asarray(v["opacity"]), g.opacity_logits)
    np.testing.assert_array_equal(np.stack([np.asarray(v[f"rot_{i}"]) for i in range(4)], 1), g.quats)
    np.testing.assert_array_equal(np.asarray(v["nx"]), 0.0)


def test_reads_file_written_by_plyfile_in_other_order(tmp_path):
    """A file from another tool: no normals, properties in another order, big endian, extra property."""
    g = random_arrays(n=4, degree=1)
    cols = {"x": g.means[:, 0], "y": g.means[:, 1], "z": g.means[:, 2], "opacity": g.opacity_logits}
    rest = g.sh[:, 1:].transpose(0, 2, 1).reshape(4, 9)
    cols.update({f"f_rest_{i}": rest[:, i] for i in range(9)})
    cols.update({f"f_dc_{i}": g.sh[:, 0, i] for i in range(3)})
    cols.update({f"scale_{i}": g.log_scales[:, i] for i in range(3)})
    cols.update({f"rot_{i}": g.quats[:, i] for i in range(4)})
    cols["confidence"] = np.ones(4, np.float32)
    names = sorted(cols, reverse=True)
    rec = np.empty(4, dtype=[(n, ">f4") for n in names])
    for n in names:
        rec[n] = cols[n]
    plyfile.PlyData([plyfile.PlyElement.describe(rec, "vertex")], byte_order=">").write(str(tmp_path / "o.ply"))
    back = read_ply_arrays(tmp_path / "o.ply")
    np.testing.assert_array_equal(back.sh, g.sh)
    np.testing.assert_array_equal(back.means, g.means)
    np.testing.assert_array_equal(back.quats, g.quats)
    assert back.normals is None


def _rewrite_header(src, dst, fn):
    data = src.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    dst.write_bytes(fn(data[:end].decode()).encode() + data[end:])


def test_bad_files_raise_input_error_naming_file(tmp_path):
    good = write_ply_arrays(tmp_path / "good.ply", random_arrays(n=6, degree=1))
    data = good.read_bytes()

    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes(data[:-10])
    with pytest.raises(InputError, match=r"truncated\.ply: truncated"):
        read_ply_arrays(truncated)

    missing = tmp_path / "missing.ply"
    _rewrite_header(good, missing, lambda h: h.replace("property float opacity", "property float opacityX"))
    with pytest.raises(InputError, match=r"missing\.ply: missing Gaussian properties: opacity"):
        read_ply_arrays(missing)

    wrong_sh = tmp_path / "wrong_sh.ply"
    _rewrite_header(good, wrong_sh, lambda h: h.replace("property float f_rest_8\n", "property float extra\n"))
    with pytest.raises(InputError, match=r"wrong_sh\.ply: 8 f_rest properties do not match SH degree"):
        read_ply_arrays(wrong_sh)

    g = random_arrays(n=6, degree=1)
    g.log_scales[3, 1] = np.nan
    nan = write_ply_arrays(tmp_path / "nan.ply", g)
    with pytest.raises(InputError, match=r"nan\.ply: property 'scale_1' has 1 non-finite value\(s\) \(first at vertex 3\)"):
        read_ply_arrays(nan)

    ascii_file = tmp_path / "ascii.ply"
    ascii_file.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    with pytest.raises(InputError, match=r"ascii\.ply: PLY format 'ascii' is not supported"):
        read_ply_arrays(ascii_file)

    not_ply = tmp_path / "image.ply"
    not_ply.write_bytes(b"\x89PNG\r\n")
    with pytest.raises(InputError, match=r"image\.ply: not a PLY file"):
        read_ply_arrays(not_ply)

    with pytest.raises(InputError, match=r"absent\.ply: cannot read file"):
        read_ply_arrays(tmp_path / "absent.ply")


def test_write_is_atomic(tmp_path):
    path = write_ply_arrays(tmp_path / "m.ply", random_arrays(n=3, degree=0))
    before = path.read_bytes()
    bad = random_arrays(n=3, degree=0)
    bad.sh = np.zeros((3, 5, 3), np.float32)  # 5 coefficients: no SH degree
    with pytest.raises(ValueError):
        write_ply_arrays(path, bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]  # no temp file left behind


def test_model_io_and_methods(tmp_path):
    g = random_arrays(n=4, degree=2)
    write_ply_arrays(tmp_path / "m.ply", g)
    model = read_ply(tmp_path / "m.ply")
    assert model.num_gaussians == 4 and model.sh_degree == 2 and model.sh.shape == (4, 9, 3)
    assert model.means.dtype == torch.float32
    params = model.parameters()
    assert set(params) == {"means", "quats", "log_scales", "opacity_logits", "sh"}
    c = model.clone()
    c.means += 1.0
    assert torch.equal(model.means, torch.from_numpy(g.means))  # clone does not share storage
    d = model.to(dtype=torch.float64)
    assert d.sh.dtype == torch.float64 and d.sh_degree == 2
    lower = model.with_sh_degree(0)
    assert lower.sh.shape == (4, 1, 3) and torch.equal(lower.sh[:, 0], model.sh[:, 0])
    write_ply(tmp_path / "again.ply", model)
    assert (tmp_path / "again.ply").read_bytes() == (tmp_path / "m.ply").read_bytes()


def test_from_points_initialiser():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-1, 1, (300, 3))
    rgb = rng.integers(0, 256, (300, 3)).astype(np.uint8)
    model = GaussianModel.from_points(xyz, rgb, sh_degree=3, opacity=0.1)
    D = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    D.sort(axis=1)
    brute = D[:, 1:4].mean(axis=1)
    np.testing.assert_allclose(nearest_neighbour_distance(xyz, 3), brute, rtol=1e-5)
    np.testing.assert_allclose(torch.exp(model.log_scales).numpy(), np.repeat(brute[:, None], 3, 1), rtol=1e-4)
    np.testing.assert_allclose(sh_dc_to_rgb(model.sh[:, 0].numpy()), rgb / 255.0, atol=1e-6)
    assert torch.all(model.sh[:, 1:] == 0)
    np.testing.assert_allclose(torch.sigmoid(model.opacity_logits).numpy(), 0.1, rtol=1e-5)
    np.testing.assert_array_equal(model.quats.numpy(), np.tile([1, 0, 0, 0], (300, 1)))
    np.testing.assert_allclose(model.means.numpy(), xyz, rtol=1e-6)
