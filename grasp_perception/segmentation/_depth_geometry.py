"""
Geometry steps of the depth segmenter: filling, points, normals, support plane, bin.

Vector images (points, normals) are kept as tuples of three (H, W) float32 channels
(x, y, z): per-channel arithmetic on contiguous arrays is several times faster than on
(H, W, 3) arrays. Planes are (4,) ``[a, b, c, d]``: unit normal towards the camera and
``points @ [a, b, c] + d`` the height above the plane (m).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import cv2
import numpy as np

from ._depth_tuning import DepthSegmenterTuning

#: A vector image: x, y and z channels, each (H, W) float32.
VectorImage = tuple[np.ndarray, np.ndarray, np.ndarray]


def fill_invalid(depth: np.ndarray, valid: np.ndarray, *, tuning: DepthSegmenterTuning
                 ) -> tuple[np.ndarray, np.ndarray]:
    """
    Fill invalid pixels (normalised box convolution) so that filters do not smear NaN.

    Returns
    -------
    z : (H, W) float32 depth, every pixel finite; pixels still empty after the passes
        (``tuning.fill_boxes_px``) take the farthest valid depth
    solid : (H, W) bool, ``valid`` plus the small holes (``tuning.solid_share`` of their
        first box valid), which are treated as measured

    """
    z = np.where(valid, depth, 0.0).astype(np.float32)
    if valid.all():
        return z, valid.copy()
    w = valid.astype(np.float32)
    hole = ~valid
    solid = valid.copy()
    boxes = tuning.fill_boxes_px
    for k in boxes:
        num = cv2.boxFilter(z * w, -1, (k, k), normalize=False)
        den = cv2.boxFilter(w, -1, (k, k), normalize=False)
        if k == boxes[0]:
            solid |= den >= tuning.solid_share * k * k
        fill = hole & (den > 0.5)
        z[fill] = num[fill] / den[fill]
        w[fill] = 1.0
        hole &= ~fill
        if not hole.any():
            break
    if hole.any():
        z[hole] = float(np.max(depth[valid]))
    return z, solid


def rays(shape: tuple[int, int], fx: float, fy: float, cx: float, cy: float
         ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates: ``x`` (1, W) and ``y`` (H, 1) float32."""
    h, w = shape
    x = (np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    y = (np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    return x[None, :], y[:, None]


def camera_points(z: np.ndarray, ray_x: np.ndarray, ray_y: np.ndarray) -> VectorImage:
    """Points (m, camera optical frame) of depth ``z``."""
    return z * ray_x, z * ray_y, z


def dot(a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> np.ndarray:
    """Return the per-pixel dot product of two vector images."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def smoothed_normals(points: VectorImage, *, radius: int) -> VectorImage:
    """
    Compute unit normals facing the camera from central differences of box-filtered points.

    ``radius`` is the half window of the box filter and the half spacing of the
    differences (pixels).
    """
    r = max(int(radius), 1)
    k = (2 * r + 1, 2 * r + 1)
    s = [cv2.boxFilter(p, -1, k, borderType=cv2.BORDER_REPLICATE) for p in points]
    du = [_diff(p, r, 1) for p in s]
    dv = [_diff(p, r, 0) for p in s]
    # dv x du faces the camera for a surface facing it (+X right, +Y down).
    nx = dv[1] * du[2] - dv[2] * du[1]
    ny = dv[2] * du[0] - dv[0] * du[2]
    nz = dv[0] * du[1] - dv[1] * du[0]
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    # Orient towards the camera: n . p < 0.
    sign = np.where(nx * s[0] + ny * s[1] + nz * s[2] > 0, -1.0, 1.0).astype(np.float32)
    inv = sign / np.maximum(norm, 1e-12)
    return nx * inv, ny * inv, nz * inv


def _diff(p: np.ndarray, r: int, axis: int) -> np.ndarray:
    """``p[i + r] - p[i - r]`` along ``axis``, edge-replicated."""
    n = p.shape[axis]
    idx = np.arange(n)
    return (np.take(p, np.minimum(idx + r, n - 1), axis=axis)
            - np.take(p, np.maximum(idx - r, 0), axis=axis))


def fit_support_plane(points: np.ndarray, *, threshold: float, border: np.ndarray,
                      tuning: DepthSegmenterTuning) -> np.ndarray | None:
    """
    RANSAC plane of the bin floor: a large plane facing the camera with nothing under it.

    The score of a plane is its inlier count minus ``tuning.ransac_below_weight`` per
    point more than ``tuning.ransac_below`` thresholds below it; planes whose normal is
    more than ``tuning.ransac_max_tilt_deg`` off the optical axis (bin walls) are skipped.

    Parameters
    ----------
    points : (N, 3) float
        Candidate points, camera optical frame (m).
    threshold : float
        Inlier distance (m).
    border : (M, 3) float
        Points near the image border: a plane holding more than
        ``tuning.border_max_share`` of them (within ``tuning.border_band`` thresholds)
        is the table around the bin, not its floor.
    tuning : DepthSegmenterTuning
        The ``ransac_*`` and ``border_*`` constants.

    Returns
    -------
    (4,) float64 plane (see the module docstring); None if no plane.

    """
    t = tuning
    points = np.asarray(points, dtype=np.float64)
    border = np.asarray(border, dtype=np.float64)
    if len(points) < t.ransac_min_points:
        return None
    rng = np.random.default_rng(t.ransac_seed)
    test = points[rng.choice(len(points), size=min(len(points), t.ransac_test_points),
                             replace=False)]
    idx = rng.integers(0, len(points), size=(t.ransac_iterations, 3))
    p0, p1, p2 = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    p0 = p0[ok]
    n[n[:, 2] > 0] *= -1
    ok = -n[:, 2] > np.cos(np.deg2rad(t.ransac_max_tilt_deg))
    n, p0 = n[ok], p0[ok]
    if len(n) == 0:
        return None
    d = -np.einsum('ij,ij->i', n, p0)
    res = test @ n.T + d
    # The floor holds many points and has (almost) nothing under it: object tops and
    # planes slanting through the floor leave floor points below them.
    score = ((np.abs(res) < threshold).sum(axis=0)
             - t.ransac_below_weight * (res < -t.ransac_below * threshold).sum(axis=0))
    if len(border) >= t.border_min_points:
        on_border = (np.abs(border @ n.T + d) < t.border_band * threshold).mean(axis=0)
        if (on_border <= t.border_max_share).any():
            score = np.where(on_border <= t.border_max_share, score, -np.inf)
    best = int(np.argmax(score))
    plane = np.append(n[best], d[best])
    for band in t.ransac_refit_bands:
        tol = band * threshold
        inl = points[np.abs(points @ plane[:3] + plane[3]) < tol]
        if len(inl) < 3:
            break
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
        nn = vt[2] if vt[2][2] < 0 else -vt[2]
        plane = np.append(nn, -nn @ c)
    return plane


def plane_height(plane: np.ndarray, z: np.ndarray, ray_x: np.ndarray,
                 ray_y: np.ndarray) -> np.ndarray:
    """(H, W) float32 height (m) above ``plane`` of the points of depth ``z``."""
    a, b, c, d = (np.float32(v) for v in plane)
    return z * (a * ray_x + b * ray_y + c) + d


def bin_footprint(points: VectorImage, floor: np.ndarray, plane: np.ndarray, *,
                  margin: float, tuning: DepthSegmenterTuning) -> np.ndarray | None:
    """
    (H, W) bool: points whose projection on the floor lies inside the bin's footprint.

    The footprint is the minimum-area rectangle of the floor pixels in the plane's
    coordinates, shrunk by ``margin`` (m): the walls stand on its border, the rim and
    anything outside the bin project outside it. None when the floor is too small
    (``tuning.footprint_min_points``).
    """
    n = plane[:3]
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    u = points[0] * np.float32(a[0]) + points[1] * np.float32(a[1]) + points[2] * np.float32(a[2])
    v = points[0] * np.float32(b[0]) + points[1] * np.float32(b[1]) + points[2] * np.float32(b[2])
    fl = np.stack([u[floor], v[floor]], axis=1)
    if len(fl) < tuning.footprint_min_points:
        return None
    (cx, cy), (w, h), ang = cv2.minAreaRect(fl[::tuning.footprint_stride].astype(np.float32))
    t = np.deg2rad(ang)
    c, s = np.float32(np.cos(t)), np.float32(np.sin(t))
    du, dv = u - np.float32(cx), v - np.float32(cy)
    lu = du * c + dv * s
    lv = -du * s + dv * c
    return (np.abs(lu) < w / 2 - margin) & (np.abs(lv) < h / 2 - margin)


def cell_floor_plane(camera_to_base, bin_center: np.ndarray) -> np.ndarray:
    """
    Bin floor plane in the camera optical frame from the calibrated cell.

    Parameters
    ----------
    camera_to_base : RigidTransform
        Camera optical frame -> base frame (base +Z up).
    bin_center : (3,) float
        Centre of the bin floor in the base frame (m).

    Returns
    -------
    (4,) float64 plane (see the module docstring): base +Z in the camera frame.

    """
    rot = np.asarray(camera_to_base.rotation, dtype=np.float64)
    t = np.asarray(camera_to_base.translation, dtype=np.float64)
    n = rot.T @ np.array([0.0, 0.0, 1.0])
    p = rot.T @ (np.asarray(bin_center, dtype=np.float64) - t)
    return np.append(n, -n @ p)


def refine_floor_plane(prior: np.ndarray, points: np.ndarray, *,
                       tuning: DepthSegmenterTuning) -> np.ndarray:
    """
    Robust plane fit on the points near a prior floor plane (calibration errors).

    The fit starts on the points within ``tuning.floor_search_m`` of the prior; each
    round's band is a few sigmas of the spread below the last fit (``floor_fit_*``).

    Parameters
    ----------
    prior : (4,) float
        Floor plane (see the module docstring).
    points : (N, 3) float
        Candidate floor points, camera optical frame (m).
    tuning : DepthSegmenterTuning
        The ``floor_*`` constants.

    Returns
    -------
    (4,) float64 refined plane, or ``prior`` when too few points support a fit or the fit
    moves or tilts the floor too far (``tuning.floor_max_shift_m``, ``floor_max_tilt_deg``).

    """
    t = tuning
    prior = np.asarray(prior, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    plane = prior
    tol = t.floor_search_m
    for _ in range(t.floor_fit_rounds):
        res = points @ plane[:3] + plane[3]
        inl = points[np.abs(res) < tol]
        if len(inl) < t.floor_fit_min_points:
            return prior
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
        n = vt[2] if vt[2] @ prior[:3] > 0 else -vt[2]
        plane = np.append(n, -n @ c)
        r = inl @ n + plane[3]
        # Objects lie above the floor only: the spread below it is the sensor noise.
        below = r[r < 0]
        sigma = (np.sqrt(np.mean(below ** 2)) if len(below) > t.floor_fit_noise_points
                 else tol / t.floor_fit_fallback_sigmas)
        tol = float(np.clip(t.floor_fit_band_sigmas * sigma, t.floor_fit_min_band_m,
                            t.floor_search_m))
    tilt = np.degrees(np.arccos(np.clip(plane[:3] @ prior[:3], -1.0, 1.0)))
    # Compare the two planes' heights along the optical axis.
    shift = abs(plane[3] / plane[2] - prior[3] / prior[2]) if abs(plane[2]) > 1e-6 else np.inf
    if tilt > t.floor_max_tilt_deg or shift > t.floor_max_shift_m:
        return prior
    return plane


def cell_footprint(points: VectorImage, normals: VectorImage, valid: np.ndarray,
                   camera_to_base, bin_center: np.ndarray, bin_yaw_deg: float,
                   bin_size: np.ndarray, *, margin: float, tuning: DepthSegmenterTuning
                   ) -> np.ndarray:
    """
    (H, W) bool: points inside the calibrated bin's inner footprint.

    Each wall's position is refined from the steep points found within
    ``tuning.wall_search_m`` of its calibrated position (an outer percentile, since
    object faces next to a wall lie inside it), then the footprint is shrunk by
    ``margin`` (m).

    Parameters
    ----------
    points : VectorImage
        Points, camera optical frame (m).
    normals : VectorImage
        Unit normals, camera optical frame.
    valid : (H, W) bool
        Measured pixels.
    camera_to_base : RigidTransform
        Camera optical frame -> base frame.
    bin_center : (3,) float
        Bin floor centre in the base frame (m).
    bin_yaw_deg : float
        Bin rotation about base +Z (deg).
    bin_size : (3,) float
        Inner length, width and wall height (m).
    margin : float
        Shrink of the footprint (m).
    tuning : DepthSegmenterTuning
        The ``wall_*`` constants and ``steep_max_up``.

    """
    rot = np.asarray(camera_to_base.rotation, dtype=np.float64)
    t = np.asarray(camera_to_base.translation, dtype=np.float64)
    yaw = np.deg2rad(bin_yaw_deg)
    # Camera frame -> bin frame (floor centre, x along the bin's length, +Z up).
    rz = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0],
                   [0.0, 0.0, 1.0]])
    m = rz @ rot
    o = rz @ (t - np.asarray(bin_center, dtype=np.float64))
    # Sums of (H, W) arrays: arrays, though the stubs type ``float32 * array`` as a scalar.
    q = [cast(np.ndarray, sum(np.float32(m[i, j]) * points[j] for j in range(3)))
         + np.float32(o[i]) for i in range(3)]
    up = sum(np.float32(m[2, j]) * normals[j] for j in range(3))
    half = np.asarray(bin_size[:2], dtype=np.float64) / 2.0
    wall_h = float(bin_size[2])
    steep = (valid & (np.abs(up) < tuning.steep_max_up) & (q[2] > tuning.wall_min_height_m)
             & (q[2] < wall_h - tuning.wall_top_margin_m))
    limits = []
    for axis in (0, 1):
        other = q[1 - axis]
        along = np.abs(other) < half[1 - axis] - tuning.wall_corner_margin_m
        for sign in (1.0, -1.0):
            c = sign * q[axis]
            near = steep & along & (np.abs(c - half[axis]) < tuning.wall_search_m)
            vals = c[near]
            limits.append(float(np.percentile(vals, tuning.wall_percentile))
                          if len(vals) >= tuning.wall_min_points else float(half[axis]))
    inside = ((q[0] < limits[0] - margin) & (-q[0] < limits[1] - margin)
              & (q[1] < limits[2] - margin) & (-q[1] < limits[3] - margin))
    return inside
