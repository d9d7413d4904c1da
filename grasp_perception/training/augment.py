"""
The first paper's training augmentations, applied to colour, depth and masks together.

Table 1 of the overhaul bin-picking paper: 10% width and height shifts, left-right and
up-down flips, blurring, rotations from 0 to 270 degrees and 0.7-1.3 light intensity.
Rotations here are multiples of 90 degrees (0, 90, 180, 270): they are exact for masks
and depth (no interpolation across object edges, no invented border), and with both flips
they give all eight symmetries of the image grid. Blur and brightness are photometric and
touch the colour image only: depth is a geometric measurement.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AugmentParams:
    """Probabilities and ranges of each augmentation."""

    shift_fraction: float = 0.1
    flip_lr_prob: float = 0.5
    flip_ud_prob: float = 0.5
    rotate90_prob: float = 0.75
    blur_prob: float = 0.5
    blur_sigma: tuple = (0.5, 2.0)
    brightness: tuple = (0.7, 1.3)


def _shift(image: np.ndarray, dy: int, dx: int, fill: float | bool,
           axes: tuple[int, int]) -> np.ndarray:
    """Translate by (dy, dx) pixels along ``axes``, filling with ``fill``."""
    out = np.full_like(image, fill)
    src = [slice(None)] * image.ndim
    dst = [slice(None)] * image.ndim
    for axis, d in zip(axes, (dy, dx)):
        n = image.shape[axis]
        src[axis] = slice(max(-d, 0), n - max(d, 0))
        dst[axis] = slice(max(d, 0), n - max(-d, 0))
    out[tuple(dst)] = image[tuple(src)]
    return out


def augment_sample(rgb: np.ndarray | None, depth: np.ndarray | None, masks: np.ndarray, *,
                   rng: np.random.Generator | int | None = None,
                   params: AugmentParams = AugmentParams()
                   ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """
    Augment one training sample.

    Parameters
    ----------
    rgb
        (H, W, 3) uint8 RGB, or None
    depth
        (H, W) float32 metres, NaN = invalid, or None
    masks
        (N, H, W) bool instance masks
    rng
        seed or Generator
    params
        probabilities and ranges (defaults: the paper's)

    Returns
    -------
    rgb, depth, masks with the same dtypes; H and W swap after a 90/270 degree rotation.
    Pixels shifted in are black (colour), NaN (depth) and background (masks).

    """
    rng = np.random.default_rng(rng)
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f'masks must be (N, H, W), got shape {masks.shape}')
    h, w = masks.shape[1:]
    for name, img in (('rgb', rgb), ('depth', depth)):
        if img is not None and img.shape[:2] != (h, w):
            raise ValueError(f'{name} has shape {img.shape[:2]}, masks {(h, w)}')
    if rgb is None and depth is None:
        raise ValueError('augment_sample needs rgb or depth')

    # Geometric: the same transform on every image.
    dy = int(round(rng.uniform(-1, 1) * params.shift_fraction * h))
    dx = int(round(rng.uniform(-1, 1) * params.shift_fraction * w))
    flip_lr = rng.random() < params.flip_lr_prob
    flip_ud = rng.random() < params.flip_ud_prob
    k = int(rng.integers(1, 4)) if rng.random() < params.rotate90_prob else 0

    def geometric(img: np.ndarray, fill: float | bool, axes: tuple[int, int]) -> np.ndarray:
        if dy or dx:
            img = _shift(img, dy, dx, fill, axes)
        if flip_lr:
            img = np.flip(img, axis=axes[1])
        if flip_ud:
            img = np.flip(img, axis=axes[0])
        if k:
            img = np.rot90(img, k, axes=axes)
        return np.ascontiguousarray(img)

    masks = geometric(masks, False, (1, 2))
    if depth is not None:
        depth = geometric(np.asarray(depth, dtype=np.float32), np.nan, (0, 1))
    if rgb is not None:
        rgb = geometric(np.asarray(rgb, dtype=np.uint8), 0, (0, 1))
        # Photometric, colour only.
        img = rgb.astype(np.float32)
        if rng.random() < params.blur_prob:
            import cv2
            sigma = float(rng.uniform(*params.blur_sigma))
            img = cv2.GaussianBlur(img, (0, 0), sigma)
        img *= float(rng.uniform(*params.brightness))
        rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return rgb, depth, masks
