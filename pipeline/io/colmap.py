"""COLMAP models <-> :class:`pipeline.core.capture.Capture` (bpy-free), through pycolmap.

Reads binary or text models in the COLMAP 3.x layout (cameras, images, points3D) and the 4.x
layout (plus rigs, frames). Every problem is reported as :class:`pipeline.core.errors.InputError`
naming the file: nothing is returned (so nothing gets built) until the whole model validated.

Distorted camera models are kept in ``View.camera_model`` / ``View.camera_params`` (so export
writes them back unchanged) while ``View.camera`` holds their pinhole part, which is what a
Blender camera can show; :func:`read_model` returns a warning that says what was approximated.
:func:`undistort_model` removes the distortion from the images with pycolmap instead.
"""
from __future__ import annotations

import math
import os
import re
import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.camera import PinholeCamera, project_points, quat_wxyz_to_matrix
from ..core.capture import Capture, View
from ..core.errors import InputError

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
MODEL_PARTS = ("cameras", "images", "points3D")
COLMAP4_PARTS = ("rigs", "frames")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".bmp", ".webp")
# COLMAP stores sizes unsigned: a negative width in cameras.txt comes back as 2**64 - 5. No real
# image is wider than this (Blender's resolution stops at 65536).
MAX_IMAGE_SIDE = 1 << 20


def _signed64(value: int) -> int:
    """An unsigned 64-bit size as the signed number the user wrote (-5, not 18446744073709551611)."""
    value = int(value)
    return value - (1 << 64) if value >= 1 << 63 else value


def _pycolmap():
    import pycolmap  # imported lazily: Blender's UI thread only needs it when a model is read

    return pycolmap


# ---------------------------------------------------------------- locating a model


@dataclass(frozen=True)
class ModelFiles:
    """The files of one COLMAP model folder."""

    folder: Path
    binary: bool
    files: dict  # part name ("cameras", ...) -> Path; rigs/frames only in the 4.x layout

    @property
    def extension(self) -> str:
        return ".bin" if self.binary else ".txt"


def find_model(path) -> ModelFiles:
    """The model behind ``path``: a model folder, a file in it (e.g. a dropped ``cameras.bin``),
    or a project folder holding ``sparse/0`` or ``sparse``."""
    p = Path(path).expanduser()
    if p.is_file():
        p = p.parent
    if not p.is_dir():
        raise InputError(p, "no such COLMAP model folder")
    candidates = [p, p / "sparse" / "0", p / "sparse", p / "0"]
    for folder in candidates:
        for binary, ext in ((True, ".bin"), (False, ".txt")):
            if (folder / f"cameras{ext}").is_file():
                return _model_files(folder, binary)
    raise InputError(p / "cameras.bin", "missing: no cameras.bin or cameras.txt in this folder (nor in sparse/0)")


def _model_files(folder: Path, binary: bool) -> ModelFiles:
    ext = ".bin" if binary else ".txt"
    files = {}
    for part in MODEL_PARTS:
        f = folder / f"{part}{ext}"
        if not f.is_file():
            raise InputError(f, f"missing: a COLMAP model needs {', '.join(q + ext for q in MODEL_PARTS)}")
        files[part] = f
    present = [part for part in COLMAP4_PARTS if (folder / f"{part}{ext}").is_file()]
    if len(present) == 1:
        other = [q for q in COLMAP4_PARTS if q not in present][0]
        raise InputError(folder / f"{other}{ext}", f"missing: the COLMAP 4 layout needs both rigs{ext} and frames{ext}")
    for part in present:
        files[part] = folder / f"{part}{ext}"
    return ModelFiles(folder, binary, files)


# ---------------------------------------------------------------- reading


def read_model(path, *, image_dir=None) -> tuple[Capture, list[str]]:
    """Read and validate a COLMAP model; returns the capture and warnings for the user.

    ``image_dir`` defaults to an ``images`` folder beside the model (or beside ``sparse``).
    """
    model = find_model(path)
    pycolmap = _pycolmap()
    if model.binary:
        # Before pycolmap: on a truncated points3D.bin it may allocate and loop for minutes.
        _walk_binary(model)
    else:
        _check_text_cameras(model.files["cameras"], pycolmap)
    try:
        rec = pycolmap.Reconstruction()
        if model.binary:
            rec.read_binary(str(model.folder))
        else:
            rec.read_text(str(model.folder))
    except (ValueError, IndexError, RuntimeError, MemoryError, OverflowError) as exc:
        raise _explain_read_failure(model, exc) from None
    capture, warnings = capture_from_reconstruction(rec, model)
    capture.image_dir = str(image_dir) if image_dir is not None else _default_image_dir(model.folder)
    return capture, warnings


def _default_image_dir(folder: Path) -> str | None:
    for up in (folder.parent, folder.parent.parent, folder.parent.parent.parent):
        if (up / "images").is_dir():
            return str(up / "images")
    return None


def pinhole_part(camera, source: str = "") -> tuple[PinholeCamera, str | None]:
    """The pinhole camera (fx, fy, cx, cy) of a pycolmap camera and, for distorted models, a
    warning that says what the pinhole camera leaves out."""
    model = camera.model.name
    if model in ("INVALID",) or camera.is_spherical():
        raise InputError(source, f"camera {camera.camera_id}: model {model} cannot be shown as a Blender pinhole camera")
    params = np.asarray(camera.params, dtype=np.float64)
    for what, size in (("width", camera.width), ("height", camera.height)):
        if not 0 < size <= MAX_IMAGE_SIDE:
            raise InputError(source, f"camera {camera.camera_id}: {what} {_signed64(size)} is not a positive image size "
                                     f"(1..{MAX_IMAGE_SIDE} pixels)")
    if not np.all(np.isfinite(params)):
        raise InputError(source, f"camera {camera.camera_id}: non-finite parameters {params.tolist()}")
    fidx = list(camera.focal_length_idxs())
    pidx = list(camera.principal_point_idxs())
    fx = params[fidx[0]]
    fy = params[fidx[1]] if len(fidx) > 1 else fx
    if fx <= 0 or fy <= 0:
        raise InputError(source, f"camera {camera.camera_id}: focal length must be positive, not {fx}, {fy}")
    pin = PinholeCamera(int(camera.width), int(camera.height), float(fx), float(fy), float(params[pidx[0]]), float(params[pidx[1]]))
    if model in PINHOLE_MODELS:
        return pin, None
    names = [n.strip() for n in camera.params_info.split(",")]
    extra = [f"{names[i]}={params[i]:.6g}" for i in camera.extra_params_idxs()]
    kind = "fisheye projection and " if "FISHEYE" in model else ""
    warning = (
        f"camera {camera.camera_id} ({model}): {kind}distortion {', '.join(extra) or '(none)'} ignored; "
        "Blender shows it as a pinhole camera with the same fx, fy, cx, cy, so the photos do not line up "
        "exactly (enable 'Undistort images' for exact cameras)"
    )
    return pin, warning


def capture_from_reconstruction(rec, model: ModelFiles | None = None) -> tuple[Capture, list[str]]:
    """A :class:`Capture` from a pycolmap reconstruction (validated: finite poses, known models)."""
    files = model.files if model is not None else {}
    cam_file = files.get("cameras", "")
    img_file = files.get("images", "")
    warnings: list[str] = []
    pinholes = {}
    for cid in sorted(rec.cameras.keys()):
        cam = rec.cameras[cid]
        pin, warning = pinhole_part(cam, cam_file)
        pinholes[cid] = (pin, cam.model.name, tuple(float(x) for x in cam.params))
        if warning:
            warnings.append(warning)
    views = []
    skipped = 0
    for iid in sorted(rec.images.keys()):
        img = rec.images[iid]
        if not img.has_pose:
            skipped += 1
            continue
        if img.camera_id not in pinholes:
            raise InputError(img_file, f"image {img.name!r} uses camera {img.camera_id}, which is not in {Path(str(cam_file)).name}")
        pose = img.cam_from_world()
        xyzw = np.asarray(pose.rotation.quat, dtype=np.float64)
        t = np.asarray(pose.translation, dtype=np.float64)
        if not (np.all(np.isfinite(xyzw)) and np.all(np.isfinite(t))) or np.linalg.norm(xyzw) < 1e-12:
            raise InputError(img_file, f"image {img.name!r} (id {iid}) has a non-finite pose")
        # Written quaternions are rounded (not unit): normalise so R is a rotation to 1e-15.
        R = quat_wxyz_to_matrix(np.roll(xyzw, 1))
        pin, model_name, params = pinholes[img.camera_id]
        view = View(name=img.name, camera=pin, R=R, t=t, image_path=img.name, image_id=int(iid),
                    camera_id=int(img.camera_id), camera_model=model_name, camera_params=params)
        try:
            view.validate()
        except ValueError as exc:
            raise InputError(img_file, str(exc)) from None
        views.append(view)
    if skipped:
        warnings.append(f"{skipped} image(s) without a pose were left out")
    if not views:
        raise InputError(img_file, "no image with a pose")

    n = rec.num_points3D()
    ids = np.fromiter(rec.points3D.keys(), dtype=np.int64, count=n)
    ids.sort()
    points = np.empty((n, 3))
    colors = np.empty((n, 3), dtype=np.uint8)
    errors = np.empty(n)
    counts = np.empty(n, dtype=np.int32)
    tracks = []
    for i, pid in enumerate(ids.tolist()):
        p = rec.points3D[pid]
        points[i] = p.xyz
        colors[i] = p.color
        errors[i] = p.error
        track_ids = [el.image_id for el in p.track.elements]
        counts[i] = len(track_ids)
        tracks.append(track_ids)
    if n and not np.all(np.isfinite(points)):
        bad = int(ids[np.flatnonzero(~np.all(np.isfinite(points), axis=1))[0]])
        raise InputError(files.get("points3D", ""), f"point {bad} has a non-finite position")
    capture = Capture(views=views, points=points, colors=colors, point_ids=ids, observation_counts=counts,
                      point_errors=errors, tracks=tracks, source=str(model.folder) if model else "")
    return capture, warnings


# ---------------------------------------------------------------- validation details


def _check_text_cameras(path: Path, pycolmap) -> None:
    known = set(pycolmap.CameraModelId.__members__) - {"INVALID"}
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            if len(tokens) < 4:
                raise InputError(path, f"line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
            if tokens[1] not in known:
                raise InputError(path, f"line {lineno}: unknown camera model {tokens[1]!r} (known: {', '.join(sorted(known))})")
            for what, token in (("width", tokens[2]), ("height", tokens[3])):
                try:
                    size = int(token)
                except ValueError:
                    raise InputError(path, f"line {lineno}: camera {tokens[0]}: {what} {token!r} is not a whole number") from None
                if not 0 < size <= MAX_IMAGE_SIDE:
                    raise InputError(path, f"line {lineno}: camera {tokens[0]}: {what} {size} is not a positive image size "
                                           f"(1..{MAX_IMAGE_SIDE} pixels)")
            try:
                params = [float(x) for x in tokens[4:]]
            except ValueError:
                raise InputError(path, f"line {lineno}: camera {tokens[0]}: a parameter is not a number") from None
            if not all(math.isfinite(x) for x in params):
                raise InputError(path, f"line {lineno}: camera {tokens[0]}: non-finite parameters {params}")


def _explain_read_failure(model: ModelFiles, exc: Exception) -> InputError:
    """Name the file and the problem behind a pycolmap read error."""
    try:
        if model.binary:
            _walk_binary(model)
        else:
            _scan_text(model)
    except InputError as found:
        return found
    message = str(exc).strip() or type(exc).__name__
    m = re.search(r"Image with ID (\d+) does not exist", message)
    if m:
        return InputError(model.files["points3D"], f"a point's track refers to image {m.group(1)}, which is not in {model.files['images'].name}")
    m = re.search(r"Camera with ID (\d+) does not exist", message)
    if m:
        return InputError(model.files["images"], f"an image refers to camera {m.group(1)}, which is not in {model.files['cameras'].name}")
    return InputError(model.folder, f"pycolmap cannot read this model: {message}")


def _scan_text(model: ModelFiles) -> None:
    images = model.files["images"]
    image_ids = set()
    with open(images, encoding="utf-8", errors="replace") as f:
        lines = [ln for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
    # Two lines per image; a pose line has 10 tokens (ID, QW..QZ, TX..TZ, CAMERA_ID, NAME).
    for k in range(0, len(lines), 2):
        tokens = lines[k].split(maxsplit=9)
        if len(tokens) < 10:
            raise InputError(images, f"image entry {k // 2 + 1}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        try:
            values = [float(x) for x in tokens[1:8]]
        except ValueError:
            raise InputError(images, f"image {tokens[9].strip()!r}: pose is not a number") from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(images, f"image {tokens[9].strip()!r} (id {tokens[0]}) has a non-finite pose")
        image_ids.add(int(tokens[0]))
    points = model.files["points3D"]
    with open(points, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            for image_id in tokens[8::2]:
                if int(image_id) not in image_ids:
                    raise InputError(points, f"line {lineno}: point {tokens[0]} refers to image {image_id}, which is not in {images.name}")


class _Reader:
    """Bounds-checked little-endian reads from one binary model file."""

    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def take(self, fmt: str, what: str):
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise InputError(self.path, f"truncated: {what} needs bytes {self.pos}..{self.pos + size}, the file has {len(self.data)}")
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, size: int, what: str):
        if self.pos + size > len(self.data):
            raise InputError(self.path, f"truncated: {what} needs bytes {self.pos}..{self.pos + size}, the file has {len(self.data)}")
        self.pos += size

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise InputError(self.path, f"truncated: {what} has no end")
        s = self.data[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return s

    def count(self, what: str, min_record: int) -> int:
        """A uint64 entry count, checked against the bytes left (each entry takes ``min_record``
        bytes at least) before anything is allocated for it."""
        (num,) = self.take("<Q", f"the {what} count")
        left = len(self.data) - self.pos
        if num * min_record > left:
            raise InputError(self.path, f"truncated or corrupt: the header says {num} {what}s, which need at least "
                                        f"{num * min_record} bytes, the file has {left} after the count")
        return num

    def finish(self):
        if self.pos != len(self.data):
            raise InputError(self.path, f"{len(self.data) - self.pos} unexpected bytes after the last entry")


def _walk_binary(model: ModelFiles) -> None:
    """Walk the binary files' layout (COLMAP's documented format) to find what is wrong."""
    pycolmap = _pycolmap()
    nparams = {}
    for name in pycolmap.CameraModelId.__members__:
        if name != "INVALID":
            mid = pycolmap.CameraModelId.__members__[name]
            nparams[int(mid.value)] = (name, len(pycolmap.Camera.create_from_model_name(1, name, 1.0, 2, 2).params))
    r = _Reader(model.files["cameras"])
    num = r.count("camera", 24)
    camera_ids = set()
    for k in range(num):
        cid, mid, w, h = r.take("<IiQQ", f"camera {k + 1} of {num}")
        if mid not in nparams:
            raise InputError(r.path, f"camera {cid}: unknown camera model id {mid}")
        for what, size in (("width", w), ("height", h)):
            if not 0 < size <= MAX_IMAGE_SIDE:
                raise InputError(r.path, f"camera {cid}: {what} {_signed64(size)} is not a positive image size "
                                         f"(1..{MAX_IMAGE_SIDE} pixels)")
        r.skip(8 * nparams[mid][1], f"camera {cid}'s parameters")
        camera_ids.add(cid)
    r.finish()

    r = _Reader(model.files["images"])
    num = r.count("image", 73)  # id, pose, camera id, an empty name, the point count
    image_ids = set()
    for k in range(num):
        values = r.take("<I7dI", f"image {k + 1} of {num}")
        name = r.name(f"image {values[0]}'s name")
        if not all(math.isfinite(v) for v in values[1:8]):
            raise InputError(r.path, f"image {name!r} (id {values[0]}) has a non-finite pose")
        if values[8] not in camera_ids:
            raise InputError(r.path, f"image {name!r} uses camera {values[8]}, which is not in cameras.bin")
        (npts,) = r.take("<Q", f"image {name!r}'s point count")
        r.skip(24 * npts, f"image {name!r}'s {npts} 2D points")
        image_ids.add(values[0])
    r.finish()

    r = _Reader(model.files["points3D"])
    num = r.count("point", 51)
    data, size, unpack = r.data, len(r.data), struct.Struct("<Q").unpack_from
    pos, starts, lengths = r.pos, np.empty(num, dtype=np.int64), np.empty(num, dtype=np.int64)
    for k in range(num):  # only the track lengths are read here: 51 fixed bytes, then 8 per element
        if pos + 51 > size:
            r.pos = pos
            r.take("<Q3d3BdQ", f"point {k + 1} of {num}")
        (track_len,) = unpack(data, pos + 43)
        starts[k], lengths[k] = pos + 51, track_len
        pos += 51 + 8 * track_len
        if pos > size:
            (pid,) = unpack(data, starts[k] - 51)
            raise InputError(r.path, f"truncated: point {pid}'s track of {track_len} needs bytes up to {pos}, the file has {size}")
    r.pos = pos
    r.finish()
    if num:
        # Track elements are not 4-byte aligned (51-byte records): gather their image-id bytes.
        elem = np.repeat(starts, lengths) + 8 * (np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths))
        raw = np.frombuffer(data, dtype=np.uint8)
        ids = raw[elem[:, None] + np.arange(4)].copy().view("<u4").reshape(-1)
        known = np.fromiter(image_ids, dtype=np.int64, count=len(image_ids))
        bad = np.flatnonzero(~np.isin(ids, known))
        if len(bad):
            k = int(np.searchsorted(np.cumsum(lengths), bad[0], side="right"))
            (pid,) = unpack(data, starts[k] - 51)
            raise InputError(r.path, f"point {pid} refers to image {int(ids[bad[0]])}, which is not in images.bin")

    if "rigs" in model.files:
        r = _Reader(model.files["rigs"])
        num = r.count("rig", 8)
        for k in range(num):
            rid, nsensors = r.take("<II", f"rig {k + 1} of {num}")
            if nsensors:
                r.take("<iI", f"rig {rid}'s reference sensor")
            for s in range(max(nsensors - 1, 0)):
                *_sensor, has_pose = r.take("<iIB", f"rig {rid}'s sensor {s + 2}")
                if has_pose:
                    r.skip(56, f"rig {rid}'s sensor {s + 2} pose")
        r.finish()

    if "frames" in model.files:
        r = _Reader(model.files["frames"])
        num = r.count("frame", 68)
        for k in range(num):
            fid, _rig = r.take("<II", f"frame {k + 1} of {num}")
            r.skip(56, f"frame {fid}'s pose")
            (ndata,) = r.take("<I", f"frame {fid}'s data count")
            r.skip(16 * ndata, f"frame {fid}'s data ids")
        r.finish()


# ---------------------------------------------------------------- writing


def reconstruction_from_capture(capture: Capture):
    """A pycolmap reconstruction of the capture's views and points.

    Views sharing a ``camera_id`` with identical intrinsics share a COLMAP camera; others get new
    ids. A view keeps its original (possibly distorted) model when ``camera_params`` agree with its
    pinhole ``camera``, else it is written as PINHOLE. Point tracks are written with one 2D
    observation per observing image, placed at the point's reprojection (Blender keeps no keypoints).
    """
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction()
    cameras: dict[int, tuple] = {}
    next_camera = max([v.camera_id or 0 for v in capture.views] + [0]) + 1
    view_camera = []
    for view in capture.views:
        model, params = _colmap_params(view)
        key = (model, params, view.camera.width, view.camera.height)
        cid = view.camera_id
        if cid is None or (cid in cameras and cameras[cid] != key):
            same = [c for c, k in cameras.items() if k == key]
            if same:
                cid = same[0]
            else:
                cid, next_camera = next_camera, next_camera + 1
        if cid not in cameras:
            cameras[cid] = key
            cam = pycolmap.Camera(model=model, width=view.camera.width, height=view.camera.height, params=list(params))
            cam.camera_id = cid
            rec.add_camera_with_trivial_rig(cam)
        view_camera.append(cid)

    used = {v.image_id for v in capture.views if v.image_id is not None}
    next_image = max(list(used) + [0]) + 1
    seen = set()
    image_ids = []
    for view in capture.views:
        iid = view.image_id
        if iid is None or iid in seen:
            while next_image in used or next_image in seen:
                next_image += 1
            iid = next_image
        seen.add(iid)
        image_ids.append(iid)
    id_of = {id(v): i for v, i in zip(capture.views, image_ids)}

    # Observations: per image, the points that see it (reprojected 2D positions).
    n = len(capture.points)
    obs: dict[int, list] = {iid: [] for iid in image_ids}
    original_to_new = {v.image_id: id_of[id(v)] for v in capture.views if v.image_id is not None}
    if capture.tracks is not None:
        for k, track in enumerate(capture.tracks):
            for old in track:
                new = original_to_new.get(int(old))
                if new is not None:
                    obs[new].append(k)
    point_tracks: list[list] = [[] for _ in range(n)]
    for view, iid, cid in zip(capture.views, image_ids, view_camera):
        idx = np.asarray(obs[iid], dtype=np.int64)
        keypoints = np.zeros((0, 2))
        if len(idx):
            keypoints, _ = project_points(view.camera, view.R, view.t, capture.points[idx])
            keypoints = np.nan_to_num(keypoints)
        image = pycolmap.Image(name=view.name, keypoints=keypoints, camera_id=cid, image_id=iid)
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(view.R, dtype=np.float64)), np.asarray(view.t, dtype=np.float64))
        rec.add_image_with_trivial_frame(image, rigid)
        for j, k in enumerate(idx.tolist()):
            point_tracks[k].append(pycolmap.TrackElement(iid, j))

    ids = capture.point_ids if len(capture.point_ids) == n else np.arange(1, n + 1)
    errors = capture.point_errors if len(capture.point_errors) == n else np.zeros(n)
    colors = capture.colors if len(capture.colors) == n else np.zeros((n, 3), dtype=np.uint8)
    taken = set()
    next_point = int(max(ids.max(initial=0), 0)) + 1
    for k in range(n):
        pid = int(ids[k])
        if pid <= 0 or pid in taken:
            pid, next_point = next_point, next_point + 1
        taken.add(pid)
        point = pycolmap.Point3D()
        point.xyz = np.asarray(capture.points[k], dtype=np.float64)
        point.color = np.asarray(colors[k], dtype=np.uint8)
        point.error = float(errors[k])
        point.track = pycolmap.Track(point_tracks[k])
        rec.add_point3D_with_id(pid, point)
    return rec


def _colmap_params(view: View) -> tuple[str, tuple]:
    cam = view.camera
    if view.camera_params:
        pin, _ = _pinhole_of_params(view.camera_model, view.camera_params, cam.width, cam.height)
        if pin is not None and np.allclose([pin.fx, pin.fy, pin.cx, pin.cy], [cam.fx, cam.fy, cam.cx, cam.cy], rtol=0, atol=1e-9):
            return view.camera_model, tuple(view.camera_params)
    if cam.fx == cam.fy:
        return "SIMPLE_PINHOLE", (cam.fx, cam.cx, cam.cy)
    return "PINHOLE", (cam.fx, cam.fy, cam.cx, cam.cy)


def _pinhole_of_params(model: str, params, width: int, height: int):
    pycolmap = _pycolmap()
    try:
        cam = pycolmap.Camera(model=model, width=width, height=height, params=list(params))
        return pinhole_part(cam)
    except Exception:  # noqa: BLE001 -- any mismatch means "write as PINHOLE"
        return None, None


def write_model(capture: Capture, folder, *, binary: bool = True) -> Path:
    """Write the capture as a COLMAP model into ``folder`` (created if needed).

    The files are written to a temporary folder beside it and moved into place one by one, so a
    failed export leaves no half-written file.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rec = reconstruction_from_capture(capture)
    tmp = Path(tempfile.mkdtemp(prefix=".poi_export_", dir=folder))
    try:
        if binary:
            rec.write_binary(str(tmp))
        else:
            rec.write_text(str(tmp))
        for f in sorted(tmp.iterdir()):
            os.replace(f, folder / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


# ---------------------------------------------------------------- undistortion


def undistort_model(model_path, image_dir, output_dir, *, progress=None) -> Path:
    """Undistort a model's images with pycolmap; returns the undistorted model folder
    (``output_dir/sparse``, with the images in ``output_dir/images``)."""
    model = find_model(model_path)
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise InputError(image_dir, "image folder not found (needed to undistort)")
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    pycolmap = _pycolmap()
    try:
        pycolmap.undistort_images(str(output_dir), str(model.folder), str(image_dir))
    except (ValueError, RuntimeError) as exc:
        raise InputError(image_dir, f"undistortion failed: {exc}") from None
    return output_dir / "sparse"
