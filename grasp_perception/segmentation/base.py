"""The segmenter interface and the registry that builds one from the config."""
from __future__ import annotations

from typing import Protocol

import numpy as np

from ..camera import CameraIntrinsics
from ..config import SegmentationConfig
from ..types import CellGeometry, Segmentation


class Segmenter(Protocol):
    """Class-agnostic instance segmentation of one RGB-D frame."""

    name: str

    def segment(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics, *,
                cell: CellGeometry | None = None) -> Segmentation:
        """
        Segment the objects.

        Parameters
        ----------
        rgb
            (H, W, 3) uint8, RGB order
        depth
            (H, W) float32, metres, NaN = invalid, aligned to ``rgb``
        intrinsics
            CameraIntrinsics of both images
        cell : CellGeometry, optional
            The calibrated camera pose and bin, a prior a segmenter may use.

        """
        ...


def build_segmenter(config: SegmentationConfig) -> Segmenter:
    """Build the segmenter named by ``config.segmenter`` (loads weights once)."""
    if config.segmenter == 'depth':
        from .depth import DepthSegmenter
        return DepthSegmenter(config.depth)
    if config.segmenter == 'maskrcnn':
        from .maskrcnn import build_maskrcnn_segmenter
        return build_maskrcnn_segmenter(config)
    raise ValueError(f'unknown segmenter {config.segmenter!r}')
