"""
Geometry steps of the depth segmenter: filling, points, normals, support plane, bin.

Vector images are kept as tuples of three (H, W) float32 planes (x, y, z): per-channel
arithmetic on contiguous planes is several times faster than on (H, W, 3) arrays.
"""
from __future__ import annotations

import cv2
import numpy as np

Planes = tuple[np.ndarray, np.ndarray, np.ndarray]


def fill_invalid(depth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Fill invalid pixels (normalised box convolution) so that filters do not smear NaN.

    Returns
    -------
    z : (H, W) float32 depth, every pixel finite; pixels still empty after three passes
        take the farthest valid depth
    solid : (H, W) bool, ``valid`` plus the small holes (at least half of their 5x5
        neighbourhood valid), which are treated as measured

    """
    z = np.where(valid, depth, 0.0).astype(np.float32)
    if valid.all():
        return z, valid.copy()
    w = valid.astype(np.float32)
    hole = ~valid
    solid = valid.copy()
    for k in (5, 11, 31):
        num = cv2.boxFilter(z * w, -1, (k, k), normalize=False)
        den = cv2.boxFilter(w, -1, (k, k), normalize=False)
        if k == 5:
            solid |= den >= 12.5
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


def point_planes(z: np.ndarray, ray_x: np.ndarray, ray_y: np.ndarray) -> Planes:
    """Points (m, camera optical frame) of depth ``z`` as three (H, W) planes."""
    return z * ray_x, z * ray_y, z


def dot(a: Planes, b: Planes) -> np.ndarray:
    """Return the per-pixel dot product of two plane triples."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def smoothed_normals(points: Planes, *, radius: int) -> Planes:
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


def fit_support_plane(points: np.ndarray, *, threshold: float, iterations: int = 200,
                      max_tilt_deg: float = 12.0, border: np.ndarray | None = None,
                      max_border: float = 0.1, seed: int = 0) -> np.ndarray | None:
    """
    RANSAC plane of the bin floor: a large plane facing the camera with nothing under it.

    The score of a plane is its inlier count minus twice the number of points more than
    ``2 * threshold`` below it.

    Parameters
    ----------
    points : (N, 3) float
        Candidate points, camera optical frame (m).
    threshold : float
        Inlier distance (m).
    iterations : int
        RANSAC hypotheses.
    max_tilt_deg : float
        Planes whose normal is farther than this from the optical axis are skipped
        (bin walls).
    border : (M, 3) float, optional
        Points near the image border: a plane holding more than ``max_border`` of them
        (within half the threshold) is the table around the bin, not its floor.
    max_border : float
        Largest share of ``border`` a floor plane may hold.
    seed : int
        Seed of the hypothesis sampling.

    Returns
    -------
    (4,) float64 ``[a, b, c, d]`` with unit normal towards the camera, so that
    ``points @ [a, b, c] + d`` is the height above the plane (m); None if no plane.

    """
    points = np.asarray(points, dtype=np.float64)
    if border is not None:
        border = np.asarray(border, dtype=np.float64)
    if len(points) < 50:
        return None
    rng = np.random.default_rng(seed)
    test = points[rng.choice(len(points), size=min(len(points), 1000), replace=False)]
    idx = rng.integers(0, len(points), size=(iterations, 3))
    p0, p1, p2 = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    p0 = p0[ok]
    n[n[:, 2] > 0] *= -1
    ok = -n[:, 2] > np.cos(np.deg2rad(max_tilt_deg))
    n, p0 = n[ok], p0[ok]
    if len(n) == 0:
        return None
    d = -np.einsum('ij,ij->i', n, p0)
    res = test @ n.T + d
    # The floor holds many points and has (almost) nothing under it: object tops and
    # planes slanting through the floor leave floor points below them.
    score = (np.abs(res) < threshold).sum(axis=0) - 2.0 * (res < -2.0 * threshold).sum(axis=0)
    if border is not None and len(border) >= 20:
        # Tight: the table lies only about a floor thickness below the floor.
        on_border = (np.abs(border @ n.T + d) < 0.5 * threshold).mean(axis=0)
        if (on_border <= max_border).any():
            score = np.where(on_border <= max_border, score, -np.inf)
    best = int(np.argmax(score))
    plane = np.append(n[best], d[best])
    for tol in (2.0 * threshold, threshold):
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


def bin_footprint(points: Planes, floor: np.ndarray, plane: np.ndarray, *,
                  margin: float) -> np.ndarray | None:
    """
    (H, W) bool: points whose projection on the floor lies inside the bin's footprint.

    The footprint is the minimum-area rectangle of the floor pixels in the plane's
    coordinates, shrunk by ``margin`` (m): the walls stand on its border, the rim and
    anything outside the bin project outside it. None when the floor is too small.
    """
    n = plane[:3]
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    u = points[0] * np.float32(a[0]) + points[1] * np.float32(a[1]) + points[2] * np.float32(a[2])
    v = points[0] * np.float32(b[0]) + points[1] * np.float32(b[1]) + points[2] * np.float32(b[2])
    fl = np.stack([u[floor], v[floor]], axis=1)
    if len(fl) < 20:
        return None
    (cx, cy), (w, h), ang = cv2.minAreaRect(fl[::9].astype(np.float32))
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
    (4,) float64 ``[a, b, c, d]`` as :func:`fit_support_plane` gives it: unit normal
    (base +Z in the camera frame) and ``points @ [a, b, c] + d`` the height (m).

    """
    rot = np.asarray(camera_to_base.rotation, dtype=np.float64)
    t = np.asarray(camera_to_base.translation, dtype=np.float64)
    n = rot.T @ np.array([0.0, 0.0, 1.0])
    p = rot.T @ (np.asarray(bin_center, dtype=np.float64) - t)
    return np.append(n, -n @ p)


def refine_floor_plane(prior: np.ndarray, points: np.ndarray, *, search_m: float = 0.015,
                       max_shift_m: float = 0.02, max_tilt_deg: float = 4.0
                       ) -> np.ndarray:
    """
    Robust plane fit on the points near a prior floor plane (calibration errors).

    Parameters
    ----------
    prior : (4,) float
        Floor plane ``[a, b, c, d]`` (unit normal towards the camera).
    points : (N, 3) float
        Candidate floor points, camera optical frame (m).
    search_m : float
        Points within this of the prior start the fit (m).
    max_shift_m : float
        A fit that moves the floor under the image centre by more than this is refused.
    max_tilt_deg : float
        A fit that tilts the normal by more than this is refused.

    Returns
    -------
    (4,) float64 refined plane, or ``prior`` when too few points support a fit or the fit
    is refused.

    """
    prior = np.asarray(prior, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    plane = prior
    tol = search_m
    for _ in range(4):
        res = points @ plane[:3] + plane[3]
        inl = points[np.abs(res) < tol]
        if len(inl) < 200:
            return prior
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
        n = vt[2] if vt[2] @ prior[:3] > 0 else -vt[2]
        plane = np.append(n, -n @ c)
        r = inl @ n + plane[3]
        # Objects lie above the floor only: the spread below it is the sensor noise.
        below = r[r < 0]
        sigma = np.sqrt(np.mean(below ** 2)) if len(below) > 20 else tol / 3.0
        tol = float(np.clip(2.5 * sigma, 0.002, search_m))
    tilt = np.degrees(np.arccos(np.clip(plane[:3] @ prior[:3], -1.0, 1.0)))
    # Compare the two planes' heights along the optical axis.
    shift = abs(plane[3] / plane[2] - prior[3] / prior[2]) if abs(plane[2]) > 1e-6 else np.inf
    if tilt > max_tilt_deg or shift > max_shift_m:
        return prior
    return plane


def cell_footprint(points: Planes, normals: Planes, valid: np.ndarray, camera_to_base,
                   bin_center: np.ndarray, bin_yaw_deg: float, bin_size: np.ndarray, *,
                   margin: float, search_m: float = 0.03) -> np.ndarray:
    """
    (H, W) bool: points inside the calibrated bin's inner footprint.

    Each wall's position is refined from the steep points found within ``search_m`` of
    its calibrated position (the outer 80th percentile, since object faces next to a
    wall lie inside it), then the footprint is shrunk by ``margin`` (m).

    Parameters
    ----------
    points : (H, W) float32 planes
        Points, camera optical frame (m).
    normals : (H, W) float32 planes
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
    search_m : float
        How far from its calibrated position a wall is looked for (m).

    """
    rot = np.asarray(camera_to_base.rotation, dtype=np.float64)
    t = np.asarray(camera_to_base.translation, dtype=np.float64)
    yaw = np.deg2rad(bin_yaw_deg)
    # Camera frame -> bin frame (floor centre, x along the bin's length, +Z up).
    rz = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0],
                   [0.0, 0.0, 1.0]])
    m = rz @ rot
    o = rz @ (t - np.asarray(bin_center, dtype=np.float64))
    q = [sum(np.float32(m[i, j]) * points[j] for j in range(3)) + np.float32(o[i])
         for i in range(3)]
    up = sum(np.float32(m[2, j]) * normals[j] for j in range(3))
    half = np.asarray(bin_size[:2], dtype=np.float64) / 2.0
    wall_h = float(bin_size[2])
    steep = valid & (np.abs(up) < 0.3) & (q[2] > 0.015) & (q[2] < wall_h - 0.01)
    limits = []
    for axis in (0, 1):
        other = q[1 - axis]
        along = np.abs(other) < half[1 - axis] - 0.02
        for sign in (1.0, -1.0):
            c = sign * q[axis]
            near = steep & along & (np.abs(c - half[axis]) < search_m)
            vals = c[near]
            limits.append(float(np.percentile(vals, 80)) if len(vals) >= 30
                          else float(half[axis]))
    inside = ((q[0] < limits[0] - margin) & (-q[0] < limits[1] - margin)
              & (q[1] < limits[2] - margin) & (-q[1] < limits[3] - margin))
    return inside
