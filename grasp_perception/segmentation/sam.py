"""
SAM refinement of detector masks, prompted with the detector's boxes.

The image is encoded once per frame and every box goes to the mask decoder in one batch
(``SamPredictor.predict_torch``). A refined mask replaces the detector's mask only where
SAM's own predicted IoU reaches ``min_score``.

Variants ``vit_b``, ``vit_l`` and ``vit_h`` come from the ``segment_anything`` package;
``vit_t`` (MobileSAM's TinyViT encoder, same prompt interface) is used when the optional
``mobile_sam`` package is importable. Models are built with ``checkpoint=None`` (the
registry would otherwise ``torch.load`` without ``weights_only``) and the checkpoint is
then loaded here with ``weights_only=True``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..checkpoint import load_torch_file
from ..config import SamConfig
from ..types import Segmentation

if TYPE_CHECKING:
    import torch


SAM_TYPES = ('vit_b', 'vit_l', 'vit_h', 'vit_t')
_EMBED_DIMS = {768: 'vit_b', 1024: 'vit_l', 1280: 'vit_h'}


class SamWeightsError(ValueError):
    """A SAM checkpoint is missing, unreadable or of another variant than configured."""


def _registry(model_type: str) -> tuple[dict, type]:
    if model_type not in SAM_TYPES:
        raise ValueError(f'SAM model_type {model_type!r} is not one of {list(SAM_TYPES)}')
    if model_type == 'vit_t':
        try:
            from mobile_sam import SamPredictor, sam_model_registry
        except ImportError as exc:
            raise ValueError("SAM model_type 'vit_t' (MobileSAM) needs the optional "
                             f'mobile_sam package, which is not importable: {exc}') from exc
        return sam_model_registry, SamPredictor
    from segment_anything import SamPredictor, sam_model_registry
    return sam_model_registry, SamPredictor


def identify_sam(state_dict: dict) -> str | None:
    """Recognise the SAM variant of a state dict (vit_b/l/h by embedding width, vit_t)."""
    pos = state_dict.get('image_encoder.pos_embed')
    if pos is not None and pos.ndim == 4:
        return _EMBED_DIMS.get(int(pos.shape[-1]))
    if any(k.startswith('image_encoder.layers.') for k in state_dict):
        return 'vit_t'
    return None


def read_sam_checkpoint(path: str | os.PathLike, *, model_type: str) -> dict:
    """Load a SAM checkpoint safely and check that it is a ``model_type`` model."""
    import torch
    p = Path(path)
    obj = load_torch_file(p, what='SAM checkpoint', error=SamWeightsError)
    if isinstance(obj, dict) and isinstance(obj.get('model'), dict):
        obj = obj['model']
    if not isinstance(obj, dict) or not obj or not all(
            isinstance(v, torch.Tensor) for v in obj.values()):
        raise SamWeightsError(f'SAM checkpoint {p} does not hold a state dict of tensors')
    found = identify_sam(obj)
    if found is None:
        raise SamWeightsError(f'{p} is not a SAM checkpoint (no image_encoder weights)')
    if found != model_type:
        raise SamWeightsError(f'{p} holds a SAM {found} but sam.model_type is '
                              f'{model_type!r}')
    return obj


class SamRefiner:
    """A loaded SAM: refines a :class:`Segmentation` of one RGB image with its boxes."""

    def __init__(self, model: torch.nn.Module, predictor_cls: type, *, model_type: str,
                 device: torch.device | str,
                 min_score: float = 0.8, half: bool = True) -> None:
        import torch
        self.model_type = model_type
        self.device = torch.device(device)
        self.half = bool(half) and self.device.type == 'cuda'
        self.min_score = float(min_score)
        # SAM's predicted IoU of each box of the last refine() call, for diagnostics.
        self.last_scores = np.zeros(0, np.float32)
        model.to(self.device).eval()
        self.predictor = predictor_cls(model)

    def predict_boxes(self, rgb: np.ndarray, boxes: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """
        SAM masks for box prompts.

        Parameters
        ----------
        rgb
            (H, W, 3) uint8 RGB
        boxes
            (N, 4) float, xyxy pixels of ``rgb``

        Returns
        -------
        masks : (N, H, W) bool
        iou : (N,) float32, SAM's predicted IoU of each mask

        """
        import torch
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f'rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}')
        boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
        h, w = rgb.shape[:2]
        if len(boxes) == 0:
            return np.zeros((0, h, w), bool), np.zeros(0, np.float32)
        with torch.inference_mode(), torch.autocast('cuda', dtype=torch.float16,
                                                    enabled=self.half):
            self.predictor.set_image(rgb, image_format='RGB')
            prompts = self.predictor.transform.apply_boxes_torch(
                torch.from_numpy(boxes).to(self.device), (h, w))
            masks, iou, _ = self.predictor.predict_torch(
                point_coords=None, point_labels=None, boxes=prompts,
                multimask_output=False)
            self.predictor.reset_image()
        return masks[:, 0].cpu().numpy(), iou[:, 0].float().cpu().numpy()

    def refine(self, rgb: np.ndarray, segmentation: Segmentation) -> Segmentation:
        """Return the segmentation with masks replaced where SAM is confident enough."""
        if segmentation.masks.shape[1:] != np.asarray(rgb).shape[:2]:
            raise ValueError(f'masks are {segmentation.masks.shape[1:]} but rgb is '
                             f'{np.asarray(rgb).shape[:2]}')
        masks, iou = self.predict_boxes(rgb, segmentation.boxes)
        self.last_scores = iou
        return merge_refined(segmentation, masks, iou, min_score=self.min_score)


def merge_refined(segmentation: Segmentation, masks: np.ndarray, iou: np.ndarray, *,
                  min_score: float) -> Segmentation:
    """
    Replace mask ``i`` by ``masks[i]`` where ``iou[i] >= min_score`` and it is not empty.

    Scores and boxes stay the detector's.
    """
    masks = np.asarray(masks, dtype=bool)
    iou = np.asarray(iou, dtype=np.float32).reshape(-1)
    if masks.shape != segmentation.masks.shape or len(iou) != len(masks):
        raise ValueError(f'refined masks {masks.shape} / scores {iou.shape} do not match '
                         f'the segmentation {segmentation.masks.shape}')
    use = (iou >= min_score) & masks.any(axis=(1, 2))
    out = segmentation.masks.copy()
    out[use] = masks[use]
    return Segmentation(out, segmentation.scores.copy(), segmentation.boxes.copy())


def build_sam(checkpoint: str | os.PathLike | None, device: str = 'auto', *,
              model_type: str = 'vit_b', min_score: float = 0.8, half: bool = True,
              seed: int = 0) -> SamRefiner:
    """
    Build a SAM refiner, loading the checkpoint once.

    Parameters
    ----------
    checkpoint
        SAM checkpoint path; None builds a randomly initialised model (seeded
        by ``seed``; for tests and timing only)
    device
        'auto' | 'cpu' | 'cuda'
    model_type
        one of :data:`SAM_TYPES`
    min_score
        a refined mask is used where SAM's predicted IoU is at least this
    half
        fp16 autocast on CUDA
    seed
        torch seed of the random initialisation (when ``checkpoint`` is None)

    Raises
    ------
    SamWeightsError
        Missing, corrupt or other-variant checkpoint.

    """
    import torch

    from .maskrcnn import resolve_device
    registry, predictor_cls = _registry(model_type)
    dev = resolve_device(device)
    state = None
    if checkpoint is not None:
        state = read_sam_checkpoint(checkpoint, model_type=model_type)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = registry[model_type](checkpoint=None)
    if state is not None:
        try:
            missing, unexpected = model.load_state_dict(state, strict=False)
        except RuntimeError as exc:  # shape mismatches
            raise SamWeightsError(f'SAM checkpoint {checkpoint} does not fit a '
                                  f'{model_type}: {exc}') from exc
        if missing or unexpected:
            raise SamWeightsError(f'SAM checkpoint {checkpoint} does not fit a '
                                  f'{model_type}: missing {missing[:3]}, unexpected '
                                  f'{unexpected[:3]}')
    return SamRefiner(model, predictor_cls, model_type=model_type, device=dev,
                      min_score=min_score, half=half)


def build_sam_refiner(config: SamConfig, *, device: str = 'auto') -> SamRefiner | None:
    """
    Build the refiner the config asks for; None when SAM is disabled.

    An empty, missing or wrong checkpoint raises :class:`SamWeightsError` at start-up.
    """
    if not config.enabled:
        return None
    if not config.checkpoint:
        raise SamWeightsError('sam.enabled is true but sam.checkpoint is empty')
    return build_sam(config.checkpoint, device, model_type=config.model_type,
                     min_score=config.min_score)
