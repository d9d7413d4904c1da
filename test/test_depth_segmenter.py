"""Known-answer tests of the weight-free depth segmenter."""
from __future__ import annotations

from grasp_perception.camera import CameraIntrinsics
from grasp_perception.config import DepthSegmenterConfig
from grasp_perception.segmentation.depth import DepthSegmenter
import numpy as np
import pytest

K = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    if axis == 'x':
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == 'y':
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def render_boxes(boxes: list[dict], *, camera_height: float = 0.8, noise: float = 0.0,
                 floor: bool = True, rng=None):
    """Ray-cast oriented boxes on a floor (z = 0) seen by a camera looking straight down.

    Each box is ``{'center': (x, y, z), 'size': (l, w, h), 'R': 3x3, 'color': (r, g, b)}``
    in the base frame (+Z up). Returns ``rgb, depth, ids`` (ids 0 = floor / nothing).
    """
    rng = np.random.default_rng(rng)
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    d_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    # Camera +X = base +X, camera +Y = base -Y, camera +Z = base -Z.
    r_cb = np.diag([1.0, -1.0, -1.0])
    origin = np.array([0.0, 0.0, camera_height])
    d = d_cam @ r_cb.T
    depth = np.full(u.shape, np.inf)
    normal = np.zeros(u.shape + (3,))
    ids = np.zeros(u.shape, np.int32)
    if floor:
        depth[:] = camera_height  # the ray's z-component in the camera is 1
        normal[:] = (0.0, 0.0, 1.0)
    for i, box in enumerate(boxes, start=1):
        r = np.asarray(box.get('R', np.eye(3)))
        half = np.asarray(box['size']) / 2.0
        o = r.T @ (origin - np.asarray(box['center']))
        dl = d @ r
        with np.errstate(divide='ignore', invalid='ignore'):
            t1 = (-half - o) / dl
            t2 = (half - o) / dl
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        tnear = np.nanmax(tmin, axis=-1)
        tfar = np.nanmin(tmax, axis=-1)
        hit = (tnear <= tfar) & (tnear > 0) & (tnear < depth)
        axis = np.argmax(tmin, axis=-1)
        n_local = np.zeros(u.shape + (3,))
        np.put_along_axis(n_local, axis[..., None],
                          -np.sign(np.take_along_axis(dl, axis[..., None], -1)), -1)
        depth[hit] = tnear[hit]
        normal[hit] = (n_local @ r.T)[hit]
        ids[hit] = i
    shade = 0.35 + 0.65 * np.clip(normal @ np.array([0.2, 0.3, 0.93]), 0, 1)
    colors = np.array([(0.55, 0.55, 0.5)] + [b.get('color', (0.8, 0.3, 0.2)) for b in boxes])
    rgb = (np.clip(colors[ids] * shade[..., None], 0, 1) * 255).astype(np.uint8)
    depth = depth.astype(np.float32)
    depth[~np.isfinite(depth)] = np.nan
    if noise > 0:
        depth += (rng.normal(0.0, 1.0, depth.shape) * noise * depth ** 2).astype(np.float32)
    return rgb, depth, ids


def _box(center, size, *, tilt=0.0, yaw=0.0, color=(0.8, 0.3, 0.2)) -> dict:
    r = _rot('z', yaw) @ _rot('x', tilt)
    return {'center': center, 'size': size, 'R': r, 'color': color}


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _match(seg, ids: np.ndarray) -> list[float]:
    """Best IoU of each ground-truth object against the predicted masks."""
    out = []
    for i in range(1, ids.max() + 1):
        gt = ids == i
        out.append(max((_iou(m, gt) for m in seg.masks), default=0.0))
    return out


@pytest.fixture(scope='module')
def segmenter() -> DepthSegmenter:
    """Segmenter with the default config, shared by the tests."""
    return DepthSegmenter(DepthSegmenterConfig())


def test_box_on_floor_excludes_floor(segmenter):
    """A single box on the floor gives one mask without the floor."""
    rgb, depth, ids = render_boxes([_box((0.02, -0.01, 0.03), (0.10, 0.07, 0.06))],
                                   noise=0.0015, rng=1)
    seg = segmenter.segment(rgb, depth, K)
    assert len(seg) == 1
    assert _iou(seg.masks[0], ids == 1) > 0.9
    assert not (seg.masks[0] & (ids == 0)).sum() > 0.05 * (ids == 1).sum()
    assert 0.0 <= seg.scores[0] <= 1.0


def test_two_boxes_of_different_height_side_by_side(segmenter):
    """Touching boxes 30 mm apart in height give two masks of the right areas."""
    # Touching along x = 0; tops at 40 mm and 70 mm.
    boxes = [_box((-0.04, 0.0, 0.02), (0.08, 0.09, 0.04), color=(0.2, 0.5, 0.8)),
             _box((0.035, 0.0, 0.035), (0.07, 0.09, 0.07), color=(0.2, 0.5, 0.8))]
    rgb, depth, ids = render_boxes(boxes, noise=0.0015, rng=2)
    seg = segmenter.segment(rgb, depth, K)
    assert len(seg) == 2
    ious = _match(seg, ids)
    assert min(ious) > 0.85, ious
    areas = sorted(int(m.sum()) for m in seg.masks)
    true = sorted(int((ids == i).sum()) for i in (1, 2))
    np.testing.assert_allclose(areas, true, rtol=0.12)


def test_touching_boxes_same_height_different_tilt(segmenter):
    """A crease separates touching boxes of the same colour and height."""
    # Same colour, same top height at the seam; one tilted 20 deg about the seam's axis.
    boxes = [_box((-0.045, 0.0, 0.025), (0.09, 0.10, 0.05), color=(0.7, 0.7, 0.2)),
             _box((0.046, 0.0, 0.025), (0.09, 0.10, 0.05), tilt=0.0, yaw=0.0,
                  color=(0.7, 0.7, 0.2))]
    boxes[1]['R'] = _rot('y', -20.0)
    boxes[1]['center'] = (0.052, 0.0, 0.037)
    rgb, depth, ids = render_boxes(boxes, noise=0.0015, rng=3)
    seg = segmenter.segment(rgb, depth, K)
    ious = _match(seg, ids)
    assert len(seg) == 2, ious
    assert min(ious) > 0.8, ious


def test_touching_boxes_same_height_different_colour(segmenter):
    """Colour separates touching boxes of the same height and tilt."""
    boxes = [_box((-0.04, 0.0, 0.03), (0.08, 0.10, 0.06), color=(0.85, 0.2, 0.2)),
             _box((0.04, 0.0, 0.03), (0.08, 0.10, 0.06), color=(0.2, 0.3, 0.85))]
    rgb, depth, ids = render_boxes(boxes, noise=0.0015, rng=4)
    seg = segmenter.segment(rgb, depth, K)
    ious = _match(seg, ids)
    assert len(seg) == 2, ious
    assert min(ious) > 0.8, ious


def test_box_faces_stay_one_object(segmenter):
    """The top and side faces of one box are merged into one mask."""
    # Far from the optical axis two faces (top and side) are visible: still one object.
    rgb, depth, ids = render_boxes([_box((0.18, 0.0, 0.06), (0.08, 0.08, 0.12))],
                                   noise=0.0015, rng=5)
    seg = segmenter.segment(rgb, depth, K)
    assert len(seg) == 1
    assert _iou(seg.masks[0], ids == 1) > 0.85


def test_empty_scene_gives_no_masks(segmenter):
    """An empty floor gives no masks."""
    rgb, depth, _ = render_boxes([], noise=0.0015, rng=6)
    seg = segmenter.segment(rgb, depth, K)
    assert len(seg) == 0
    assert seg.masks.shape == (0, 480, 640)


def test_all_nan_depth_gives_empty(segmenter):
    """All-invalid depth gives an empty segmentation."""
    rgb = np.zeros((480, 640, 3), np.uint8)
    seg = segmenter.segment(rgb, np.full((480, 640), np.nan, np.float32), K)
    assert len(seg) == 0 and seg.masks.shape == (0, 480, 640)


@pytest.mark.parametrize('rgb_shape, depth_shape, word', [
    ((480, 640, 3), (240, 320), '(240, 320)'),
    ((240, 320, 3), (480, 640), '(240, 320, 3)'),
    ((480, 640), (480, 640), '(480, 640)'),
    ((480, 640, 3), (480, 640, 1), '(480, 640, 1)'),
])
def test_wrong_shapes_raise(segmenter, rgb_shape, depth_shape, word):
    """Mismatched or malformed shapes raise ValueError naming them."""
    rgb = np.zeros(rgb_shape, np.uint8)
    depth = np.ones(depth_shape, np.float32)
    with pytest.raises(ValueError, match=word.replace('(', r'\(').replace(')', r'\)')):
        segmenter.segment(rgb, depth, K)


def _ap50(masks_per_image, scores_per_image, gt_per_image) -> float:
    """COCO segmentation AP at IoU 0.5 (pycocotools) of one class."""
    import contextlib
    import io

    from pycocotools import mask as mask_util
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    def rle(m):
        r = mask_util.encode(np.asfortranarray(m.astype(np.uint8)))
        r['counts'] = r['counts'].decode()
        return r

    images, anns, dets = [], [], []
    for i, (masks, scores, ids) in enumerate(zip(masks_per_image, scores_per_image,
                                                 gt_per_image)):
        images.append({'id': i, 'width': ids.shape[1], 'height': ids.shape[0]})
        for g in np.unique(ids[ids > 0]):
            r = rle(ids == g)
            anns.append({'id': len(anns) + 1, 'image_id': i, 'category_id': 1,
                         'segmentation': r, 'area': float(mask_util.area(r)),
                         'bbox': list(mask_util.toBbox(r)), 'iscrowd': 0})
        for m, sc in zip(masks, scores):
            dets.append({'image_id': i, 'category_id': 1, 'segmentation': rle(m),
                         'score': float(sc)})
    if not dets:
        return 0.0
    gt = COCO()
    gt.dataset = {'images': images, 'annotations': anns, 'categories': [{'id': 1}]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(dets), 'segm')
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return float(ev.stats[1])


def test_ap50_on_generated_easy_bins(segmenter):
    """AP50 against the visible ground-truth masks of a few seeded easy bins."""
    scene_mod = pytest.importorskip('grasp_perception.sim.scene')
    masks, scores, gts = [], [], []
    for seed in range(5):
        scene = scene_mod.generate_scene(rng=seed, difficulty='easy')
        seg = segmenter.segment(scene.rgb, scene.depth, scene.intrinsics)
        assert seg.masks.shape[1:] == scene.depth.shape
        assert np.all((seg.scores >= 0) & (seg.scores <= 1))
        # No mask lies mostly on the bin.
        for m in seg.masks:
            assert (scene.instance_ids[m] == 0).mean() < 0.5
        masks.append(seg.masks)
        scores.append(seg.scores)
        gts.append(scene.instance_ids)
    assert _ap50(masks, scores, gts) > 0.55
