"""
The codec (:mod:`grasp_perception.codec`) on rclpy messages, and the node's debug overlay.

:data:`CODEC` builds rclpy messages; the decoders read any message, so they are
the codec's own functions, named here too for the node and the test tools.
"""
from __future__ import annotations

from functools import lru_cache
import importlib
from typing import Any

import cv2
import numpy as np

from ..codec import image_to_depth, image_to_rgb, MessageCodec
from ..types import PipelineResult

__all__ = ['CODEC', 'depth_to_image', 'image_to_depth', 'image_to_rgb',
           'intrinsics_to_camera_info', 'markers', 'message_class', 'overlay', 'pose_array',
           'pose_stamped', 'rgb_to_image']


@lru_cache(maxsize=None)
def message_class(msgtype: str) -> type[Any]:
    """Import the rclpy message class of ``pkg/msg/Name`` (ValueError if not installed)."""
    pkg, kind, name = (msgtype.split('/') + ['', ''])[:3]
    try:
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ImportError, AttributeError, ValueError):
        raise ValueError(f'message type {msgtype!r} is not installed') from None


class RclpyMessages:
    """:class:`~grasp_perception.codec.MessageFactory` of rclpy messages."""

    def message_class(self, msgtype: str) -> type[Any]:
        """Return the rclpy class of ``msgtype``."""
        return message_class(msgtype)

    def __call__(self, msgtype: str, **fields: Any) -> Any:
        """Build a ``msgtype`` with ``fields``, the others at their defaults."""
        return message_class(msgtype)(**fields)


#: The codec on rclpy messages.
CODEC = MessageCodec(RclpyMessages())
rgb_to_image = CODEC.rgb_to_image
depth_to_image = CODEC.depth_to_image
intrinsics_to_camera_info = CODEC.intrinsics_to_camera_info
pose_stamped = CODEC.pose_stamped
pose_array = CODEC.pose_array
markers = CODEC.markers


_PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200],
                     [245, 130, 48], [145, 30, 180], [70, 240, 240], [240, 50, 230],
                     [210, 245, 60], [250, 190, 212], [0, 128, 128], [220, 190, 255]],
                    dtype=np.float32)


def overlay(rgb: np.ndarray, result: PipelineResult, *, alpha: float = 0.45) -> np.ndarray:
    """
    Debug overlay: tinted masks, rejected points (red x), accepted grasps with rank.

    Parameters
    ----------
    rgb : (H, W, 3) uint8
        The colour image, RGB.
    result : PipelineResult
        The frame's result.
    alpha : float
        Opacity of the mask tint.

    Returns
    -------
    numpy.ndarray
        (H, W, 3) uint8, RGB.

    """
    out = rgb.astype(np.float32)
    masks = result.segmentation.masks
    if len(masks) and masks.shape[1:] == rgb.shape[:2]:
        # Label image: the last mask wins where masks overlap.
        labels = np.zeros(rgb.shape[:2], np.int32)
        for i, m in enumerate(masks):
            labels[m] = i + 1
        fg = labels > 0
        colors = _PALETTE[(labels[fg] - 1) % len(_PALETTE)]
        out[fg] = (1.0 - alpha) * out[fg] + alpha * colors
    out = np.clip(out, 0, 255).astype(np.uint8)
    for cand in result.rejected:
        if np.all(np.isfinite(cand.pixel)):
            u, v = (int(round(x)) for x in cand.pixel[:2])
            cv2.drawMarker(out, (u, v), (255, 0, 0), cv2.MARKER_TILTED_CROSS, 10, 2)
    for rank, cand in enumerate(result.accepted):
        u, v = (int(round(x)) for x in cand.pixel[:2])
        cv2.circle(out, (u, v), 6, (0, 255, 0) if rank == 0 else (255, 255, 0), 2)
        cv2.putText(out, str(rank + 1), (u + 8, v - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 255, 255), 2, cv2.LINE_AA)
    return out
