"""
Pinhole intrinsics, back-projection and rigid transforms (REP-103 frames).

The camera frame is the optical frame: +X right, +Y down, +Z forward.
Robot frames (``base_link``) are +X forward, +Y left, +Z up.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class CameraIntrinsics:
    """
    Pinhole intrinsics of a distortion-free (rectified) image.

    Parameters
    ----------
    fx, fy : float
        Focal lengths in pixels, both > 0.
    cx, cy : float
        Principal point in pixels.
    width, height : int
        Image size in pixels, both > 0.

    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ('fx', 'fy', 'cx', 'cy'):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ValueError(f'intrinsics {name}={value} is not finite')
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(
                f'intrinsics focal lengths must be > 0, got fx={self.fx}, fy={self.fy}')
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(
                f'intrinsics image size must be > 0, got {self.width}x{self.height}')

    @classmethod
    def from_matrix(cls, k: ArrayLike, width: int, height: int) -> 'CameraIntrinsics':
        """Build from a 3x3 camera matrix (or its 9 row-major values)."""
        k = np.asarray(k, dtype=np.float64).reshape(3, 3)
        return cls(fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]),
                   cy=float(k[1, 2]), width=int(width), height=int(height))

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx],
                         [0.0, self.fy, self.cy],
                         [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(height, width)``."""
        return int(self.height), int(self.width)

    def scaled(self, factor: float) -> 'CameraIntrinsics':
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention)."""
        return CameraIntrinsics(
            fx=self.fx * factor, fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5, cy=(self.cy + 0.5) * factor - 0.5,
            width=int(round(self.width * factor)), height=int(round(self.height * factor)))

    def project(self, points: ArrayLike) -> NDArray[np.float64]:
        """Project (N, 3) camera-frame points (metres) to (N, 2) pixels ``(u, v)``."""
        points = np.asarray(points, dtype=np.float64)
        z = points[..., 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            u = self.fx * points[..., 0] / z + self.cx
            v = self.fy * points[..., 1] / z + self.cy
        return np.stack([u, v], axis=-1)

    def backproject(self, u: ArrayLike, v: ArrayLike, z: ArrayLike) -> NDArray[np.float64]:
        """Back-project pixels ``(u, v)`` at depths ``z`` (metres) to (..., 3) points."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        return np.stack([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z], axis=-1)


def check_depth(depth: ArrayLike, intrinsics: CameraIntrinsics | None = None
                ) -> NDArray[np.float32]:
    """
    Validate a depth image and return it as float32 metres with NaN for invalid.

    Parameters
    ----------
    depth : (H, W) float32/float64 metres (NaN, inf or <= 0 invalid)
        Float depth; integer depth is refused because its unit is ambiguous
        (convert 16UC1 millimetres with :func:`depth_from_millimetres`).
    intrinsics : CameraIntrinsics, optional
        When given, the depth shape must match the intrinsics' image size.

    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f'depth must be (H, W), got shape {depth.shape}')
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f'depth must be float metres, got dtype {depth.dtype}; '
            'use depth_from_millimetres() for 16UC1')
    if intrinsics is not None and depth.shape != intrinsics.shape:
        raise ValueError(
            f'depth has shape {depth.shape}, intrinsics expect {intrinsics.shape}')
    out = depth.astype(np.float32, copy=True)
    out[~np.isfinite(out) | (out <= 0)] = np.nan
    return out


def depth_from_millimetres(depth_mm: ArrayLike) -> NDArray[np.float32]:
    """Convert REP-118 16UC1 depth (millimetres, 0 = invalid) to float32 metres, NaN invalid."""
    depth_mm = np.asarray(depth_mm)
    if depth_mm.ndim != 2 or not np.issubdtype(depth_mm.dtype, np.integer):
        raise ValueError(
            'millimetre depth must be an (H, W) integer array, '
            f'got {depth_mm.dtype} {depth_mm.shape}')
    out = depth_mm.astype(np.float32) * np.float32(1e-3)
    out[depth_mm == 0] = np.nan
    return out


def depth_to_millimetres(depth_m: ArrayLike) -> NDArray[np.uint16]:
    """Convert float metres (NaN invalid) to uint16 millimetres (0 invalid), rounded to 1 mm."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    mm = np.rint(np.nan_to_num(depth_m, nan=0.0) * 1000.0)
    mm[(mm < 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)


def backproject_depth(depth: np.ndarray, intrinsics: CameraIntrinsics,
                      mask: np.ndarray | None = None, *,
                      window: tuple[int, int, int, int] | None = None
                      ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """
    Back-project the valid pixels of a depth image.

    Parameters
    ----------
    depth
        (H, W) float32, metres, NaN = invalid
    intrinsics
        CameraIntrinsics
    mask : (H, W) bool, optional
        Only pixels inside the mask are returned.
    window : (u0, v0, u1, v1) int, optional
        Only pixels with ``u0 <= u < u1`` and ``v0 <= v < v1`` (clipped to the
        image) are returned; only that part of the image is read.

    Returns
    -------
    points : (N, 3) float64, metres, camera optical frame
    pixels : (N, 2) int64, ``(u, v)`` of each point

    """
    if depth.shape != intrinsics.shape:
        raise ValueError(f'depth has shape {depth.shape}, intrinsics expect {intrinsics.shape}')
    if mask is not None and mask.shape != depth.shape:
        raise ValueError(f'mask has shape {mask.shape}, depth {depth.shape}')
    u0, v0 = 0, 0
    if window is not None:
        h, w = depth.shape
        u0, v0 = min(max(int(window[0]), 0), w), min(max(int(window[1]), 0), h)
        u1, v1 = min(max(int(window[2]), u0), w), min(max(int(window[3]), v0), h)
        depth = depth[v0:v1, u0:u1]
        mask = None if mask is None else mask[v0:v1, u0:u1]
    valid = np.isfinite(depth)
    if mask is not None:
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    points = intrinsics.backproject(u + u0, v + v0, depth[v, u])
    return points, np.stack([u + u0, v + v0], axis=1)


def quaternion_to_matrix(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix of a quaternion ``[x, y, z, w]`` (normalised first)."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f'quaternion {q.tolist()} has no direction')
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(r: ArrayLike) -> NDArray[np.float64]:
    """Quaternion ``[x, y, z, w]`` (w >= 0) of a 3x3 rotation matrix."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f'rotation must be (3, 3), got {r.shape}')
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    out = np.asarray(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0 else out


@dataclass(frozen=True)
class RigidTransform:
    """
    A rigid transform ``p_parent = R @ p_child + t``.

    ``camera_to_base`` maps camera-frame points into the base frame.
    """

    rotation: NDArray[np.float64]
    translation: NDArray[np.float64]

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64).reshape(3)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)) or not np.all(np.isfinite(t)):
            raise ValueError(f'invalid rigid transform R={r.tolist()}, t={t.tolist()}')
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) < 0:
            raise ValueError(f'rotation is not orthonormal: {r.tolist()}')
        object.__setattr__(self, 'rotation', r)
        object.__setattr__(self, 'translation', t)

    @classmethod
    def _unchecked(cls, rotation: np.ndarray, translation: np.ndarray) -> 'RigidTransform':
        # Products and inverses of valid transforms need no re-validation (hot path).
        t = object.__new__(cls)
        object.__setattr__(t, 'rotation', rotation)
        object.__setattr__(t, 'translation', translation)
        return t

    @classmethod
    def identity(cls) -> 'RigidTransform':
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_xyz_quat(cls, xyz, quat_xyzw) -> 'RigidTransform':
        """From a translation ``[x, y, z]`` (m) and a quaternion ``[x, y, z, w]``."""
        return cls(quaternion_to_matrix(quat_xyzw), np.asarray(xyz, dtype=np.float64))

    @classmethod
    def from_matrix(cls, m: ArrayLike) -> 'RigidTransform':
        m = np.asarray(m, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f'homogeneous transform must be (4, 4), got {m.shape}')
        return cls(m[:3, :3], m[:3, 3])

    @property
    def matrix(self) -> NDArray[np.float64]:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    @property
    def quaternion(self) -> NDArray[np.float64]:
        """Rotation as ``[x, y, z, w]``."""
        return matrix_to_quaternion(self.rotation)

    def inverse(self) -> 'RigidTransform':
        return RigidTransform._unchecked(self.rotation.T, -self.rotation.T @ self.translation)

    def __matmul__(self, other: 'RigidTransform') -> 'RigidTransform':
        return RigidTransform._unchecked(self.rotation @ other.rotation,
                                         self.rotation @ other.translation + self.translation)

    def apply(self, points: ArrayLike) -> NDArray[np.float64]:
        """Transform (..., 3) points."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def apply_vector(self, vectors: ArrayLike) -> NDArray[np.float64]:
        """Rotate (..., 3) direction vectors (no translation)."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T
