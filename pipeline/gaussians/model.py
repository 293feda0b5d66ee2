"""3D Gaussian Splatting models and the INRIA ``.ply`` layout (torch only where a model is built).

File layout (one ``vertex`` element, float32 properties, binary little endian), as written by the
INRIA reference code and read by most viewers::

    x y z [nx ny nz] f_dc_0..2 f_rest_0..f_rest_{3(K-1)-1} opacity scale_0..2 rot_0..3

* ``K = (d + 1)^2`` SH coefficients per channel for SH degree ``d`` in 0..3;
* ``f_rest`` is channel-major: ``f_rest_{c (K-1) + k}`` is coefficient ``k + 1`` of channel ``c``;
* ``opacity`` is a logit (opacity = sigmoid), ``scale_*`` are log scales, ``rot_*`` is an
  unnormalised quaternion ``w x y z``.

:func:`read_ply_arrays` / :func:`write_ply_arrays` work on numpy only (usable inside Blender without
torch); :func:`read_ply` / :func:`write_ply` convert to and from :class:`GaussianModel`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..core.atomic import atomic_path
from ..core.errors import InputError

if TYPE_CHECKING:
    import torch

SH_C0 = 0.28209479177387814
MAX_SH_DEGREE = 3

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def sh_coeffs_for_degree(degree: int) -> int:
    return (int(degree) + 1) ** 2


def sh_degree_for_coeffs(num_coeffs: int) -> int | None:
    for d in range(MAX_SH_DEGREE + 1):
        if sh_coeffs_for_degree(d) == num_coeffs:
            return d
    return None


def sh_dc_to_rgb(f_dc: np.ndarray) -> np.ndarray:
    """Colour seen from any direction by the DC term alone (clamped to [0, 1])."""
    return np.clip(np.asarray(f_dc) * SH_C0 + 0.5, 0.0, 1.0)


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    return (np.asarray(rgb) - 0.5) / SH_C0


# ---------------------------------------------------------------- numpy-level model

@dataclass
class GaussianArrays:
    """A Gaussian model as numpy float32 arrays (the file's content, no torch needed)."""

    means: np.ndarray           # (N, 3)
    quats: np.ndarray           # (N, 4) wxyz, unnormalised
    log_scales: np.ndarray      # (N, 3)
    opacity_logits: np.ndarray  # (N,)
    sh: np.ndarray              # (N, K, 3), sh[:, 0] = f_dc
    normals: np.ndarray | None = None  # (N, 3) when the file had them

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return sh_degree_for_coeffs(self.sh.shape[1])


def _parse_header(path: Path, data: bytes):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(path, "not a PLY file (no 'ply' magic or no end_header)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise InputError(path, "truncated PLY header")
    header = data[:nl].decode("ascii", errors="replace").splitlines()
    body_start = nl + 1
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in header[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info", "end_header"):
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else None
        elif tok[0] == "element" and len(tok) == 3:
            try:
                count = int(tok[2])
            except ValueError:
                raise InputError(path, f"bad element line {line!r}: the count is not a whole number") from None
            if count < 0:
                raise InputError(path, f"bad element line {line!r}: negative count {count}")
            elements.append((tok[1], count, []))
        elif tok[0] == "property":
            if not elements:
                raise InputError(path, f"property before any element: {line!r}")
            if len(tok) >= 2 and tok[1] == "list":
                raise InputError(path, f"list property {tok[-1]!r} is not part of a Gaussian splat layout")
            if len(tok) != 3 or tok[1] not in _PLY_TYPES:
                raise InputError(path, f"bad property line {line!r}")
            if any(tok[2] == name for name, _ in elements[-1][2]):
                raise InputError(path, f"property {tok[2]!r} appears twice in element {elements[-1][0]!r}")
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        else:
            raise InputError(path, f"unknown PLY header line {line!r}")
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise InputError(path, f"PLY format {fmt!r} is not supported (binary_little_endian expected)")
    return fmt, elements, body_start


def read_ply_arrays(path) -> GaussianArrays:
    """Read an INRIA-layout Gaussian ``.ply``; raises :class:`InputError` naming file and problem."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read file: {exc.strerror or exc}") from None
    fmt, elements, offset = _parse_header(path, data)
    endian = "<" if fmt == "binary_little_endian" else ">"
    vertex = None
    for name, count, props in elements:
        dtype = np.dtype([(p, endian + t) for p, t in props])
        if name == "vertex":
            vertex = (count, dtype)
            break
        offset += count * dtype.itemsize  # skip elements before the vertices
    if vertex is None:
        raise InputError(path, "no 'vertex' element")
    count, dtype = vertex
    if count == 0:
        raise InputError(path, "no Gaussians (element vertex 0): the model is empty; train or export it again")
    names = set(dtype.names or ())
    missing = [p for p in _REQUIRED if p not in names]
    if missing:
        raise InputError(path, f"missing Gaussian properties: {', '.join(missing)}")
    rest = sorted((n for n in names if n.startswith("f_rest_")), key=lambda n: int(n[7:]) if n[7:].isdigit() else -1)
    if rest and [n for n in rest] != [f"f_rest_{i}" for i in range(len(rest))]:
        raise InputError(path, "f_rest_* properties are not numbered 0..n-1")
    if len(rest) % 3 or sh_degree_for_coeffs(len(rest) // 3 + 1) is None:
        raise InputError(path, f"{len(rest)} f_rest properties do not match SH degree 0..3 (expected 0, 9, 24 or 45)")
    need = count * dtype.itemsize
    have = len(data) - offset
    if have < need:
        raise InputError(path, f"truncated: {count} vertices need {need} bytes of data, file has {max(have, 0)} "
                               "(or the header's vertex count is wrong)")
    rec = np.frombuffer(data, dtype=dtype, count=count, offset=offset)

    def cols(*ns):
        return np.stack([np.asarray(rec[n], dtype=np.float32) for n in ns], axis=1) if ns else np.zeros((count, 0), np.float32)

    for n in dtype.names:
        bad = ~np.isfinite(np.asarray(rec[n], dtype=np.float64))
        if bad.any():
            raise InputError(path, f"property {n!r} has {int(bad.sum())} non-finite value(s) (first at vertex {int(np.argmax(bad))})")
    K = len(rest) // 3 + 1
    sh = np.empty((count, K, 3), np.float32)
    sh[:, 0] = cols("f_dc_0", "f_dc_1", "f_dc_2")
    if K > 1:
        sh[:, 1:] = cols(*rest).reshape(count, 3, K - 1).transpose(0, 2, 1)
    normals = cols("nx", "ny", "nz") if {"nx", "ny", "nz"} <= names else None
    return GaussianArrays(
        means=np.ascontiguousarray(cols("x", "y", "z")),
        quats=np.ascontiguousarray(cols("rot_0", "rot_1", "rot_2", "rot_3")),
        log_scales=np.ascontiguousarray(cols("scale_0", "scale_1", "scale_2")),
        opacity_logits=np.ascontiguousarray(np.asarray(rec["opacity"], np.float32)),
        sh=sh,
        normals=normals,
    )


def ply_property_names(sh_degree: int, normals: bool = True) -> list[str]:
    K = sh_coeffs_for_degree(sh_degree)
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else [])
    names += [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(3 * (K - 1))]
    return names + ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]


def write_ply_arrays(path, g: GaussianArrays, normals: bool = True) -> Path:
    """Write ``g`` atomically in the INRIA layout (zero normals unless ``g.normals`` is set)."""
    path = Path(path)
    N, K = g.means.shape[0], g.sh.shape[1]
    degree = sh_degree_for_coeffs(K)
    if degree is None:
        raise ValueError(f"{K} SH coefficients per channel is not a degree 0..3 layout")
    names = ply_property_names(degree, normals)
    table = np.empty((N, len(names)), np.float32)
    col = 0
    for block in (
        g.means,
        (g.normals if g.normals is not None else np.zeros((N, 3))) if normals else None,
        g.sh[:, 0],
        np.asarray(g.sh[:, 1:]).transpose(0, 2, 1).reshape(N, 3 * (K - 1)),
        np.asarray(g.opacity_logits).reshape(N, 1),
        g.log_scales,
        g.quats,
    ):
        if block is None:
            continue
        block = np.asarray(block, np.float32).reshape(N, -1)
        table[:, col:col + block.shape[1]] = block
        col += block.shape[1]
    assert col == len(names)
    header = "ply\nformat binary_little_endian 1.0\n" f"element vertex {N}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(table, dtype="<f4").tobytes())
    return path


# ---------------------------------------------------------------- torch model

def quat_to_rotmat(quats: "torch.Tensor") -> "torch.Tensor":
    """(N, 4) wxyz quaternions (any norm) to (N, 3, 3) rotation matrices (differentiable)."""
    import torch

    q = quats / quats.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(-1, 3, 3)


@dataclass
class GaussianModel:
    """Trainable 3DGS parameters as torch tensors (raw, unconstrained values as in the file).

    ``means`` (N,3); ``quats`` (N,4) wxyz unnormalised; ``log_scales`` (N,3);
    ``opacity_logits`` (N,); ``sh`` (N,(d+1)^2,3) with ``sh[:, 0]`` the DC term; ``sh_degree``.
    """

    means: "torch.Tensor"
    quats: "torch.Tensor"
    log_scales: "torch.Tensor"
    opacity_logits: "torch.Tensor"
    sh: "torch.Tensor"
    sh_degree: int

    PARAMETER_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh")

    def __post_init__(self):
        if sh_coeffs_for_degree(self.sh_degree) != self.sh.shape[1]:
            raise ValueError(f"sh has {self.sh.shape[1]} coefficients, degree {self.sh_degree} needs "
                             f"{sh_coeffs_for_degree(self.sh_degree)}")

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    @property
    def device(self):
        return self.means.device

    def parameters(self) -> dict:
        """Name -> tensor, e.g. for ``torch.optim.Adam([{'params': [v], 'lr': ...} ...])``."""
        return {n: getattr(self, n) for n in self.PARAMETER_NAMES}

    def _map(self, fn) -> "GaussianModel":
        return GaussianModel(**{n: fn(getattr(self, n)) for n in self.PARAMETER_NAMES}, sh_degree=self.sh_degree)

    def to(self, device=None, dtype=None) -> "GaussianModel":
        return self._map(lambda x: x.to(device=device, dtype=dtype))

    def detach(self) -> "GaussianModel":
        return self._map(lambda x: x.detach())

    def clone(self) -> "GaussianModel":
        return self._map(lambda x: x.clone())

    def requires_grad_(self, flag: bool = True) -> "GaussianModel":
        for n in self.PARAMETER_NAMES:
            getattr(self, n).requires_grad_(flag)
        return self

    def subset(self, index) -> "GaussianModel":
        return self._map(lambda x: x[index])

    def with_sh_degree(self, degree: int) -> "GaussianModel":
        """A model with ``degree`` SH bands (extra bands dropped, missing ones zero)."""
        import torch

        K = sh_coeffs_for_degree(degree)
        sh = self.sh[:, :K]
        if sh.shape[1] < K:
            sh = torch.cat([sh, sh.new_zeros(sh.shape[0], K - sh.shape[1], 3)], dim=1)
        return GaussianModel(self.means, self.quats, self.log_scales, self.opacity_logits, sh, int(degree))

    # conversions
    @classmethod
    def from_arrays(cls, g: GaussianArrays, device=None, dtype=None) -> "GaussianModel":
        import torch

        dtype = dtype or torch.float32
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)  # noqa: E731
        return cls(t(g.means), t(g.quats), t(g.log_scales), t(g.opacity_logits), t(g.sh), g.sh_degree)

    def to_arrays(self) -> GaussianArrays:
        a = lambda x: x.detach().to("cpu").float().numpy().copy()  # noqa: E731
        return GaussianArrays(a(self.means), a(self.quats), a(self.log_scales), a(self.opacity_logits), a(self.sh))

    @classmethod
    def from_points(cls, xyz, rgb, *, sh_degree: int = 3, opacity: float = 0.1, scale_factor: float = 1.0,
                    neighbours: int = 3, min_scale: float = 1e-7, device=None) -> "GaussianModel":
        """Initial model from a point cloud (e.g. SfM points), as in 3DGS.

        Isotropic scale = mean distance to the ``neighbours`` nearest other points (times
        ``scale_factor``); identity rotations; opacity ``opacity``; DC colour from ``rgb`` in [0, 1]
        (uint8 input is divided by 255); higher SH bands zero.
        """
        import torch

        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        rgb = np.asarray(rgb)
        rgb = (rgb.astype(np.float64) / 255.0) if rgb.dtype == np.uint8 else rgb.astype(np.float64)
        rgb = rgb.reshape(-1, 3)
        if len(xyz) != len(rgb):
            raise ValueError(f"{len(xyz)} points but {len(rgb)} colours")
        if len(xyz) == 0:
            raise ValueError("no points to initialise Gaussians from")
        dist = nearest_neighbour_distance(xyz, neighbours)
        dist = np.maximum(dist * scale_factor, min_scale)
        N, K = len(xyz), sh_coeffs_for_degree(sh_degree)
        sh = np.zeros((N, K, 3), np.float32)
        sh[:, 0] = rgb_to_sh_dc(rgb)
        quats = np.zeros((N, 4), np.float32)
        quats[:, 0] = 1.0
        logit = float(np.log(opacity / (1.0 - opacity)))
        f = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=device)  # noqa: E731
        return cls(f(xyz), f(quats), f(np.repeat(np.log(dist)[:, None], 3, axis=1)),
                   f(np.full(N, logit)), f(sh), int(sh_degree))


def nearest_neighbour_distance(xyz: np.ndarray, k: int = 3) -> np.ndarray:
    """Mean distance of each point to its ``k`` nearest other points (KD-tree from OpenCV's FLANN)."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    n = len(xyz)
    if n < 2:
        return np.ones(n, np.float64)
    k = min(k, n - 1)
    import cv2

    index = cv2.flann_Index(xyz, dict(algorithm=1, trees=4))  # KD-tree forest
    _, d2 = index.knnSearch(xyz, k + 1, params=dict(checks=64))
    d2 = np.sort(np.asarray(d2, np.float64), axis=1)[:, 1:]  # drop the point itself
    return np.sqrt(np.maximum(d2, 0.0)).mean(axis=1)


def read_ply(path, device=None) -> GaussianModel:
    return GaussianModel.from_arrays(read_ply_arrays(path), device=device)


def write_ply(path, model: GaussianModel, normals: bool = True) -> Path:
    return write_ply_arrays(path, model.to_arrays(), normals=normals)
