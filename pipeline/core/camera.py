"""Camera maths shared by every stage (bpy-free).

Conventions (see ../shared/notes/conventions.md, each pinned by tests/test_camera.py):

* Poses are COLMAP world-to-camera: ``x_cam = R @ x_world + t`` with OpenCV camera axes
  (x right, y down, z forward).
* Intrinsics are COLMAP pinhole ``fx, fy, cx, cy`` in pixels with the centre of the top-left
  pixel at (0.5, 0.5) -- the convention Blender shares. OpenCV-style intrinsics (pixel centres
  on integers) need ``cx + 0.5, cy + 0.5``.
* A Blender camera object looks down its local -Z with +Y up:
  ``matrix_world = [[R^T, -R^T t], [0, 1]] @ diag(1, -1, -1, 1)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

# Blender's camera axes expressed in OpenCV camera axes (and back: it is its own inverse).
BLENDER_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
DEFAULT_SENSOR_WIDTH = 36.0


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera in COLMAP's convention (pixel centres at +0.5)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_opencv(self) -> np.ndarray:
        """Intrinsics for OpenCV functions, whose pixel centres lie on integers."""
        K = self.K
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return K

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same camera for an image resized to ``width x height`` (pixel edges kept)."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(int(width), int(height), self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def with_size(self, width: int, height: int) -> "PinholeCamera":
        return replace(self, width=int(width), height=int(height))


def resize_nearest(arr: np.ndarray, width: int, height: int) -> np.ndarray:
    """A per-pixel (or per-cell) map of a view -- depth, mask, error, scene coordinates, up to 4
    channels -- brought to ``width x height`` pixels, nearest neighbour, dtype kept (the map for
    :meth:`PinholeCamera.scaled`)."""
    import cv2

    a = np.asarray(arr)
    if a.shape[:2] == (height, width):
        return a
    out = cv2.resize(np.ascontiguousarray(a, dtype=np.float32), (int(width), int(height)),
                     interpolation=cv2.INTER_NEAREST)
    return out.astype(a.dtype)


def check_rotation(R: np.ndarray, tol: float = 1e-5) -> None:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError("rotation must be a finite 3x3 matrix")
    if np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise ValueError("matrix is not a proper rotation")


def world_to_camera_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(t).reshape(3)
    return M


def camera_to_world_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """OpenCV-axes camera-to-world matrix ``[[R^T, -R^T t], [0, 1]]``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    M = np.eye(4)
    M[:3, :3] = R.T
    M[:3, 3] = -R.T @ t
    return M


def pose_from_camera_to_world(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R, t)`` from an OpenCV-axes camera-to-world matrix."""
    M = np.asarray(M, dtype=np.float64)
    R = M[:3, :3].T.copy()
    t = -R @ M[:3, 3]
    return R, t


def camera_centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -np.asarray(R).T @ np.asarray(t).reshape(3)


def blender_matrix_from_pose(R: np.ndarray, t: np.ndarray, world_from_colmap: np.ndarray | None = None) -> np.ndarray:
    """``matrix_world`` of a Blender camera object for a COLMAP pose.

    ``world_from_colmap`` is the optional rigid up-axis alignment (Blender world = A @ COLMAP world).
    """
    M = camera_to_world_matrix(R, t) @ BLENDER_FROM_OPENCV
    if world_from_colmap is not None:
        M = np.asarray(world_from_colmap, dtype=np.float64) @ M
    return M


def pose_from_blender_matrix(M: np.ndarray, world_from_colmap: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP world-to-camera ``(R, t)`` from a Blender camera's ``matrix_world``.

    Scale in the object matrix is removed (cameras render the same at any object scale).
    """
    M = np.asarray(M, dtype=np.float64)
    if world_from_colmap is not None:
        M = np.linalg.inv(np.asarray(world_from_colmap, dtype=np.float64)) @ M
    rot = M[:3, :3]
    # Orthonormalise: drop object scale and float32 noise (polar decomposition).
    u, _, vt = np.linalg.svd(rot)
    rot = u @ vt
    if np.linalg.det(rot) < 0:
        raise ValueError("camera matrix is mirrored (negative scale)")
    R = np.diag([1.0, -1.0, -1.0]) @ rot.T
    t = -R @ M[:3, 3]
    return R, t


# ---------------------------------------------------------------- Blender camera data parameters

@dataclass(frozen=True)
class BlenderCameraParams:
    """Blender camera data and render settings that reproduce a pinhole camera."""

    lens: float
    sensor_width: float
    sensor_fit: str
    shift_x: float
    shift_y: float
    resolution_x: int
    resolution_y: int
    pixel_aspect_x: float
    pixel_aspect_y: float
    sensor_height: float = 24.0


def blender_params_from_pinhole(cam: PinholeCamera, sensor_width: float = DEFAULT_SENSOR_WIDTH) -> BlenderCameraParams:
    W, H = cam.width, cam.height
    if cam.fy >= cam.fx:
        pax, pay = cam.fy / cam.fx, 1.0
    else:
        pax, pay = 1.0, cam.fx / cam.fy
    return BlenderCameraParams(
        lens=cam.fx * sensor_width / W,
        sensor_width=sensor_width,
        sensor_fit="HORIZONTAL",
        shift_x=(W / 2.0 - cam.cx) / W,
        shift_y=(cam.cy - H / 2.0) * (cam.fx / cam.fy) / W,
        resolution_x=int(W),
        resolution_y=int(H),
        pixel_aspect_x=pax,
        pixel_aspect_y=pay,
    )


def pinhole_from_blender_params(p: BlenderCameraParams, resolution_percentage: float = 100.0) -> PinholeCamera:
    """The pinhole camera Blender renders with (inverse of :func:`blender_params_from_pinhole`)."""
    W = int(round(p.resolution_x * resolution_percentage / 100.0))
    H = int(round(p.resolution_y * resolution_percentage / 100.0))
    ycor = p.pixel_aspect_y / p.pixel_aspect_x
    fit = p.sensor_fit
    if fit == "AUTO":
        horizontal = W * p.pixel_aspect_x >= H * p.pixel_aspect_y
        sensor = p.sensor_width  # AUTO uses sensor_width even when the effective fit is vertical
    elif fit == "HORIZONTAL":
        horizontal, sensor = True, p.sensor_width
    elif fit == "VERTICAL":
        horizontal, sensor = False, p.sensor_height
    else:
        raise ValueError(f"unknown sensor_fit {fit!r}")
    viewfac = W if horizontal else ycor * H
    fx = p.lens * viewfac / sensor
    fy = fx / ycor
    cx = W / 2.0 - p.shift_x * viewfac
    cy = H / 2.0 + p.shift_y * viewfac / ycor
    return PinholeCamera(W, H, fx, fy, cx, cy)


# ---------------------------------------------------------------- projection

def project_points(cam: PinholeCamera, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points; returns pixel coordinates (N, 2) (COLMAP convention) and depths (N,)."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    Xc = X @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.fx * Xc[:, 0] / z + cam.cx
        v = cam.fy * Xc[:, 1] / z + cam.cy
    return np.stack([u, v], axis=1), z


def pixel_rays(cam: PinholeCamera, uv: np.ndarray) -> np.ndarray:
    """Camera-space ray directions with z = 1 for pixel coordinates ``uv`` (COLMAP convention)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))], axis=1)


# ---------------------------------------------------------------- rotations

def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of ``Ra @ Rb^T`` in degrees."""
    c = (np.trace(np.asarray(Ra) @ np.asarray(Rb).T) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q if q[0] >= 0 else -q


def look_at_pose(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose of a camera at ``eye`` looking at ``target`` with world ``up`` on top."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)  # image x to the right, so image y (down) = z cross x points against up
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=0)
    return R, -R @ eye


def alignment_from_up(up: np.ndarray, centre: np.ndarray | None = None) -> np.ndarray:
    """Rigid transform A (4x4) that rotates the unit vector ``up`` onto +Z (Blender's up).

    With ``centre``, the result also moves that point to the origin.
    """
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(u, z)
    s, c = np.linalg.norm(v), float(u @ z)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)
    A = np.eye(4)
    A[:3, :3] = R
    if centre is not None:
        A[:3, 3] = -R @ np.asarray(centre, dtype=np.float64)
    return A
