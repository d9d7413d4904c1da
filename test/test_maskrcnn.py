"""
The Mask R-CNN segmenter: input encoding, weight files and their errors, inference.

Real torchvision models on CPU with small inputs; weights are random but saved and
loaded through the same files the trainer writes.
"""
from __future__ import annotations

import dataclasses

from grasp_perception.camera import CameraIntrinsics
from grasp_perception.config import MaskRCNNConfig, SamConfig, SegmentationConfig
from grasp_perception.segmentation import maskrcnn as mr
from grasp_perception.segmentation import sam as sam_mod
from grasp_perception.segmentation.base import build_segmenter
from grasp_perception.types import Segmentation
import numpy as np
import pytest
import torch

W, H = 128, 96
K = CameraIntrinsics(fx=120.0, fy=120.0, cx=63.5, cy=47.5, width=W, height=H)


def _frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 0.8, np.float32)
    depth[20:60, 30:90] = 0.75
    depth[0, 0] = np.nan
    return rgb, depth


@pytest.fixture(scope='module')
def mobilenet_weights(tmp_path_factory):
    """Save a random-init rgbd MobileNetV3 model as the trainer writes it."""
    path = tmp_path_factory.mktemp('w') / 'mnv3_rgbd.pt'
    torch.manual_seed(0)
    model = mr.create_model('mobilenet_v3_fpn', input='rgbd', min_size=96)
    mr.save_weights(model, path, arch='mobilenet_v3_fpn', input='rgbd')
    return path


# -- input encoding --------------------------------------------------------------------

def test_depth_rendering_near_is_bright_invalid_is_zero():
    depth = np.full((10, 10), 1.0, np.float32)
    depth[2:5, 2:5] = 0.5
    depth[0, 0] = np.nan
    depth[9, 9] = 0.0
    img = mr.depth_intensity(depth)
    assert img.dtype == np.float32 and img.shape == (10, 10)
    assert img[0, 0] == 0.0 and img[9, 9] == 0.0
    assert img[3, 3] == pytest.approx(1.0) and img[7, 7] == pytest.approx(0.05)
    assert np.all(mr.depth_intensity(np.full((4, 4), np.nan)) == 0)


@pytest.mark.parametrize('input, channels', [('rgb', 3), ('depth', 3), ('rgbd', 4)])
def test_encode_input_channels(input, channels):  # noqa: A002
    rgb, depth = _frame()
    x = mr.encode_input(rgb, depth, input)
    assert x.shape == (channels, H, W) and x.dtype == np.float32
    assert 0.0 <= x.min() and x.max() <= 1.0
    if input == 'depth':
        np.testing.assert_array_equal(x[0], x[2])


def test_encode_input_errors():
    rgb, depth = _frame()
    with pytest.raises(ValueError, match='needs a depth image'):
        mr.encode_input(rgb, None, 'rgbd')
    with pytest.raises(ValueError, match='uint8'):
        mr.encode_input(rgb.astype(np.float32), None, 'rgb')
    with pytest.raises(ValueError, match='depth has shape'):
        mr.encode_input(rgb, depth[:10], 'rgbd')
    with pytest.raises(ValueError, match="input 'ir'"):
        mr.encode_input(rgb, depth, 'ir')


def test_fast_paste_matches_torchvision():
    from torchvision.models.detection.roi_heads import paste_masks_in_image
    rng = np.random.default_rng(1)
    probs = rng.random((6, 28, 28)).astype(np.float32)
    # Detector boxes are clipped to the image, as here.
    xy = rng.uniform(0, 80, (6, 2))
    wh = rng.uniform(3, 60, (6, 2))
    boxes = np.hstack([xy, np.minimum(xy + wh, [W - 1, H - 1])]).astype(np.float32)
    ours = mr.paste_masks(probs, boxes, (H, W), threshold=0.5)
    ref = paste_masks_in_image(torch.from_numpy(probs)[:, None], torch.from_numpy(boxes),
                               (H, W))[:, 0].numpy() > 0.5
    assert ours.shape == ref.shape == (6, H, W)
    assert (ours != ref).sum() <= 0.01 * max(ref.sum(), 1)  # rounding at mask borders


# -- CPU kernels -----------------------------------------------------------------------

def _random_norm_stats(model, seed: int = 1) -> None:
    """Give every batch norm non-trivial statistics, so that folding has work to do."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0.0, 0.2, generator=g)
            m.running_var.uniform_(0.5, 2.0, generator=g)
            m.weight.data.uniform_(0.5, 1.5, generator=g)
            m.bias.data.normal_(0.0, 0.2, generator=g)


@pytest.mark.parametrize('arch, frozen', [('resnet50_fpn', False), ('resnet50_fpn', True),
                                          ('mobilenet_v3_fpn', False)])
def test_fold_batchnorm_is_exact(arch, frozen):
    from torchvision.ops.misc import FrozenBatchNorm2d
    torch.manual_seed(0)
    model = mr.create_model(arch, min_size=96, frozen_bn=frozen)
    _random_norm_stats(model)
    if frozen:  # FrozenBatchNorm2d keeps its statistics in buffers: set them too
        g = torch.Generator().manual_seed(2)
        for m in model.modules():
            if isinstance(m, FrozenBatchNorm2d):
                m.running_var.uniform_(0.5, 2.0, generator=g)
                m.bias.normal_(0.0, 0.2, generator=g)
    model.eval()
    x = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        ref = model.backbone(x)
    with pytest.raises(ValueError, match='eval mode'):
        mr.fold_batchnorm(model.train())
    model.eval()
    norms = (torch.nn.BatchNorm2d, FrozenBatchNorm2d)
    before = sum(isinstance(m, norms) for m in model.modules())
    assert mr.fold_batchnorm(model) == before > 0  # every backbone norm has a conv before it
    assert not any(isinstance(m, norms) for m in model.modules())
    with torch.inference_mode():
        out = model.backbone(x)
    for key in ref:
        err = (out[key] - ref[key]).abs().max() / ref[key].abs().max()
        assert err < 1e-4, (key, float(err))


@pytest.mark.skipif(not mr.winograd_available(), reason='torch built without NNPACK')
@pytest.mark.parametrize('channels, size, batch, padding, bias', [
    (8, (10, 12), 1, 1, True), (16, (7, 7), 5, 1, False), (4, (9, 5), 2, 0, True)])
def test_winograd_conv_matches_conv2d(channels, size, batch, padding, bias):
    torch.manual_seed(0)
    model = torch.nn.Sequential(
        torch.nn.Conv2d(channels, 6, 3, padding=padding, bias=bias),
        torch.nn.Conv2d(6, 6, 3, stride=2),  # stride 2: not swapped
        torch.nn.Conv2d(6, 6, 1))  # 1x1: not swapped
    x = torch.randn(batch, channels, *size)
    with torch.inference_mode():
        ref = model(x)
    assert mr.use_winograd_convs(model) == 1
    assert type(model[0]).__name__ == 'WinogradConv2d' and type(model[1]) is torch.nn.Conv2d
    with torch.inference_mode():
        out = model(x)
        empty = model(x[:0])  # NNPACK rejects empty batches: the plain conv runs them
    assert out.shape == ref.shape and empty.shape == (0, *ref.shape[1:])
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4 * float(ref.abs().max()))
    # With autograd on, the ordinary convolution runs (and gradients flow).
    x.requires_grad_(True)
    model(x).sum().backward()
    assert x.grad is not None and x.grad.shape == x.shape


def test_cpu_kernels_give_the_same_detections(tmp_path):
    """The optimised CPU path finds the detections of the plain one, box and mask."""
    from scipy.optimize import linear_sum_assignment
    from torchvision.ops import box_iou
    torch.manual_seed(0)
    model = mr.create_model('mobilenet_v3_fpn', input='rgbd', min_size=96)
    _random_norm_stats(model)
    path = tmp_path / 'stats.pt'
    mr.save_weights(model, path, arch='mobilenet_v3_fpn', input='rgbd')
    kw = {'arch': 'mobilenet_v3_fpn', 'input': 'rgbd', 'min_size': 96,
          'score_threshold': 0.0, 'detections_per_image': 10, 'min_mask_area_px': 0}
    fast = mr.build_maskrcnn(path, 'cpu', **kw)
    plain = mr.build_maskrcnn(path, 'cpu', cpu_kernels=False, **kw)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.model.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in plain.model.modules())
    rgb, depth = _frame()
    a, b = plain.predict(rgb, depth), fast.predict(rgb, depth)
    assert len(a) == len(b) == 10
    iou = box_iou(torch.from_numpy(a.boxes), torch.from_numpy(b.boxes)).numpy()
    rows, cols = linear_sum_assignment(-iou)
    assert iou[rows, cols].min() > 0.99
    for r, c in zip(rows, cols):
        union = (a.masks[r] | b.masks[c]).sum()
        assert (a.masks[r] & b.masks[c]).sum() >= 0.95 * union
    np.testing.assert_allclose(np.sort(a.scores), np.sort(b.scores), atol=1e-4)


# -- weights files and their errors ----------------------------------------------------

def test_missing_weights_file(tmp_path):
    with pytest.raises(mr.WeightsError, match='does not exist'):
        mr.build_maskrcnn(tmp_path / 'none.pt', 'cpu', arch='mobilenet_v3_fpn')
    with pytest.raises(mr.WeightsError, match='maskrcnn.weights is empty'):
        mr.build_maskrcnn('', 'cpu')


def test_corrupt_weights_file(tmp_path, mobilenet_weights):
    junk = tmp_path / 'junk.pt'
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(mr.WeightsError, match='corrupt or not a torch checkpoint'):
        mr.build_maskrcnn(junk, 'cpu', arch='mobilenet_v3_fpn', input='rgbd')
    truncated = tmp_path / 'truncated.pt'
    truncated.write_bytes(mobilenet_weights.read_bytes()[:100000])
    with pytest.raises(mr.WeightsError, match='corrupt'):
        mr.build_maskrcnn(truncated, 'cpu', arch='mobilenet_v3_fpn', input='rgbd')
    other = tmp_path / 'other.pt'
    torch.save({'conv.weight': torch.zeros(3, 3)}, other)
    with pytest.raises(mr.WeightsError, match='not a torchvision Mask R-CNN'):
        mr.build_maskrcnn(other, 'cpu', arch='mobilenet_v3_fpn')


def test_wrong_architecture_names_both(mobilenet_weights):
    with pytest.raises(mr.WeightsError, match=r'holds a mobilenet_v3_fpn .* maskrcnn\.arch '
                       r"is 'resnet50_fpn'"):
        mr.build_maskrcnn(mobilenet_weights, 'cpu', arch='resnet50_fpn', input='rgbd')
    with pytest.raises(mr.WeightsError, match="trained with input 'rgbd' but maskrcnn.input "
                       "is 'depth'"):
        mr.build_maskrcnn(mobilenet_weights, 'cpu', arch='mobilenet_v3_fpn', input='depth')


def test_mismatching_tensors_are_reported(tmp_path, mobilenet_weights):
    obj = torch.load(mobilenet_weights, weights_only=True)
    obj['state_dict']['roi_heads.mask_predictor.conv5_mask.weight'] = torch.zeros(1, 1, 2, 2)
    bad = tmp_path / 'bad_shape.pt'
    torch.save(obj, bad)
    with pytest.raises(mr.WeightsError, match='shape mismatch'):
        mr.build_maskrcnn(bad, 'cpu', arch='mobilenet_v3_fpn', input='rgbd')


def test_coco_checkpoint_classes_are_merged(tmp_path):
    """
    Load torchvision's 91-class layout and merge its classes into one object.

    Overlapping detections of different classes merge by class-agnostic NMS.
    """
    from torchvision.models.detection import maskrcnn_resnet50_fpn
    torch.manual_seed(3)
    coco = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
    path = tmp_path / 'coco.pth'
    torch.save(coco.state_dict(), path)
    state, info = mr.read_weights(path)
    assert (info.arch, info.num_classes, info.input, info.from_trainer) == (
        'resnet50_fpn', 91, None, False)
    pred = mr.build_maskrcnn(path, 'cpu', arch='resnet50_fpn', input='rgb', min_size=96,
                             score_threshold=0.0, nms_threshold=0.3,
                             detections_per_image=15, rpn_post_nms_top_n=100,
                             min_mask_area_px=0)
    seg = pred.predict(_frame()[0])
    assert 0 < len(seg) <= 15 and seg.masks.shape[1:] == (H, W)
    from torchvision.ops import box_iou
    iou = box_iou(torch.from_numpy(seg.boxes), torch.from_numpy(seg.boxes)).numpy()
    np.fill_diagonal(iou, 0.0)
    assert iou.max() <= 0.3 + 1e-6
    assert np.all(np.diff(seg.scores) <= 0)


# -- the segmenter ---------------------------------------------------------------------

def _config(weights, **kw) -> SegmentationConfig:
    mc = MaskRCNNConfig(weights=str(weights), arch='mobilenet_v3_fpn', input='rgbd',
                        device='cpu', min_size=96, score_threshold=0.0,
                        detections_per_image=12, min_mask_area_px=0)
    return SegmentationConfig(segmenter='maskrcnn', maskrcnn=mc, **kw)


def test_segmenter_plugs_into_build_segmenter(mobilenet_weights):
    seg = build_segmenter(_config(mobilenet_weights))
    assert seg.name == 'maskrcnn' and seg.refiner is None
    rgb, depth = _frame()
    out = seg.segment(rgb, depth, K)
    assert isinstance(out, Segmentation)
    assert 0 < len(out) <= 12 and out.masks.shape[1:] == (H, W) and out.masks.dtype == bool
    assert out.boxes.shape == (len(out), 4) and np.all(out.scores >= 0)
    # Loaded once: the same segmenter gives the same answer again.
    again = seg.segment(rgb, depth, K)
    np.testing.assert_array_equal(out.masks, again.masks)


def test_frame_without_detections_gives_an_empty_segmentation(mobilenet_weights):
    # Scores are never above 1: nothing is detected.
    cfg = _config(mobilenet_weights)
    cfg = dataclasses.replace(cfg, maskrcnn=dataclasses.replace(cfg.maskrcnn,
                                                                score_threshold=1.0))
    seg = build_segmenter(cfg)
    out = seg.segment(*_frame(), K)
    assert len(out) == 0 and out.masks.shape == (0, H, W) and out.boxes.shape == (0, 4)


def test_segmenter_rejects_bad_frames(mobilenet_weights):
    seg = build_segmenter(_config(mobilenet_weights))
    rgb, depth = _frame()
    with pytest.raises(ValueError, match='depth has shape'):
        seg.segment(rgb, depth[:, :10], K)
    with pytest.raises(ValueError, match='uint8'):
        seg.segment(rgb.astype(float), depth, K)
    with pytest.raises(ValueError, match='intrinsics are for'):
        seg.segment(rgb, depth, K.scaled(0.5))


def test_sam_enabled_needs_a_checkpoint_that_exists(mobilenet_weights):
    # Running without the refinement that was asked for would hide a deployment mistake.
    with pytest.raises(sam_mod.SamWeightsError, match='sam.checkpoint is empty'):
        build_segmenter(_config(mobilenet_weights, sam=SamConfig(enabled=True, checkpoint='')))
    with pytest.raises(sam_mod.SamWeightsError, match='does not exist'):
        build_segmenter(_config(mobilenet_weights, sam=SamConfig(
            enabled=True, checkpoint='/nonexistent/sam_vit_b.pth')))


def test_cuda_request_without_gpu_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip('a GPU is present')
    with pytest.raises(ValueError, match='no CUDA GPU'):
        mr.build_maskrcnn(None, 'cuda', arch='mobilenet_v3_fpn')
