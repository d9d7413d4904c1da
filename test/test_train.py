"""
Training the class-agnostic Mask R-CNN: augmentation, loss going down, files, resume.

Real torchvision models on CPU (MobileNetV3-FPN, 160x120 images) and a COCO dataset the
test writes itself: flat boxes and discs on a bin floor, colour plus 16-bit depth.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
from grasp_perception.segmentation.maskrcnn import build_maskrcnn, WeightsError
from grasp_perception.training import train as train_cmd
from grasp_perception.training.augment import augment_sample, AugmentParams
from grasp_perception.training.dataset import CocoInstanceDataset, masks_to_boxes
import numpy as np
from pycocotools import mask as mask_utils
import pytest
import torch

W, H = 160, 120
FLOOR_M = 0.8


def make_dataset(root: Path, *, n: int, rng: int) -> Path:
    """Write ``n`` scenes of 2-4 flat objects as the ``synth`` layout (COCO + depth)."""
    rng = np.random.default_rng(rng)
    (root / 'images').mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    for i in range(n):
        rgb = np.full((H, W, 3), (90, 110, 100), np.uint8)
        rgb += rng.integers(0, 12, (H, W, 3), dtype=np.uint8)
        depth = np.full((H, W), FLOOR_M, np.float32)
        labels = np.zeros((H, W), np.int32)
        for j in range(int(rng.integers(2, 5))):
            m = np.zeros((H, W), np.uint8)
            cx, cy = rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * H
            r = rng.uniform(0.12, 0.22) * H
            if j % 2:
                cv2.circle(m, (int(cx), int(cy)), int(r), 1, -1)
            else:
                corners = cv2.boxPoints(((cx, cy), (2 * r, r), rng.uniform(0, 180)))
                cv2.fillPoly(m, [corners.astype(np.int32)], 1)
            sel = m > 0
            depth[sel] = FLOOR_M - 0.03 - 0.02 * j  # later objects lie on top
            rgb[sel] = rng.integers(40, 255, 3)
            labels[sel] = j + 1
        for j in np.unique(labels[labels > 0]):
            m = labels == j
            if m.sum() < 30:
                continue
            rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
            rle['counts'] = rle['counts'].decode('ascii')
            anns.append({'id': len(anns) + 1, 'image_id': i + 1, 'category_id': 1,
                         'segmentation': rle, 'area': float(m.sum()),
                         'bbox': mask_utils.toBbox(rle).tolist(), 'iscrowd': 0})
        cv2.imwrite(str(root / f'images/{i:06d}_color.png'), rgb[:, :, ::-1])
        cv2.imwrite(str(root / f'images/{i:06d}_depth.png'),
                    np.rint(depth * 1000).astype(np.uint16))
        images.append({'id': i + 1, 'file_name': f'images/{i:06d}_color.png',
                       'depth_file': f'images/{i:06d}_depth.png', 'width': W, 'height': H})
    (root / 'annotations.json').write_text(json.dumps(
        {'images': images, 'annotations': anns,
         'categories': [{'id': 1, 'name': 'object'}]}))
    return root


@pytest.fixture(scope='module')
def data(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp('train2'), n=2, rng=0)


@pytest.fixture(scope='module')
def synth_data(tmp_path_factory) -> Path:
    """Two rendered bin scenes written by the ``synth`` command's function."""
    from grasp_perception.sim.synth import synthesize
    out = tmp_path_factory.mktemp('synth')
    synthesize(out, scenes=2, seed=0, bag=False)
    return out


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    return parser.parse_args(argv)


# -- augmentation ----------------------------------------------------------------------

@pytest.mark.parametrize('seed', range(6))
def test_augment_moves_colour_depth_and_masks_together(seed):
    rng = np.random.default_rng(100 + seed)
    masks = np.zeros((2, H, W), bool)
    masks[0, 20:60, 30:90] = True
    masks[1, 70:100, 100:150] = True
    depth = np.full((H, W), FLOOR_M, np.float32)
    rgb = np.full((H, W, 3), 100, np.uint8)
    for m, z in zip(masks, (0.7, 0.75)):
        depth[m] = z
        rgb[m] = (250, 10, 10)
    out_rgb, out_depth, out_masks = augment_sample(rgb, depth, masks, rng=rng)
    assert out_masks.shape[0] == 2 and out_rgb.shape[:2] == out_depth.shape
    assert out_masks.shape[1:] in ((H, W), (W, H))  # 90/270 degree rotations swap sides
    # Depth is only moved, never changed: every mask pixel still carries its object's depth.
    assert np.all(out_depth[out_masks[0]] == np.float32(0.7))
    assert np.all(out_depth[out_masks[1]] == np.float32(0.75))
    # Brightness 0.7-1.3 leaves red objects red.
    inside = out_rgb[out_masks[0]]
    assert np.all(inside[:, 0].astype(int) > inside[:, 1].astype(int) + 100)
    # A shift of at most 10% keeps most of each object.
    assert out_masks[0].sum() >= 0.5 * masks[0].sum()


def test_augment_without_shift_keeps_areas_and_covers_all_rotations():
    params = AugmentParams(shift_fraction=0.0, blur_prob=0.0)
    masks = np.zeros((1, H, W), bool)
    masks[0, 10:30, 10:80] = True
    shapes = set()
    for seed in range(40):
        _, depth, out = augment_sample(None, np.ones((H, W), np.float32), masks, rng=seed,
                                       params=params)
        assert out.sum() == masks.sum()
        shapes.add(out.shape[1:])
    assert shapes == {(H, W), (W, H)}


def test_augment_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match='rgb has shape'):
        augment_sample(np.zeros((10, 10, 3), np.uint8), None, np.zeros((1, 12, 10), bool))


def test_masks_to_boxes_is_inclusive_exclusive():
    m = np.zeros((2, 10, 10), bool)
    m[0, 2:5, 3:7] = True
    assert masks_to_boxes(m).tolist() == [[3, 2, 7, 5], [0, 0, 0, 0]]


# -- dataset ---------------------------------------------------------------------------

def test_dataset_reads_the_synth_layout(data):
    ds = CocoInstanceDataset(data, input='rgbd')
    image, target = ds[0]
    assert image.shape == (4, H, W) and image.dtype == torch.float32
    n = len(target['boxes'])
    assert n >= 2 and target['masks'].shape == (n, H, W)
    assert torch.all(target['labels'] == 1)
    # Objects are nearer than the floor, so brighter in the rendered depth channel.
    obj = target['masks'].bool().any(0)
    assert image[3][obj].mean() > image[3][~obj].mean() + 0.3


def test_dataset_errors(tmp_path, data):
    with pytest.raises(ValueError, match='annotations.json does not exist'):
        CocoInstanceDataset(tmp_path, input='rgb')
    d = json.loads((data / 'annotations.json').read_text())
    for im in d['images']:
        del im['depth_file']
    (tmp_path / 'annotations.json').write_text(json.dumps(d))
    CocoInstanceDataset(tmp_path, input='rgb')  # colour-only datasets are fine for rgb
    with pytest.raises(ValueError, match='no depth_file'):
        CocoInstanceDataset(tmp_path, input='depth')


# -- training --------------------------------------------------------------------------

def test_lr_schedule_is_two_phase_with_warmup():
    kw = {'total': 100, 'heads_iters': 25, 'lr': 0.01, 'warmup': 10}
    assert train_cmd.lr_at(0, **kw) == pytest.approx(0.001)
    assert train_cmd.lr_at(10, **kw) == pytest.approx(0.01)
    assert train_cmd.lr_at(24, **kw) == pytest.approx(0.01)
    assert train_cmd.lr_at(25, **kw) == pytest.approx(0.001)


def test_heads_phase_freezes_the_backbone_body_only():
    from grasp_perception.segmentation.maskrcnn import create_model
    model = create_model('mobilenet_v3_fpn', min_size=96)
    train_cmd.set_phase(model, True)
    assert not any(p.requires_grad for p in model.backbone.body.parameters())
    assert all(p.requires_grad for p in model.backbone.fpn.parameters())
    assert all(p.requires_grad for p in model.roi_heads.parameters())
    bn = [m for m in model.backbone.body.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bn and not any(m.training for m in bn) and model.roi_heads.training
    train_cmd.set_phase(model, False)
    assert all(p.requires_grad for p in model.parameters()) and all(m.training for m in bn)


def test_training_lowers_the_loss_and_the_weights_load_back(data, tmp_path):
    out = tmp_path / 'model.pt'
    torch.manual_seed(0)
    result = train_cmd.train(data, arch='mobilenet_v3_fpn', input='depth', out=out,
                             max_iters=16, device='cpu', batch_size=2, min_size=120,
                             rois_per_image=64, augment=False, progress=False,
                             checkpoint_every=1000)
    losses = np.array(result.losses)
    assert len(losses) == 16 and np.all(np.isfinite(losses))
    assert losses[-4:].mean() < 0.8 * losses[:4].mean(), losses.round(3)
    assert out.is_file() and Path(result.checkpoint).is_file()

    # Two loads with different random initialisations give identical outputs: the file
    # holds every weight.
    rgb, depth, _ = CocoInstanceDataset(data, input='depth').load(0)
    kw = {'arch': 'mobilenet_v3_fpn', 'input': 'depth', 'min_size': 120,
          'score_threshold': 0.0, 'detections_per_image': 10, 'min_mask_area_px': 0}
    a = build_maskrcnn(out, 'cpu', seed=1, **kw).predict(rgb, depth)
    b = build_maskrcnn(out, 'cpu', seed=2, **kw).predict(rgb, depth)
    assert len(a) > 0
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.masks, b.masks)
    random = build_maskrcnn(None, 'cpu', seed=1, **kw).predict(rgb, depth)
    assert random.scores.shape != a.scores.shape or not np.array_equal(random.scores,
                                                                       a.scores)
    with pytest.raises(WeightsError, match="trained with input 'depth'"):
        build_maskrcnn(out, 'cpu', arch='mobilenet_v3_fpn', input='rgb')


def test_synth_dataset_loads_with_augmentation(synth_data):
    ds = CocoInstanceDataset(synth_data, input='rgbd', augment=True, seed=3)
    image, target = ds[0]
    assert image.shape[0] == 4 and image.shape[1:] in ((480, 640), (640, 480))
    n = len(target['boxes'])
    assert n >= 1 and target['masks'].shape == (n, *image.shape[1:])
    boxes = target['boxes']
    assert torch.all(boxes[:, 2] > boxes[:, 0]) and torch.all(boxes[:, 3] > boxes[:, 1])


def test_cli_trains_validates_resumes(synth_data, tmp_path):
    data = synth_data
    out = tmp_path / 'cli.pt'
    common = ['--data', str(data), '--val', str(data), '--arch', 'mobilenet_v3_fpn',
              '--input', 'rgbd', '--device', 'cpu', '--out', str(out), '--min-size', '96',
              '--batch-size', '2', '--checkpoint-every', '1', '--heads-fraction', '0.5',
              '--rois-per-image', '32']
    assert train_cmd.main(_parse(common + ['--max-iters', '2'])) == 0
    ckpt = torch.load(str(out) + '.ckpt', weights_only=True)
    assert ckpt['iteration'] == 2
    # One epoch = 1 iteration (2 images, batch 2): validated after each.
    assert len(ckpt['val']) == 2 and all(0.0 <= v['AP'] <= 1.0 for v in ckpt['val'])
    # The resume file must match the run it continues.
    assert train_cmd.main(_parse(common + ['--max-iters', '3', '--resume',
                                           str(out) + '.ckpt'])) == 2
    # Resuming a 4-iteration run interrupted after 2 (its checkpoint says total 4).
    ckpt['total'] = 4
    torch.save(ckpt, tmp_path / 'partial.ckpt')
    assert train_cmd.main(_parse(common + ['--max-iters', '4', '--resume',
                                           str(tmp_path / 'partial.ckpt')])) == 0
    done = torch.load(str(out) + '.ckpt', weights_only=True)
    assert done['iteration'] == 4 and len(done['losses']) == 4
    weights = torch.load(out, weights_only=True)
    assert weights['arch'] == 'mobilenet_v3_fpn' and weights['input'] == 'rgbd'
    assert weights['iterations'] == 4


def test_cli_reports_bad_data(tmp_path, capsys):
    args = _parse(['--data', str(tmp_path), '--max-iters', '1', '--out',
                   str(tmp_path / 'x.pt'), '--device', 'cpu'])
    assert train_cmd.main(args) == 2
    assert 'annotations.json does not exist' in capsys.readouterr().err
