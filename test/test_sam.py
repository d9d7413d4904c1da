"""SAM box-prompt refinement: a real (randomly initialised) vit_b on CPU, merge rules, files."""
from __future__ import annotations

import importlib.util

from grasp_perception.config import SamConfig
from grasp_perception.segmentation import sam as sam_mod
from grasp_perception.types import Segmentation
import numpy as np
import pytest
import torch

W, H = 160, 120


def _segmentation() -> Segmentation:
    masks = np.zeros((3, H, W), bool)
    masks[0, 10:40, 10:60] = True
    masks[1, 50:100, 70:150] = True
    masks[2, 60:70, 10:30] = True
    return Segmentation.from_masks(masks, np.array([0.9, 0.8, 0.7]))


@pytest.fixture(scope='module')
def vit_b():
    return sam_mod.build_sam(None, 'cpu', model_type='vit_b', min_score=0.5, seed=0)


def test_random_vit_b_returns_one_mask_per_box(vit_b):
    """Encode the image once, prompt all boxes in one batch (CPU: ~20 s for vit_b)."""
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    seg = _segmentation()
    refined = vit_b.refine(rgb, seg)
    iou = vit_b.last_scores
    assert refined.masks.shape == (3, H, W) and refined.masks.dtype == bool
    assert iou.shape == (3,) and np.all(np.isfinite(iou))
    for i in np.flatnonzero(iou < vit_b.min_score):  # not confident: detector mask kept
        np.testing.assert_array_equal(refined.masks[i], seg.masks[i])
    np.testing.assert_array_equal(refined.scores, seg.scores)
    np.testing.assert_array_equal(refined.boxes, seg.boxes)
    empty = vit_b.predict_boxes(rgb, np.zeros((0, 4)))
    assert empty[0].shape == (0, H, W) and empty[1].shape == (0,)
    with pytest.raises(ValueError, match='masks are'):
        vit_b.refine(rgb[:50], seg)


def test_merge_keeps_the_detector_mask_below_min_score():
    seg = _segmentation()
    sam_masks = np.zeros_like(seg.masks)
    sam_masks[0, 12:38, 12:58] = True
    sam_masks[1, 55:95, 75:145] = True  # confident but...
    iou = np.array([0.95, 0.5, 0.99], np.float32)  # ...too low for 1; 2 is empty
    out = sam_mod.merge_refined(seg, sam_masks, iou, min_score=0.8)
    np.testing.assert_array_equal(out.masks[0], sam_masks[0])
    np.testing.assert_array_equal(out.masks[1], seg.masks[1])
    np.testing.assert_array_equal(out.masks[2], seg.masks[2])
    with pytest.raises(ValueError, match='do not match'):
        sam_mod.merge_refined(seg, sam_masks[:2], iou[:2], min_score=0.8)
    none = sam_mod.merge_refined(Segmentation.empty((H, W)), np.zeros((0, H, W), bool),
                                 np.zeros(0, np.float32), min_score=0.8)
    assert none.masks.shape == (0, H, W)


def test_checkpoint_errors(tmp_path):
    with pytest.raises(sam_mod.SamWeightsError, match='does not exist'):
        sam_mod.read_sam_checkpoint(tmp_path / 'sam.pth', model_type='vit_b')
    junk = tmp_path / 'junk.pth'
    junk.write_bytes(b'\x00not a checkpoint' * 100)
    with pytest.raises(sam_mod.SamWeightsError, match='corrupt'):
        sam_mod.read_sam_checkpoint(junk, model_type='vit_b')
    # A vit_h checkpoint (by its 1280-wide embedding) given for vit_b.
    huge = tmp_path / 'sam_vit_h.pth'
    torch.save({'image_encoder.pos_embed': torch.zeros(1, 64, 64, 1280)}, huge)
    with pytest.raises(sam_mod.SamWeightsError, match='holds a SAM vit_h but sam.model_type '
                       "is 'vit_b'"):
        sam_mod.read_sam_checkpoint(huge, model_type='vit_b')
    other = tmp_path / 'other.pth'
    torch.save({'backbone.weight': torch.zeros(2)}, other)
    with pytest.raises(sam_mod.SamWeightsError, match='not a SAM checkpoint'):
        sam_mod.read_sam_checkpoint(other, model_type='vit_b')


def test_saved_vit_b_loads_back(tmp_path, vit_b):
    path = tmp_path / 'sam_vit_b.pth'
    torch.save(vit_b.predictor.model.state_dict(), path)
    state = sam_mod.read_sam_checkpoint(path, model_type='vit_b')
    assert sam_mod.identify_sam(state) == 'vit_b'
    refiner = sam_mod.build_sam_refiner(
        SamConfig(enabled=True, checkpoint=str(path), model_type='vit_b', min_score=0.5),
        device='cpu')
    assert refiner is not None and refiner.min_score == 0.5
    a = refiner.predictor.model.state_dict()
    b = vit_b.predictor.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in b)


def test_disabled_or_unknown_variants():
    assert sam_mod.build_sam_refiner(SamConfig(enabled=False)) is None
    with pytest.raises(ValueError, match="model_type 'vit_x'"):
        sam_mod.build_sam(None, 'cpu', model_type='vit_x')
    if importlib.util.find_spec('mobile_sam') is None:
        with pytest.raises(ValueError, match='mobile_sam package'):
            sam_mod.build_sam(None, 'cpu', model_type='vit_t')
