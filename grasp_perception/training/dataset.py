"""
COCO-format instance datasets, every category merged into one "object" class.

The layout is the one ``grasp-perception synth`` writes: ``DIR/annotations.json`` whose
``images[i]`` have ``file_name`` (the colour PNG, relative to DIR) and, for depth input,
an extra ``depth_file`` (16-bit PNG, millimetres, 0 = invalid). Any other COCO instance
dataset (SuctionNet, ARMBench, one's own annotations) works for ``rgb`` input.
"""
from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any, TYPE_CHECKING

import numpy as np

from .augment import augment_sample, AugmentParams
from ..camera import depth_from_millimetres
from ..segmentation.maskrcnn import encode_input, INPUTS

if TYPE_CHECKING:
    import torch

ANNOTATIONS = 'annotations.json'


def _read_image(path: Path, *, depth: bool) -> np.ndarray:
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f'cannot read image {path}')
    if depth:
        if img.ndim != 2 or img.dtype != np.uint16:
            raise ValueError(f'depth image {path} must be 16-bit single channel, got '
                             f'{img.dtype} {img.shape}')
        return depth_from_millimetres(img)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8)
    return img


class CocoInstanceDataset:
    """
    A COCO instance dataset as ``(image, target)`` pairs for torchvision's Mask R-CNN.

    Parameters
    ----------
    root
        dataset folder holding ``annotations.json`` and the images
    input
        'rgb' | 'depth' | 'rgbd' (the network input, see
        :func:`grasp_perception.segmentation.maskrcnn.encode_input`)
    augment
        apply :func:`augment_sample` (training) or not (validation)
    seed
        augmentation seed; the draw for an image depends on (seed, epoch, index),
        so runs and resumed runs are reproducible (see :meth:`set_epoch`)

    """

    def __init__(self, root: str | Path, *, input: str = 'rgb',  # noqa: A002
                 augment: bool = False,
                 seed: int = 0, params: AugmentParams = AugmentParams()) -> None:
        if input not in INPUTS:
            raise ValueError(f'input {input!r} is not one of {list(INPUTS)}')
        self.root = Path(root)
        ann_path = self.root / ANNOTATIONS
        if not ann_path.is_file():
            raise ValueError(f'{ann_path} does not exist (expected a COCO dataset folder '
                             'as `grasp-perception synth` writes)')
        try:
            data = json.loads(ann_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f'cannot read {ann_path}: {exc}') from exc
        if not isinstance(data, dict) or 'images' not in data or 'annotations' not in data:
            raise ValueError(f'{ann_path} is not a COCO instance file (needs images and '
                             'annotations)')
        self.input = input
        self.augment = augment
        self.seed = int(seed)
        self.params = params
        self.epoch = 0
        self.coco = merged_coco(data)
        self.image_ids = sorted(self.coco.getImgIds())
        if not self.image_ids:
            raise ValueError(f'{ann_path} lists no images')
        if input in ('depth', 'rgbd'):
            lacking = [i for i in self.image_ids if 'depth_file' not in self.coco.imgs[i]]
            if lacking:
                raise ValueError(f'input {input!r} needs depth, but {len(lacking)} images of '
                                 f'{ann_path} have no depth_file (e.g. image id {lacking[0]})')

    def __len__(self) -> int:
        return len(self.image_ids)

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch``."""
        self.epoch = int(epoch)

    def load(self, index: int) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
        """
        Load the raw sample of ``index``.

        Returns rgb (H, W, 3) uint8 or None, depth (H, W) float32 metres (NaN invalid)
        or None, and masks (N, H, W) bool (crowd annotations skipped).
        """
        info = self.coco.imgs[self.image_ids[index]]
        rgb = depth = None
        if self.input in ('rgb', 'rgbd'):
            rgb = _read_image(self.root / info['file_name'], depth=False)
        if self.input in ('depth', 'rgbd'):
            depth = _read_image(self.root / info['depth_file'], depth=True)
        first = rgb if rgb is not None else depth
        if first is None:
            raise ValueError(f'input {self.input!r} reads neither a colour nor a depth image')
        shape = first.shape[:2]
        if rgb is not None and depth is not None and depth.shape != shape:
            raise ValueError(f'image {info["file_name"]}: depth {depth.shape} vs colour '
                             f'{shape}')
        anns = [a for a in self.coco.imgToAnns.get(info['id'], []) if not a.get('iscrowd')]
        masks = np.zeros((len(anns), *shape), bool)
        for i, ann in enumerate(anns):
            m = self.coco.annToMask(ann)
            if m.shape != shape:
                raise ValueError(f'annotation {ann.get("id")} is {m.shape}, image {shape}')
            masks[i] = m > 0
        return rgb, depth, masks

    def __getitem__(self, index: int) -> tuple[torch.Tensor, dict]:
        """``(image (C, H, W) float32 tensor, target)`` with boxes, labels (all 1), masks."""
        import torch
        rgb, depth, masks = self.load(index)
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            rgb, depth, masks = augment_sample(rgb, depth, masks, rng=rng,
                                               params=self.params)
        image = encode_input(rgb, depth, self.input)
        boxes = masks_to_boxes(masks)
        keep = ((boxes[:, 2] - boxes[:, 0]) >= 2) & ((boxes[:, 3] - boxes[:, 1]) >= 2)
        masks, boxes = masks[keep], boxes[keep]
        target = {'boxes': torch.from_numpy(boxes),
                  'labels': torch.ones(len(boxes), dtype=torch.int64),
                  'masks': torch.from_numpy(masks.astype(np.uint8)),
                  'image_id': int(self.image_ids[index])}
        return torch.from_numpy(image), target


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """(N, H, W) bool -> (N, 4) float32 xyxy, inclusive-exclusive; empty masks give zeros."""
    boxes = np.zeros((len(masks), 4), np.float32)
    for i, m in enumerate(masks):
        rows = np.flatnonzero(m.any(axis=1))
        cols = np.flatnonzero(m.any(axis=0))
        if len(rows):
            boxes[i] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    return boxes


def merged_coco(data: dict) -> Any:
    """Index ``data`` as a pycocotools ``COCO`` with every category merged into 1."""
    from pycocotools.coco import COCO
    merged = dict(data)
    merged['categories'] = [{'id': 1, 'name': 'object', 'supercategory': 'object'}]
    merged['annotations'] = [{**a, 'category_id': 1} for a in data['annotations']]
    for i, a in enumerate(merged['annotations']):
        a.setdefault('id', i + 1)
        a.setdefault('iscrowd', 0)
    coco = COCO()
    coco.dataset = merged
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    from pycocotools import mask as mask_utils
    for ann in coco.anns.values():
        if 'area' not in ann and ann['image_id'] in coco.imgs:
            ann['area'] = float(mask_utils.area(coco.annToRLE(ann)))
    return coco


def collate(batch: list) -> tuple[list, list]:
    """Keep images of different sizes as lists (torchvision batches them itself)."""
    images, targets = zip(*batch)
    return list(images), list(targets)
