"""2-D orientation of a part (first paper): PCA major axis, or the line between two holes."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def mask_major_axis(mask: np.ndarray) -> tuple[np.ndarray, float] | None:
    """
    Major axis of a mask from the PCA of its pixel coordinates.

    Parameters
    ----------
    mask
        (H, W) bool

    Returns
    -------
    (axis, elongation) or None for an empty mask. ``axis`` is a (2,) unit vector
    ``(du, dv)`` in the image, signed so that ``du > 0`` (or ``dv > 0`` when
    vertical); ``elongation`` is the ratio of the two standard deviations (>= 1,
    near 1 when the axis is ill-defined, e.g. a disc).

    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f'mask must be (H, W), got shape {mask.shape}')
    m = cv2.moments(mask.astype(bool, copy=False).view(np.uint8), binaryImage=True)
    if m['m00'] <= 0:
        return None
    cov = np.array([[m['mu20'], m['mu11']], [m['mu11'], m['mu02']]]) / m['m00']
    evals, evecs = np.linalg.eigh(cov)
    axis = evecs[:, 1]
    if axis[0] < -1e-12 or (abs(axis[0]) <= 1e-12 and axis[1] < 0):
        axis = -axis
    elongation = float(np.sqrt(max(evals[1], 0.0) / max(evals[0], 1e-12)))
    return axis, elongation


@dataclass(frozen=True)
class HolePair:
    """
    Two interior holes of a part (a crank): the big one and the small one.

    ``axis`` points from the big hole's centre to the small one's (unit, image
    pixels); ``grasp_pixel`` is halfway between the two centres.
    """

    big_center: np.ndarray
    small_center: np.ndarray
    big_area_px: float
    small_area_px: float

    @property
    def axis(self) -> np.ndarray:
        d = self.small_center - self.big_center
        return d / np.linalg.norm(d)

    @property
    def angle_rad(self) -> float:
        """Angle of ``axis`` in the image, from +u towards +v (radians)."""
        a = self.axis
        return float(np.arctan2(a[1], a[0]))

    @property
    def grasp_pixel(self) -> np.ndarray:
        return 0.5 * (self.big_center + self.small_center)


def find_hole_pair(mask: np.ndarray, *, min_hole_area_px: float = 12.0,
                   min_circularity: float = 0.6,
                   min_size_ratio: float = 1.15) -> HolePair | None:
    """
    Find the two largest round interior holes of a mask.

    Parameters
    ----------
    mask : (H, W) bool
        The part's mask (not intersected with valid depth: depth holes are not part holes).
    min_hole_area_px : float
        Smaller holes are ignored (noise).
    min_circularity : float
        ``4 pi area / perimeter^2`` a hole needs; it rejects slits between touching parts.
    min_size_ratio : float
        The big hole's area over the small one's; below it the direction is
        ambiguous and None is returned.

    Returns
    -------
    HolePair or None when the mask does not have two such holes.

    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f'mask must be (H, W), got shape {mask.shape}')
    contours, hierarchy = cv2.findContours(mask.astype(bool, copy=False).view(np.uint8),
                                           cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return None
    holes = []
    for contour, (_, _, _, parent) in zip(contours, hierarchy[0]):
        if parent < 0:
            continue
        area = cv2.contourArea(contour)
        perimeter = cv2.arcLength(contour, True)
        if area < min_hole_area_px or perimeter <= 0:
            continue
        if 4 * np.pi * area / perimeter ** 2 < min_circularity:
            continue
        m = cv2.moments(contour)
        holes.append((area, np.array([m['m10'] / m['m00'], m['m01'] / m['m00']])))
    if len(holes) < 2:
        return None
    holes.sort(key=lambda h: -h[0])
    (a_big, c_big), (a_small, c_small) = holes[:2]
    if a_big < min_size_ratio * a_small or np.linalg.norm(c_big - c_small) < 1.0:
        return None
    return HolePair(c_big, c_small, float(a_big), float(a_small))
