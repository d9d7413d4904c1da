"""
Grasp pixel of a mask: image-moment centroid projected onto the mask's skeleton.

Second paper, section II-A: the centroid of a non-convex mask can fall outside the
object, so it is moved to the closest point of the skeleton of (mask AND valid depth).
"""
from __future__ import annotations

import cv2
import numpy as np
from skimage.morphology import skeletonize


def _check_mask(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f'mask must be (H, W), got shape {mask.shape}')
    return mask.astype(bool, copy=False)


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
    m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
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
    mask = _check_mask(mask)
    region = mask if valid is None else mask & _check_mask(valid)
    if valid is not None and valid.shape != mask.shape:
        raise ValueError(f'valid has shape {valid.shape}, mask {mask.shape}')
    if centroid is None:
        centroid = mask_centroid(mask)
    if centroid is None or not region.any():
        return None
    # Work on the bounding box only: skeletonisation dominates the cost otherwise.
    ys, xs = np.nonzero(region)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    crop = np.pad(region[y0:y1, x0:x1], 1)
    skel = skeletonize(crop)
    clearance = cv2.distanceTransform(crop.astype(np.uint8), cv2.DIST_L2,
                                      cv2.DIST_MASK_PRECISE)
    sv, su = np.nonzero(skel)
    if len(su) == 0:
        sv, su = np.nonzero(crop)
    clear = clearance[sv, su]
    ok = clear >= min_clearance_px
    if min_clearance_px > 0 and not ok.any():
        best = np.argmax(clear)
        return np.array([su[best] + x0 - 1, sv[best] + y0 - 1], dtype=np.float64)
    if min_clearance_px > 0:
        su, sv = su[ok], sv[ok]
    d2 = (su + x0 - 1 - centroid[0]) ** 2 + (sv + y0 - 1 - centroid[1]) ** 2
    i = int(np.argmin(d2))
    return np.array([su[i] + x0 - 1, sv[i] + y0 - 1], dtype=np.float64)


def edge_clearance(mask: np.ndarray, pixel: np.ndarray) -> float:
    """Distance in pixels from ``pixel`` ``(u, v)`` to the nearest pixel outside ``mask``."""
    mask = _check_mask(mask)
    u, v = int(round(pixel[0])), int(round(pixel[1]))
    h, w = mask.shape
    if not (0 <= u < w and 0 <= v < h) or not mask[v, u]:
        return 0.0
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    crop = np.pad(mask[y0:y1, x0:x1], 1).astype(np.uint8)
    dist = cv2.distanceTransform(crop, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return float(dist[v - y0 + 1, u - x0 + 1])
