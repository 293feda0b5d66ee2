"""Import speed: a synthetic COLMAP model with 2,000 images and 200,000 points into the bpy module.

Prints seconds (read+validate, Blender build, total) and peak memory. Target: < 10 s on 2 cores.
Usage: .venv/bin/python benchmarks/bench_import.py [--images 2000] [--points 200000]
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make_model(folder: Path, n_images: int, n_points: int, track_len: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500.0, 505.0, 320.0, 240.0])
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    obs_image = rng.integers(1, n_images + 1, size=(n_points, track_len))
    per_image = np.bincount(obs_image.ravel(), minlength=n_images + 1)
    for iid in range(1, n_images + 1):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        image = pycolmap.Image(name=f"img_{iid:05d}.jpg", keypoints=rng.uniform(0, 480, size=(per_image[iid], 2)),
                               camera_id=1, image_id=iid)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(q), rng.normal(size=3)))
    next_idx = np.zeros(n_images + 1, dtype=np.int64)
    xyz = rng.normal(size=(n_points, 3))
    for k in range(n_points):
        elements = []
        for iid in obs_image[k]:
            elements.append(pycolmap.TrackElement(int(iid), int(next_idx[iid])))
            next_idx[iid] += 1
        rec.add_point3D(xyz[k], pycolmap.Track(elements), np.array([k % 256, 128, 64], np.uint8))
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(folder))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=2000)
    ap.add_argument("--points", type=int, default=200_000)
    args = ap.parse_args()
    import bpy

    from pipeline.blender import capture as blender_capture

    from pipeline.io import colmap as colmap_io

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        make_model(Path(tmp) / "m", args.images, args.points)
        print(f"synthetic model written in {time.perf_counter() - t0:.1f} s (not part of the import)")
        bpy.ops.wm.read_factory_settings(use_empty=True)
        t0 = time.perf_counter()
        colmap_io.read_model(Path(tmp) / "m")
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = blender_capture.import_colmap_model(Path(tmp) / "m")
        t_total = time.perf_counter() - t0
        t0 = time.perf_counter()
        blender_capture.export_colmap_model(Path(tmp) / "out")
        t_export = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"images {args.images}, points {args.points}")
    print(f"read + validate (colmap_io.read_model): {t_read:.2f} s")
    print(f"import_colmap_model total: {t_total:.2f} s (Blender build about {t_total - t_read:.2f} s)")
    print(f"export_colmap_model: {t_export:.2f} s")
    print(f"cameras {len(result.cameras)}, points {len(result.points.data.vertices)}, peak RSS {peak:.0f} MiB")


if __name__ == "__main__":
    main()
