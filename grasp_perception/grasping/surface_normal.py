"""
Approach normal of the surface around the grasp point (second paper, section II-A).

Voxel downsampling, the K nearest points to the grasp point, then a robust
Theil-Sen plane fit. Theil-Sen regresses one coordinate on the two others, which
breaks down on steep surfaces; the fit is therefore done in a local frame whose
Z axis is the points' principal (least-variance) direction, where the surface
is never near vertical.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np


def _check_points(points: np.ndarray, name: str = 'points') -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f'{name} must be (N, 3), got shape {points.shape}')
    if not np.all(np.isfinite(points)):
        raise ValueError(f'{name} contain non-finite values')
    return points


def voxel_downsample(points: np.ndarray, *, voxel_size: float) -> np.ndarray:
    """
    Replace the points of each voxel by their centroid.

    Parameters
    ----------
    points
        (N, 3) float, metres
    voxel_size : float
        Voxel edge in metres; 0 returns the points unchanged.

    Returns
    -------
    (M, 3) float64, M <= N, one point per occupied voxel.

    """
    points = _check_points(points)
    if voxel_size < 0 or not np.isfinite(voxel_size):
        raise ValueError(f'voxel_size must be >= 0, got {voxel_size}')
    if voxel_size == 0 or len(points) == 0:
        return points.copy()
    keys = np.floor(points / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    # bincount sums per voxel an order of magnitude faster than np.add.at.
    sums = np.stack([np.bincount(inverse, weights=points[:, i], minlength=len(counts))
                     for i in range(3)], axis=1)
    return sums / counts[:, None]


def k_nearest(points: np.ndarray, query: np.ndarray, *, k: int) -> np.ndarray:
    """
    Return the ``k`` points nearest to ``query`` (all when fewer), nearest first.

    Parameters
    ----------
    points
        (N, 3) float, metres
    query
        (3,) float, metres
    k
        int, >= 1

    """
    points = _check_points(points)
    if k < 1:
        raise ValueError(f'k must be >= 1, got {k}')
    d2 = np.sum((points - np.asarray(query, dtype=np.float64)) ** 2, axis=1)
    if len(points) > k:
        idx = np.argpartition(d2, k - 1)[:k]
    else:
        idx = np.arange(len(points))
    return points[idx[np.argsort(d2[idx])]]


@dataclass(frozen=True)
class PlaneFit:
    """
    A plane ``normal . (x - point) = 0``.

    ``normal`` is a unit (3,) vector, oriented towards the viewpoint given to
    the fit; ``point`` lies on the plane; ``residual_mad`` is the median absolute
    distance of the fitted points to the plane (metres).
    """

    normal: np.ndarray
    point: np.ndarray
    residual_mad: float

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of (N, 3) points to the plane, positive on the normal's side."""
        return (np.asarray(points, dtype=np.float64) - self.point) @ self.normal

    def intersect_ray(self, direction: np.ndarray, origin: np.ndarray | None = None
                      ) -> np.ndarray | None:
        """Point where the ray ``origin + t direction`` (t > 0) meets the plane, or None."""
        origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        direction = np.asarray(direction, dtype=np.float64)
        denom = direction @ self.normal
        if abs(denom) < 1e-6 * np.linalg.norm(direction):
            return None
        t = ((self.point - origin) @ self.normal) / denom
        return None if t <= 0 else origin + t * direction


def _orient(normal: np.ndarray, point: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    normal = normal / np.linalg.norm(normal)
    return -normal if (viewpoint - point) @ normal < 0 else normal


def lstsq_plane(points: np.ndarray, *, viewpoint: np.ndarray | None = None) -> PlaneFit:
    """
    Least-squares (PCA) plane: the baseline the Theil-Sen fit is compared with.

    Parameters
    ----------
    points
        (N, 3) float, metres, N >= 3
    viewpoint : (3,) float, optional
        The normal is oriented towards it (default: the camera origin).

    """
    points = _check_points(points)
    if len(points) < 3:
        raise ValueError(f'a plane needs at least 3 points, got {len(points)}')
    viewpoint = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    centre = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - centre, full_matrices=False)
    if s[1] < 1e-9:
        raise ValueError('points are collinear: no plane')
    normal = _orient(vt[2], centre, viewpoint)
    mad = float(np.median(np.abs((points - centre) @ normal)))
    return PlaneFit(normal, centre, mad)


def _spatial_median(x: np.ndarray, *, iterations: int = 30, tol: float = 1e-5) -> np.ndarray:
    """Weiszfeld's geometric median of (M, D) samples."""
    y = np.median(x, axis=0)
    for _ in range(iterations):
        diff = x - y
        w = 1.0 / np.maximum(np.sqrt(np.einsum('ij,ij->i', diff, diff)), 1e-12)
        y_new = w @ x / w.sum()
        step = y_new - y
        y = y_new
        if step @ step < tol * tol:
            break
    return y


def theil_sen_plane(points: np.ndarray, *, n_subsets: int = 300,
                    viewpoint: np.ndarray | None = None, refine: bool = True,
                    rng=None) -> PlaneFit:
    """
    Robust plane by Theil-Sen regression in a local frame.

    The points are rotated into the frame of their principal axes (least
    variance along local Z), so the surface is a function ``z = a x + b y + c``
    far from vertical whatever its tilt to the camera. Each of ``n_subsets``
    random 3-point subsets gives an exact ``(a, b)``; their spatial median
    (the generalised Theil-Sen estimator, as scikit-learn's TheilSenRegressor
    computes it) gives the slope, the median residual gives ``c``.

    Parameters
    ----------
    points
        (N, 3) float, metres, N >= 3
    n_subsets : int
        Random subsets drawn (all of them when N is small).
    viewpoint : (3,) float, optional
        The normal is oriented towards it (default: the camera origin).
    refine : bool
        Refit by least squares the points within 2.5 robust standard deviations
        of the Theil-Sen plane (keeps the robustness, recovers the efficiency).
    rng : None, int or numpy.random.Generator
        Seed or generator of the subset sampling.

    Returns
    -------
    PlaneFit

    """
    points = _check_points(points)
    n = len(points)
    if n < 3:
        raise ValueError(f'a plane needs at least 3 points, got {n}')
    if n_subsets < 1:
        raise ValueError(f'n_subsets must be >= 1, got {n_subsets}')
    viewpoint = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    rng = np.random.default_rng(rng)
    centre = np.median(points, axis=0)
    local = points - centre
    _, s, vt = np.linalg.svd(local, full_matrices=False)
    if s[1] < 1e-9:
        raise ValueError('points are collinear: no plane')
    rot = vt  # rows: local x, y, z (z = least variance)
    q = local @ rot.T
    if n <= 20:
        # Few points: all subsets (or a sample of them) without repeats.
        triples = np.array(list(combinations(range(n), 3)))
        if len(triples) > n_subsets:
            triples = triples[rng.choice(len(triples), n_subsets, replace=False)]
    else:
        # Repeated indices give a zero cross product and are dropped below.
        triples = rng.integers(0, n, size=(n_subsets, 3))
    p0, p1, p2 = q[triples[:, 0]], q[triples[:, 1]], q[triples[:, 2]]
    nrm = np.cross(p1 - p0, p2 - p0)
    nz = nrm[:, 2]
    # Keep well-conditioned subsets: non-degenerate and not near vertical locally.
    good = np.abs(nz) > 0.2 * np.linalg.norm(nrm, axis=1)
    good &= np.abs(nz) > 1e-12
    if good.sum() < 3:
        return lstsq_plane(points, viewpoint=viewpoint)
    slopes = -nrm[good, :2] / nz[good, None]
    ab = _spatial_median(slopes)
    c = np.median(q[:, 2] - q[:, :2] @ ab)
    normal_local = np.array([-ab[0], -ab[1], 1.0])
    normal = rot.T @ normal_local
    point = centre + rot.T @ np.array([0.0, 0.0, c])
    normal = _orient(normal, point, viewpoint)
    if refine:
        normal, point = _refine_on_inliers(points, normal, point, viewpoint)
    mad = float(np.median(np.abs((points - point) @ normal)))
    return PlaneFit(normal, point, mad)


def _refine_on_inliers(points: np.ndarray, normal: np.ndarray, point: np.ndarray,
                       viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Least squares on the points the robust plane explains (within 2.5 robust sigmas).

    Theil-Sen locates the plane despite outliers but is statistically less
    efficient than least squares; refitting its inliers recovers the efficiency.
    """
    r = (points - point) @ normal
    sigma = 1.4826 * np.median(np.abs(r))
    inliers = points[np.abs(r) <= max(2.5 * sigma, 1e-5)]
    if len(inliers) < max(3, len(points) // 3):
        return normal, point
    centre = inliers.mean(axis=0)
    _, s, vt = np.linalg.svd(inliers - centre, full_matrices=False)
    if s[1] < 1e-9:
        return normal, point
    return _orient(vt[2], centre, viewpoint), centre


def fit_plane(points: np.ndarray, *, method: str = 'theil_sen', n_subsets: int = 300,
              viewpoint: np.ndarray | None = None, rng=None) -> PlaneFit:
    """Fit a plane with ``method`` 'theil_sen' (robust) or 'lstsq' (baseline)."""
    if method == 'theil_sen':
        return theil_sen_plane(points, n_subsets=n_subsets, viewpoint=viewpoint, rng=rng)
    if method == 'lstsq':
        return lstsq_plane(points, viewpoint=viewpoint)
    raise ValueError(f"method must be 'theil_sen' or 'lstsq', got {method!r}")
