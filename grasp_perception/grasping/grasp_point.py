"""
Grasp pixel of a mask: image-moment centroid projected onto the mask's skeleton.

Second paper, section II-A: the centroid of a non-convex mask can fall outside the
object, so it is moved to the closest point of the skeleton of (mask AND valid depth).
"""
from __future__ import annotations

import cv2
import numpy as np
from skimage.morphology import skeletonize


# Crops (pixels) above which the nearest skeleton pixel's clearance is tested on
# its own before the crop's distance transform is computed.
_LARGE_CROP_PX = 4000


def _check_mask(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f'mask must be (H, W), got shape {mask.shape}')
    return mask.astype(bool, copy=False)


def _mask_and_region(mask: np.ndarray, valid: np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(mask, mask & valid)`` as bool arrays; ``valid`` must have the mask's shape."""
    mask = _check_mask(mask)
    if valid is not None and np.shape(valid) != mask.shape:
        raise ValueError(f'valid has shape {np.shape(valid)}, mask {mask.shape}')
    return mask, mask if valid is None else mask & _check_mask(valid)


def _clearance(mask: np.ndarray) -> np.ndarray:
    """
    (H, W) float32 distance (px) to the nearest pixel outside ``mask``, 0 outside it.

    Beyond the array counts as outside, as in :func:`edge_clearance`.
    """
    return cv2.distanceTransform(np.pad(mask, 1).view(np.uint8), cv2.DIST_L2,
                                 cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def mask_centroid(mask: np.ndarray) -> np.ndarray | None:
    """
    Centroid ``(u, v)`` of a binary mask from its image moments.

    Parameters
    ----------
    mask
        (H, W) bool

    Returns
    -------
    (2,) float64 pixel coordinates, or None for an empty mask.

    """
    mask = _check_mask(mask)
    m = cv2.moments(mask.view(np.uint8), binaryImage=True)
    if m['m00'] <= 0:
        return None
    return np.array([m['m10'] / m['m00'], m['m01'] / m['m00']])


def skeleton_grasp_point(mask: np.ndarray, *, valid: np.ndarray | None = None,
                         min_clearance_px: float = 0.0,
                         centroid: np.ndarray | None = None) -> np.ndarray | None:
    """
    Project the mask centroid onto the skeleton of ``mask & valid``.

    Parameters
    ----------
    mask : (H, W) bool
        The object's mask.
    valid : (H, W) bool, optional
        Pixels with valid depth; the skeleton is taken of ``mask & valid`` so the
        grasp lands where depth exists.
    min_clearance_px : float
        Prefer skeleton pixels at least this far (pixels) from the region's
        boundary (the suction cup's radius); when none is, the skeleton pixel of
        largest clearance is used.
    centroid : (2,) float, optional
        Point to project; defaults to the mask's moment centroid.

    Returns
    -------
    (2,) float64 ``(u, v)`` of a skeleton pixel, or None when the region is empty.

    """
    mask, region = _mask_and_region(mask, valid)
    if centroid is None:
        centroid = mask_centroid(mask)
    # Work on the bounding box only: skeletonisation dominates the cost otherwise.
    x0, y0, w, h = cv2.boundingRect(region.view(np.uint8))
    if centroid is None or w == 0:
        return None
    crop = np.zeros((h + 2, w + 2), np.uint8)
    crop[1:-1, 1:-1] = region[y0:y0 + h, x0:x0 + w]
    skel = skeletonize(crop.view(bool))
    if not skel.any():
        skel = crop.view(bool)
    # Pixel (u, v) of the crop is (u + x0 - 1, v + y0 - 1) in the input.
    cu, cv = centroid[0] - x0 + 1, centroid[1] - y0 + 1
    if min_clearance_px > 0 and crop.size > _LARGE_CROP_PX:
        # On a large crop the nearest skeleton pixel is usually clear enough,
        # and testing it costs far less than the whole distance transform.
        sv, su = np.nonzero(skel)
        i = int(np.argmin((su - cu) ** 2 + (sv - cv) ** 2))
        if _is_clear(crop, int(sv[i]), int(su[i]), min_clearance_px):
            return np.array([su[i] + x0 - 1, sv[i] + y0 - 1], dtype=np.float64)
    if min_clearance_px > 0:
        clearance = cv2.distanceTransform(crop, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        ok = skel & (clearance >= min_clearance_px)
        if not ok.any():
            # None is clear enough: the clearest, the first in raster order among
            # equal distances (which the transform may round apart by an ulp).
            clear = np.where(skel, clearance, -1.0)
            sv, su = np.nonzero(clear >= clear.max() - 1e-4)
            return np.array([su[0] + x0 - 1, sv[0] + y0 - 1], dtype=np.float64)
        skel = ok
    sv, su = np.nonzero(skel)
    i = int(np.argmin((su - cu) ** 2 + (sv - cv) ** 2))
    return np.array([su[i] + x0 - 1, sv[i] + y0 - 1], dtype=np.float64)


def _is_clear(crop: np.ndarray, v: int, u: int, radius: float) -> bool:
    """
    Whether no zero pixel of ``crop`` lies nearer than ``radius`` to ``(u, v)``.

    ``crop`` ends in a ring of zeros, so nothing beyond it can be nearer than
    the ring and the window may be clipped to it.
    """
    r = int(np.ceil(radius))
    v0, u0 = max(v - r, 0), max(u - r, 0)
    ov, ou = np.nonzero(crop[v0:v + r + 1, u0:u + r + 1] == 0)
    return len(ov) == 0 or int(np.min((ov + v0 - v) ** 2 + (ou + u0 - u) ** 2)) >= radius ** 2


def fill_small_holes(region: np.ndarray, *, max_area_px: int) -> np.ndarray:
    """
    Fill the holes of ``region`` of at most ``max_area_px`` pixels.

    A hole is a 4-connected component of ``~region`` (one touching the array's
    border included), as in ``skimage.morphology.remove_small_holes(region,
    max_size=max_area_px)``, whose result this returns.

    Parameters
    ----------
    region : (H, W) bool
        E.g. a mask's pixels with valid depth.
    max_area_px : int
        Largest hole filled (pixels); <= 0 returns a copy.

    Returns
    -------
    (H, W) bool

    """
    region = _check_mask(region)
    if max_area_px <= 0:
        return region.copy()
    # Labels alone and a bincount are several times cheaper than the stats.
    _, labels = cv2.connectedComponents((~region).view(np.uint8), connectivity=4,
                                        ltype=cv2.CV_32S)
    small = np.bincount(labels.ravel()) <= max_area_px
    small[0] = False  # label 0: the region itself
    if not small.any():
        return region.copy()
    return region | small[labels]


def fallback_grasp_pixels(region: np.ndarray, *, centroid: np.ndarray, tried: np.ndarray,
                          min_clearance_px: float, spacing_px: float,
                          count: int) -> np.ndarray:
    """
    Further grasp pixels of a region, for when the first one fails.

    Pixels at least ``min_clearance_px`` from the region's boundary, each at least
    ``spacing_px`` from ``tried`` and from each other, nearest ``centroid`` first:
    a cup that straddles a crease or a step at the first point is tried next on
    the faces around it.

    Parameters
    ----------
    region : (H, W) bool
        Where a grasp may land (mask and valid depth).
    centroid : (2,) float
        ``(u, v)`` the pixels are ordered by distance to.
    tried : (2,) float
        ``(u, v)`` of the grasp that failed.
    min_clearance_px : float
        Distance from the region's boundary, pixels (the cup radius and margin).
    spacing_px : float
        Least distance between pixels, > 0 (a cup diameter).
    count : int
        Most pixels returned.

    Returns
    -------
    (N, 2) float64 ``(u, v)``, N <= ``count``, nearest ``centroid`` first.

    """
    region = _check_mask(region)
    if spacing_px <= 0:
        raise ValueError(f'spacing_px must be > 0, got {spacing_px}')
    if count < 1 or not region.any():
        return np.empty((0, 2))
    clearance = _clearance(region)
    # Points a cup apart need no finer grid than half that spacing.
    step = max(1, int(spacing_px // 2))
    gv, gu = np.nonzero(clearance[::step, ::step] >= min_clearance_px)
    pts = np.stack([gu * step, gv * step], axis=1).astype(np.float64)
    pts = pts[np.argsort(np.sum((pts - np.asarray(centroid)) ** 2, axis=1), kind='stable')]
    chosen = [np.asarray(tried, dtype=np.float64)]
    for p in pts:
        if min(np.sum((p - q) ** 2) for q in chosen) >= spacing_px ** 2:
            chosen.append(p)
            if len(chosen) > count:
                break
    return np.array(chosen[1:]).reshape(-1, 2)


def clearest_pixel(mask: np.ndarray, *, valid: np.ndarray | None = None,
                   centroid: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
    """
    Find the pixel of ``mask`` farthest from its boundary, where the widest cup fits.

    For a thin part (a ring, a bracket's arm) the skeleton pixel nearest the
    centroid may sit where the part narrows, and pixels lost to invalid depth
    pull the skeleton off the mask's medial axis; this finds the widest spot.

    Parameters
    ----------
    mask : (H, W) bool
        The object's mask; clearance is measured from its boundary (outside the
        array counts as outside), as :func:`edge_clearance` measures it.
    valid : (H, W) bool, optional
        Pixels where the grasp may land (valid depth).
    centroid : (2,) float, optional
        Among pixels within 0.5 px of the largest clearance, the one nearest this
        ``(u, v)`` is returned (the first in raster order without it).

    Returns
    -------
    ``((2,) float64 (u, v), clearance in pixels)``, or None when no pixel of
    ``mask & valid`` exists.

    """
    mask, region = _mask_and_region(mask, valid)
    if not region.any():
        return None
    clearance = np.where(region, _clearance(mask), 0.0)
    best = float(clearance.max())
    vv, uu = np.nonzero(clearance >= best - 0.5)
    i = 0
    if centroid is not None:
        i = int(np.argmin((uu - centroid[0]) ** 2 + (vv - centroid[1]) ** 2))
    return np.array([uu[i], vv[i]], dtype=np.float64), float(clearance[vv[i], uu[i]])


def edge_clearance(mask: np.ndarray, pixel: np.ndarray) -> float:
    """Distance in pixels from ``pixel`` ``(u, v)`` to the nearest pixel outside ``mask``."""
    mask = _check_mask(mask)
    u, v = int(round(pixel[0])), int(round(pixel[1]))
    h, w = mask.shape
    if not (0 <= u < w and 0 <= v < h) or not mask[v, u]:
        return 0.0
    # The nearest outside pixel in a square window around the pixel (beyond
    # the image counts as outside): once one lies within the window's inscribed
    # radius, none beyond the window can be nearer, so this is the exact
    # Euclidean distance transform's value at a fraction of the cost.
    r = 16  # most grasp pixels lie about a cup radius (~10 px) from the edge
    while True:
        win = np.zeros((2 * r + 1, 2 * r + 1), bool)
        u0, v0 = max(u - r, 0), max(v - r, 0)
        u1, v1 = min(u + r + 1, w), min(v + r + 1, h)
        win[v0 - v + r:v1 - v + r, u0 - u + r:u1 - u + r] = mask[v0:v1, u0:u1]
        dv, du = np.nonzero(~win)
        if len(du) == 0:
            r *= 2
            continue
        d2 = int(np.min((du - r) ** 2 + (dv - r) ** 2))
        if d2 <= r * r:
            return float(np.sqrt(d2))
        r = int(np.ceil(np.sqrt(d2)))  # the nearest lies within this radius
