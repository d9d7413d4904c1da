"""Annotated pictures of a frame's result: masks, grasp points, approach normals, ranks."""
from __future__ import annotations

import cv2
import numpy as np

from .camera import CameraIntrinsics
from .types import PipelineResult


def _palette(n: int) -> np.ndarray:
    """Return ``n`` distinct saturated RGB colours (uint8)."""
    hues = (np.arange(n) * 0.618034 % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 200, np.uint8), np.full(n, 255, np.uint8)], axis=1)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def draw_result(rgb: np.ndarray, result: PipelineResult, intrinsics: CameraIntrinsics, *,
                arrow_length_m: float = 0.04, show_rejected: bool = True) -> np.ndarray:
    """
    Draw the segmentation and the grasps over the colour image.

    Accepted grasps get a filled dot, their approach normal projected as an
    arrow (the outward normal: where the cup comes from) and their rank (1 =
    best). Rejected candidates get a small grey cross.

    Parameters
    ----------
    rgb
        (H, W, 3) uint8, RGB
    result
        PipelineResult of the same frame
    intrinsics
        CameraIntrinsics
    arrow_length_m : float
        Length of the drawn normal in metres.
    show_rejected : bool
        Also mark the rejected candidates.

    Returns
    -------
    (H, W, 3) uint8 RGB picture.

    """
    out = rgb.astype(np.float32).copy()
    masks = result.segmentation.masks
    colours = _palette(max(len(masks), 1)).astype(np.float32)
    for i, m in enumerate(masks):
        out[m] = 0.55 * out[m] + 0.45 * colours[i]
    out = out.astype(np.uint8)
    for i, m in enumerate(masks):
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_CCOMP,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, tuple(int(c) for c in colours[i]), 1)
    if show_rejected:
        for c in result.rejected:
            if np.all(np.isfinite(c.pixel)):
                u, v = (int(round(x)) for x in c.pixel)
                cv2.drawMarker(out, (u, v), (150, 150, 150), cv2.MARKER_TILTED_CROSS, 8, 1)
    for rank, c in reversed(list(enumerate(result.accepted, start=1))):
        u, v = (int(round(x)) for x in c.pixel)
        tip = intrinsics.project((c.position_camera + arrow_length_m * c.normal_camera)[None])[0]
        best = rank == 1
        colour = (255, 40, 40) if best else (255, 230, 0)
        cv2.arrowedLine(out, (u, v), (int(round(tip[0])), int(round(tip[1]))), colour,
                        2 if best else 1, cv2.LINE_AA, tipLength=0.25)
        cv2.circle(out, (u, v), 5 if best else 3, colour, -1, cv2.LINE_AA)
        cv2.circle(out, (u, v), 5 if best else 3, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(out, str(rank), (u + 6, v - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, str(rank), (u + 6, v - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def depth_colormap(depth: np.ndarray) -> np.ndarray:
    """Colour-map a float depth image (metres, NaN invalid, shown black) to RGB uint8."""
    valid = np.isfinite(depth)
    out = np.zeros((*depth.shape, 3), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        scaled = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
        img = (255 * (1 - np.nan_to_num(scaled))).astype(np.uint8)
        out = cv2.applyColorMap(img, cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
        out[~valid] = 0
    return out
