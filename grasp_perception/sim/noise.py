"""
RealSense D435-like sensor models: depth noise, invalid pixels and colour noise.

The depth model follows what an active-stereo camera aligned to colour shows:
noise whose standard deviation grows with the square of the range (and with the
incidence angle), a band of invalid pixels left of foreground edges where the second
stereo camera cannot see the background, dropouts at depth discontinuities, random
small holes (more on dark surfaces), and 1 mm quantisation.
"""
from __future__ import annotations

import cv2
from grasp_perception.camera import CameraIntrinsics
import numpy as np


def smooth_noise(shape: tuple[int, int], rng: np.random.Generator, *, cell_px: float
                 ) -> np.ndarray:
    """(H, W) float32 zero-mean, unit-std value noise with features of ~``cell_px`` pixels."""
    h, w = shape
    small = rng.standard_normal((max(2, int(h / cell_px) + 2),
                                 max(2, int(w / cell_px) + 2))).astype(np.float32)
    field = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    std = float(field.std())
    return (field - field.mean()) / (std if std > 1e-9 else 1.0)


def depth_sigma(z: np.ndarray, cos_incidence: np.ndarray | None = None, *,
                sigma_at_06: float = 0.0012) -> np.ndarray:
    """
    Return the standard deviation (m) of the depth noise at range ``z`` (m).

    ``sigma_at_06 * (z / 0.6)**2``, up to 1.8x larger at grazing incidence
    (``cos_incidence`` = |normal . viewing ray|).
    """
    sigma = sigma_at_06 * (np.asarray(z, dtype=np.float64) / 0.6) ** 2
    if cos_incidence is not None:
        sigma = sigma * (1.0 + 0.8 * (1.0 - np.clip(cos_incidence, 0.0, 1.0)))
    return sigma


def stereo_shadow(depth: np.ndarray, intrinsics: CameraIntrinsics, *,
                  baseline_m: float = 0.05, max_px: int = 32) -> np.ndarray:
    """
    (H, W) bool: background pixels the second stereo camera (on the left) cannot see.

    A pixel is hidden when a pixel ``k`` columns to its right has a disparity at
    least ``k`` larger (it is nearer by enough to cover it in the other view); this
    gives the invalid band on the left side of foreground objects a D435 shows.
    """
    disparity = (intrinsics.fx * baseline_m) / np.nan_to_num(depth, nan=np.inf)
    disparity = disparity.astype(np.float32)
    finite = disparity[np.isfinite(disparity)]
    if not finite.size:
        return np.zeros(depth.shape, dtype=bool)
    reach = int(min(max_px, np.ceil(float(finite.max() - finite.min()))))
    hidden = np.zeros(depth.shape, dtype=bool)
    for k in range(1, reach + 1):
        hidden[:, :-k] |= disparity[:, k:] >= disparity[:, :-k] + np.float32(k)
    return hidden


def depth_edges(depth: np.ndarray, *, jump_per_m: float = 0.02, min_jump_m: float = 0.008
                ) -> np.ndarray:
    """(H, W) bool pixels next to a depth jump larger than ``max(min_jump, jump*z)``."""
    d = np.nan_to_num(depth, nan=0.0).astype(np.float32)
    thr = np.maximum(np.float32(min_jump_m), np.float32(jump_per_m) * d)
    edge = np.zeros(depth.shape, dtype=bool)
    dx = np.abs(d[:, 1:] - d[:, :-1]) > np.minimum(thr[:, 1:], thr[:, :-1])
    dy = np.abs(d[1:] - d[:-1]) > np.minimum(thr[1:], thr[:-1])
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:] |= dy
    edge[:-1] |= dy
    return edge


def add_depth_noise(depth_clean: np.ndarray, normals: np.ndarray,
                    intrinsics: CameraIntrinsics, *, rng: np.random.Generator | int | None,
                    albedo: np.ndarray | None = None, sigma_at_06: float = 0.0012,
                    holes: float = 1.0) -> np.ndarray:
    """
    Return a noisy, partly invalid, 1 mm quantised copy of a clean depth image.

    Parameters
    ----------
    depth_clean
        (H, W) float32, metres, NaN where no surface
    normals
        (H, W, 3) float32, camera frame unit normals facing the camera
    intrinsics
        CameraIntrinsics
    rng
        seed or Generator
    albedo : (H, W) float, optional
        Surface brightness in [0, 1]; dark surfaces lose more pixels.
    sigma_at_06 : float
        Noise standard deviation at 0.6 m (m), see :func:`depth_sigma`.
    holes : float
        Scales the amount of invalid pixels (0 = only the stereo shadow).

    Returns
    -------
    (H, W) float32 metres, NaN invalid, rounded to 1 mm.

    """
    rng = np.random.default_rng(rng)
    h, w = depth_clean.shape
    z = depth_clean.astype(np.float32)
    x = ((np.arange(w, dtype=np.float32) - intrinsics.cx) / intrinsics.fx)[None, :]
    y = ((np.arange(h, dtype=np.float32) - intrinsics.cy) / intrinsics.fy)[:, None]
    n = np.nan_to_num(normals, nan=0.0)
    cos_inc = np.abs(n[..., 0] * x + n[..., 1] * y + n[..., 2]) / np.sqrt(x * x + y * y + 1)
    cos_inc[~np.isfinite(z)] = 1.0
    sigma = depth_sigma(np.nan_to_num(z, nan=0.0), cos_inc, sigma_at_06=sigma_at_06)
    # Stereo matching noise is partly spatially correlated (a few pixels wide).
    white = rng.standard_normal((h, w), dtype=np.float32)
    blob = smooth_noise((h, w), rng, cell_px=6.0)
    wave = smooth_noise((h, w), rng, cell_px=60.0)
    noisy = z + (sigma * (0.75 * white + 0.6 * blob + 0.3 * wave)).astype(np.float32)

    invalid = ~np.isfinite(z) | stereo_shadow(depth_clean, intrinsics)
    if holes > 0:
        p = min(holes, 1.0)
        # One uniform draw, disjoint ranges: edge dropouts, grown edges, random dropouts.
        u = rng.random((h, w), dtype=np.float32)
        edges = depth_edges(depth_clean)
        invalid |= edges & (u < 0.55 * p)
        grown = cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        invalid |= grown & (u >= 0.55 * p) & (u < 0.75 * p)
        dropout: np.floating | np.ndarray = np.float32(0.0015 * holes)
        if albedo is not None:
            dropout = dropout + np.float32(0.03 * holes) * (np.asarray(albedo) < 0.03)
        invalid |= u > 1.0 - dropout
        blobs = np.zeros((h, w), np.uint8)
        for _ in range(rng.poisson(7 * holes)):
            centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            axes = (int(rng.integers(1, 7)), int(rng.integers(1, 5)))
            cv2.ellipse(blobs, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        invalid |= blobs.astype(bool)
    noisy[invalid] = np.nan
    noisy[noisy <= 0] = np.nan
    return (np.round(noisy * 1000.0) / 1000.0).astype(np.float32)


_GAMMA_LUT = (np.linspace(0.0, 1.0, 4096) ** (1 / 2.2)).astype(np.float32)


def add_color_noise(rgb_linear: np.ndarray, rng: np.random.Generator, *, gain: float = 1.0
                    ) -> np.ndarray:
    """(H, W, 3) uint8 sRGB of linear colour: exposure, vignetting, blur, shot/read noise."""
    h, w = rgb_linear.shape[:2]
    u = ((np.arange(w, dtype=np.float32) - w / 2) / (w / 2)) ** 2
    v = ((np.arange(h, dtype=np.float32) - h / 2) / (h / 2)) ** 2
    vignette = (np.float32(gain) * (1.0 - 0.18 * (u[None, :] + v[:, None]))).astype(np.float32)
    img = rgb_linear * vignette[..., None]
    codes = np.clip(img * 4095.0, 0, 4095).astype(np.int32)
    img = _GAMMA_LUT[codes]
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    sigma = 0.006 + 0.012 * np.sqrt(np.maximum(img, 0.0))
    # Mostly luminance noise (shared by the channels) plus a little chroma noise.
    luma = rng.standard_normal((h, w, 1), dtype=np.float32)
    chroma = rng.random((h, w, 3), dtype=np.float32) - np.float32(0.5)
    img += (0.85 * luma + 1.2 * chroma) * sigma
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
