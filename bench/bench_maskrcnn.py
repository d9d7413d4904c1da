"""
Per-frame CPU time of the Mask R-CNN variants and of SAM box-prompt refinement.

Timing runs on random-init weights. Random RPN scores differ from trained ones, so every
run is forced to exactly ``--detections`` detections (score threshold 0, the top N
kept), the same for the baseline and ours. After the RPN's NMS a random model keeps
only ~450 proposals where a trained one keeps all 1000 (measured on the project's
trained MobileNetV3 model), so the RPN's NMS threshold is raised to 1 for every variant:
the box head then sees as many proposals as with trained weights.

The baseline is torchvision's own forward with its defaults (1000/1000 test-time RPN
proposals, oneDNN convolutions with separate batch norms, full-image float mask pasting),
followed by the thresholding any caller needs; "ours" is the project's segmenter path
(``MaskRCNNSegmenter.segment``: input encoding, batch norms folded into the
convolutions, Winograd 3x3 convolutions, 300 proposals, staged forward, in-box OpenCV
pasting, minimum-area filter). The ablations switch one of these off. All variants of
one arch and size run interleaved in the same process, on the same weights, so the ratio
holds even on a busy machine; absolute numbers move with the load, which is printed.
Peak RSS is measured in a separate process per variant (one frame), so that it is that
variant's own.

``--agree WEIGHTS --data DIR`` instead checks, on trained weights and a COCO folder as
``synth`` writes it, that our outputs are torchvision's: detections above the score
threshold matched one to one, with their box and mask IoU. Without weights,
``--agree random`` compares the feature maps and RPN scores of a random-init model.

Usage::

    .venv/bin/python bench/bench_maskrcnn.py                 # all Mask R-CNN variants
    .venv/bin/python bench/bench_maskrcnn.py --archs resnet50_fpn --sizes 480
    .venv/bin/python bench/bench_maskrcnn.py --archs none --sam vit_b vit_h
    .venv/bin/python bench/bench_maskrcnn.py --agree model.pt --data synth_val/
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import resource
import subprocess
import sys
import time
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# name -> (build_maskrcnn keyword arguments over ours, description)
VARIANTS: dict[str, tuple[dict, str]] = {
    'ours': ({}, 'folded norms + Winograd, 300 proposals, in-box paste'),
    'no_kernels': ({'cpu_kernels': False}, 'ours with oneDNN convolutions and batch norms'),
    'fold_only': ({'cpu_kernels': False, 'fold': True}, 'ours, norms folded, no Winograd'),
    'kernels_1000': ({'rpn_pre_nms_top_n': 1000, 'rpn_post_nms_top_n': 1000},
                     "ours with torchvision's 1000/1000 proposals"),
    'ours_150': ({'rpn_post_nms_top_n': 150}, 'ours with 150 proposals'),
    'ours_500': ({'rpn_post_nms_top_n': 500}, 'ours with 500 proposals'),
    'pre1000_300': ({'rpn_pre_nms_top_n': 1000}, 'ours, 1000 per level before NMS'),
    'channels_last': ({'cpu_kernels': False, 'channels_last': True},
                      'no_kernels in channels-last memory format'),
}


def _frame(width: int = 640, height: int = 480) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    depth = np.full((height, width), 0.8, np.float32)
    depth[100:300, 200:400] = 0.75
    return rgb, depth


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _baseline_model(arch: str, *, input: str, min_size: int,  # noqa: A002
                    score_threshold: float, detections: int, seed: int = 0,
                    state_dict: dict | None = None, num_classes: int = 2) -> Any:
    """Build torchvision's Mask R-CNN with its test-time defaults, nothing of ours applied."""
    import torch

    from grasp_perception.segmentation import maskrcnn as mr
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)  # the same draw as build_maskrcnn(None, seed=seed)
        model = mr.create_model(arch, input=input, num_classes=num_classes,
                                min_size=min_size, score_threshold=score_threshold,
                                detections_per_image=detections,
                                rpn_pre_nms_top_n_test=1000, rpn_post_nms_top_n_test=1000)
    if state_dict is not None:
        mr.load_state_dict_checked(model, state_dict)
    return model.eval()


def _trained_like(model: Any) -> Any:
    """Keep every proposal through the RPN's NMS, as many as a trained model keeps."""
    model.rpn.nms_thresh = 1.0
    return model


def _baseline_fn(model: Any, tensor: Any) -> Callable[[], Any]:
    import torch

    def run() -> Any:
        with torch.inference_mode():
            out = model([tensor])[0]
        out['masks'] = out['masks'][:, 0].numpy() > 0.5
        return out
    return run


def _build_ours(variant: str, **common: Any) -> Any:
    from grasp_perception.segmentation import maskrcnn as mr
    kw = dict(VARIANTS[variant][0])
    fold = kw.pop('fold', False)
    pred = mr.build_maskrcnn(None, 'cpu', **{**common, **kw})
    if fold:
        mr.fold_batchnorm(pred.model)
    return mr.MaskRCNNSegmenter(pred)


def _common(arch: str, min_size: int, detections: int) -> dict:
    return {'arch': arch, 'input': 'rgb', 'min_size': min_size, 'score_threshold': 0.0,
            'detections_per_image': detections, 'min_mask_area_px': 0, 'seed': 0}


def run_maskrcnn(arch: str, min_size: int, detections: int, repeats: int,
                 variants: list[str]) -> dict:
    """Time the baseline and our variants of one arch at one input size (this process)."""
    import torch

    from grasp_perception.camera import CameraIntrinsics
    from grasp_perception.segmentation import maskrcnn as mr

    rgb, depth = _frame()
    k = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
    common = _common(arch, min_size, detections)
    base = _trained_like(_baseline_model(arch, input='rgb', min_size=min_size,
                                         score_threshold=0.0, detections=detections))
    fns = {'torchvision_default': _baseline_fn(
        base, torch.from_numpy(mr.encode_input(rgb, None, 'rgb')))}
    for v in variants:
        seg = _build_ours(v, **common)
        _trained_like(seg.predictor.model)
        fns[v] = lambda seg=seg: seg.segment(rgb, depth, k)
    times: dict[str, list[float]] = {name: [] for name in fns}
    counts = {}
    for name, fn in fns.items():  # warm-up
        out = fn()
        counts[name] = len(out['boxes']) if isinstance(out, dict) else len(out)
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {'arch': arch, 'min_size': min_size, 'detections': counts,
            'median_s': {n: float(np.median(t)) for n, t in times.items()},
            'min_s': {n: float(np.min(t)) for n, t in times.items()},
            'threads': torch.get_num_threads()}


def run_memory(arch: str, min_size: int, detections: int, variant: str) -> dict:
    """Peak RSS of one variant building its model and segmenting one frame."""
    import torch

    from grasp_perception.camera import CameraIntrinsics
    from grasp_perception.segmentation import maskrcnn as mr
    rgb, depth = _frame()
    before = _peak_mib()
    if variant == 'torchvision_default':
        base = _trained_like(_baseline_model(arch, input='rgb', min_size=min_size,
                                             score_threshold=0.0, detections=detections))
        _baseline_fn(base, torch.from_numpy(mr.encode_input(rgb, None, 'rgb')))()
    else:
        k = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
        seg = _build_ours(variant, **_common(arch, min_size, detections))
        _trained_like(seg.predictor.model)
        seg.segment(rgb, depth, k)
    return {'peak_rss_mib': _peak_mib(), 'imports_mib': before}


def run_sam(model_type: str, boxes: int, repeats: int) -> dict:
    """Time SAM image encoding and one batch of box prompts (this process)."""
    import torch

    from grasp_perception.segmentation.sam import build_sam
    rgb, _ = _frame()
    t = time.perf_counter()
    refiner = build_sam(None, 'cpu', model_type=model_type, min_score=0.0)
    build_s = time.perf_counter() - t
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 560, (boxes, 2))
    box = np.hstack([xy, xy + rng.uniform(20, 80, (boxes, 2))]).astype(np.float32)
    enc, dec = [], []
    for _ in range(repeats):
        with torch.inference_mode():
            t = time.perf_counter()
            refiner.predictor.set_image(rgb)
            enc.append(time.perf_counter() - t)
            prompts = refiner.predictor.transform.apply_boxes_torch(torch.from_numpy(box),
                                                                    rgb.shape[:2])
            t = time.perf_counter()
            masks, _, _ = refiner.predictor.predict_torch(None, None, boxes=prompts,
                                                          multimask_output=False)
            dec.append(time.perf_counter() - t)
    params = sum(p.numel() for p in refiner.predictor.model.parameters())
    return {'sam': model_type, 'boxes': int(masks.shape[0]), 'build_s': build_s,
            'encode_s': float(np.median(enc)), 'prompts_s': float(np.median(dec)),
            'repeats': repeats, 'peak_rss_mib': _peak_mib(), 'params_m': params / 1e6,
            'threads': torch.get_num_threads()}


# -- agreement -------------------------------------------------------------------------

def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def match_detections(ref: dict, ours: Any) -> dict:
    """
    Match our detections to the reference's one to one (Hungarian on box IoU >= 0.5).

    ``ref`` has numpy ``boxes`` (N, 4), ``scores`` (N,), ``masks`` (N, H, W) bool;
    ``ours`` is a Segmentation. Returns counts and the matched pairs' IoUs.
    """
    import torch
    from scipy.optimize import linear_sum_assignment
    from torchvision.ops import box_iou
    n, m = len(ref['boxes']), len(ours)
    pairs: list[tuple[int, int]] = []
    if n and m:
        iou = box_iou(torch.as_tensor(ref['boxes']), torch.as_tensor(ours.boxes)).numpy()
        rows, cols = linear_sum_assignment(-iou)
        pairs = [(r, c) for r, c in zip(rows, cols) if iou[r, c] >= 0.5]
        box = [float(iou[r, c]) for r, c in pairs]
    else:
        box = []
    mask = [_mask_iou(ref['masks'][r], ours.masks[c]) for r, c in pairs]
    dscore = [abs(float(ref['scores'][r]) - float(ours.scores[c])) for r, c in pairs]
    unmatched_ref = sorted(set(range(n)) - {r for r, _ in pairs})
    unmatched_ours = sorted(set(range(m)) - {c for _, c in pairs})
    return {'ref': n, 'ours': m, 'matched': len(pairs), 'box_iou': box, 'mask_iou': mask,
            'score_diff': dscore,
            'unmatched_ref_scores': [float(ref['scores'][i]) for i in unmatched_ref],
            'unmatched_ours_scores': [float(ours.scores[i]) for i in unmatched_ours]}


def mask_ap(dataset: Any, detections: dict[int, tuple[np.ndarray, np.ndarray]]) -> float:
    """COCO mask AP@[.5:.95] of ``{image index: (masks, scores)}`` on ``dataset``."""
    from grasp_perception.evaluation import metrics
    records = [r for i, (masks, scores) in detections.items()
               for r in metrics.detection_records(masks, scores, dataset.image_ids[i])]
    truth = dataset.coco.dataset
    return metrics.coco_ap(truth['images'], truth['annotations'], records,
                           min_area_px=0)['AP'] or 0.0


def run_agreement(weights: str, data: str, *, min_size: int | None, score_threshold: float,
                  detections: int, variants: list[str]) -> dict:
    """Our outputs vs torchvision's on trained weights, over the images of ``data``."""
    import torch

    from grasp_perception.segmentation import maskrcnn as mr
    from grasp_perception.training.dataset import CocoInstanceDataset
    state, info = mr.read_weights(weights)
    input_ = info.input or 'rgb'
    size = int(min_size or info.metadata.get('min_size') or 480)
    base = _baseline_model(info.arch, input=input_, min_size=size,
                           score_threshold=score_threshold, detections=detections,
                           state_dict=state, num_classes=info.num_classes)
    ours = {}
    for v in variants:
        kw = dict(VARIANTS[v][0])
        fold = kw.pop('fold', False)
        pred = mr.build_maskrcnn(weights, 'cpu', arch=info.arch, input=input_,
                                 min_size=size, score_threshold=score_threshold,
                                 detections_per_image=detections, min_mask_area_px=0, **kw)
        if fold:
            mr.fold_batchnorm(pred.model)
        ours[v] = pred
    dataset = CocoInstanceDataset(data, input=input_)
    per: dict[str, list[dict]] = {v: [] for v in variants}
    dets: dict[str, dict] = {v: {} for v in ['torchvision_default', *variants]}
    for i in range(len(dataset)):
        rgb, depth, gt = dataset.load(i)
        image = mr.encode_input(rgb, depth, input_)
        with torch.inference_mode():
            out = base([torch.from_numpy(image)])[0]
        masks = out['masks'][:, 0].numpy() > 0.5
        # Ours drops empty masks (min_mask_area_px >= 1); so does any caller of torchvision.
        keep = masks.any(axis=(1, 2))
        ref = {'boxes': out['boxes'].numpy()[keep], 'scores': out['scores'].numpy()[keep],
               'masks': masks[keep]}
        dets['torchvision_default'][i] = (ref['masks'], ref['scores'])
        for v, pred in ours.items():
            seg = pred.predict_image(image)
            dets[v][i] = (seg.masks, seg.scores)
            r = match_detections(ref, seg)
            r['gt'] = int(len(gt))
            per[v].append(r)
    summary = {}
    for v, rows in per.items():
        box = [x for r in rows for x in r['box_iou']]
        mask = [x for r in rows for x in r['mask_iou']]
        diff = [x for r in rows for x in r['score_diff']]
        summary[v] = {
            'images': len(rows), 'gt': sum(r['gt'] for r in rows),
            'ref': sum(r['ref'] for r in rows), 'ours': sum(r['ours'] for r in rows),
            'matched': sum(r['matched'] for r in rows),
            'box_iou_min': min(box, default=float('nan')),
            'box_iou_median': float(np.median(box)) if box else float('nan'),
            'box_iou_ge_095': int(sum(x >= 0.95 for x in box)),
            'mask_iou_min': min(mask, default=float('nan')),
            'mask_iou_median': float(np.median(mask)) if mask else float('nan'),
            'mask_iou_ge_095': int(sum(x >= 0.95 for x in mask)),
            'score_diff_max': max(diff, default=float('nan')),
            'unmatched_ref_scores': [s for r in rows for s in r['unmatched_ref_scores']],
            'unmatched_ours_scores': [s for r in rows for s in r['unmatched_ours_scores']]}
    ap = {v: mask_ap(dataset, d) for v, d in dets.items()}
    for v in variants:
        summary[v]['mask_ap'] = ap[v]
    return {'weights': weights, 'arch': info.arch, 'input': input_, 'min_size': size,
            'score_threshold': score_threshold, 'detections': detections,
            'summary': summary, 'torchvision_mask_ap': ap['torchvision_default']}


def run_random_agreement(arch: str, min_size: int) -> dict:
    """Relative error of our feature maps and RPN objectness vs torchvision's, random init."""
    import torch

    from grasp_perception.segmentation import maskrcnn as mr
    base = _baseline_model(arch, input='rgb', min_size=min_size, score_threshold=0.0,
                           detections=20)
    ours = mr.build_maskrcnn(None, 'cpu', **_common(arch, min_size, 20)).model
    x = torch.from_numpy(mr.encode_input(_frame()[0], None, 'rgb'))
    out = {}
    with torch.inference_mode():
        images, _ = base.transform([x])
        fa, fb = base.backbone(images.tensors), ours.backbone(images.tensors)
        for key in fa:
            out[f'fpn_{key}'] = float((fa[key] - fb[key]).abs().max() / fa[key].abs().max())
        oa, _ = base.rpn.head(list(fa.values()))
        ob, _ = ours.rpn.head(list(fb.values()))
        out['rpn_objectness'] = max(float((a - b).abs().max() / a.abs().max())
                                    for a, b in zip(oa, ob))
    return {'arch': arch, 'min_size': min_size, 'max_relative_error': out}


# -- driver ----------------------------------------------------------------------------

def _child(args: argparse.Namespace) -> int:
    import torch
    torch.set_num_threads(args.threads)
    if args.child == 'maskrcnn':
        out = run_maskrcnn(args.arch, args.min_size, args.detections, args.repeats,
                           args.variants)
    elif args.child == 'memory':
        out = run_memory(args.arch, args.min_size, args.detections, args.variant)
    else:
        out = run_sam(args.sam_type, args.detections, args.sam_repeats)
    print('RESULT ' + json.dumps(out))
    return 0


def _spawn(extra: list[str], args: argparse.Namespace) -> dict | None:
    cmd = [sys.executable, __file__, '--threads', str(args.threads), '--detections',
           str(args.detections), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith('RESULT '):
            return json.loads(line[7:])
    print(f'  failed: {" ".join(extra)}\n{proc.stderr[-2000:]}', file=sys.stderr)
    return None


def _print_agreement(r: dict) -> None:
    print(f'agreement with torchvision defaults: {r["weights"]} ({r["arch"]}, input '
          f'{r["input"]}, min_size {r["min_size"]}), score >= {r["score_threshold"]}, '
          f'<= {r["detections"]} detections')
    print(f'{"variant":14s} {"imgs":>4s} {"gt":>4s} {"tv":>4s} {"ours":>4s} {"match":>5s} '
          f'{"boxIoU min/med":>15s} {"box>=.95":>8s} {"maskIoU min/med":>15s} '
          f'{"mask>=.95":>9s} {"|dscore|":>8s} {"AP":>5s}  unmatched scores (tv | ours)')
    for v, s in r['summary'].items():
        um = (' '.join(f'{x:.2f}' for x in s['unmatched_ref_scores']) + ' | '
              + ' '.join(f'{x:.2f}' for x in s['unmatched_ours_scores']))
        print(f'{v:14s} {s["images"]:4d} {s["gt"]:4d} {s["ref"]:4d} {s["ours"]:4d} '
              f'{s["matched"]:5d} {s["box_iou_min"]:7.4f}/{s["box_iou_median"]:.4f} '
              f'{s["box_iou_ge_095"]:8d} {s["mask_iou_min"]:7.4f}/{s["mask_iou_median"]:.4f} '
              f'{s["mask_iou_ge_095"]:9d} {s["score_diff_max"]:8.2e} {s["mask_ap"]:5.3f}  {um}')
    print(f'torchvision_default mask AP {r["torchvision_mask_ap"]:.3f} (COCO AP@[.5:.95] of '
          'the detections compared)')


def main() -> int:
    """Run the benchmark and print a table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--archs', nargs='+',
                   default=['resnet50_fpn', 'resnet50_fpn_v2', 'mobilenet_v3_fpn'],
                   help="architectures, or 'none'")
    p.add_argument('--sizes', nargs='+', type=int, default=[480, 800])
    p.add_argument('--variants', nargs='+', default=['ours', 'no_kernels', 'kernels_1000'],
                   choices=list(VARIANTS))
    p.add_argument('--no-memory', action='store_true',
                   help='skip the per-variant peak-RSS processes')
    p.add_argument('--sam', nargs='*', default=[], help='SAM variants to time (vit_b vit_h)')
    p.add_argument('--sam-repeats', type=int, default=1)
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--detections', type=int, default=20)
    p.add_argument('--threads', type=int, default=os.cpu_count() or 1)
    p.add_argument('--agree', metavar='WEIGHTS',
                   help="check agreement on these weights ('random': random init)")
    p.add_argument('--data', help='COCO folder of the agreement images')
    p.add_argument('--score-threshold', type=float, default=0.5,
                   help='agreement: detections at or above this score are compared')
    p.add_argument('--child', choices=['maskrcnn', 'memory', 'sam'], help=argparse.SUPPRESS)
    p.add_argument('--arch', help=argparse.SUPPRESS)
    p.add_argument('--min-size', type=int, help=argparse.SUPPRESS)
    p.add_argument('--variant', help=argparse.SUPPRESS)
    p.add_argument('--sam-type', help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return _child(args)
    import torch
    torch.set_num_threads(args.threads)
    print(f'CPU cores {os.cpu_count()}, torch threads {args.threads}, load average '
          f'{os.getloadavg()[0]:.1f} at start; 640x480 frames, {args.detections} detections')
    archs = [] if args.archs == ['none'] else args.archs
    if args.agree == 'random':
        for arch in archs:
            for size in args.sizes:
                r = run_random_agreement(arch, size)
                print(f'{arch} {size}: max relative error vs torchvision '
                      + ', '.join(f'{k} {v:.1e}' for k, v in r['max_relative_error'].items()))
        archs = []
    elif args.agree:
        if not args.data:
            p.error('--agree WEIGHTS needs --data DIR')
        sizes = args.sizes if '--sizes' in sys.argv else [None]
        for size in sizes:
            _print_agreement(run_agreement(
                args.agree, args.data, min_size=size, score_threshold=args.score_threshold,
                detections=args.detections, variants=args.variants))
        archs = []
    if archs:
        print('torchvision_default: torchvision forward, 1000/1000 proposals, full-image '
              'paste')
        for v in args.variants:
            print(f'{v}: {VARIANTS[v][1]}')
        print(f'{"arch":18s} {"size":>4s} {"variant":20s} {"median s":>9s} {"min s":>7s} '
              f'{"x faster":>8s} {"dets":>4s} {"peak MiB":>8s}')
    for arch in archs:
        for size in args.sizes:
            r = _spawn(['--child', 'maskrcnn', '--arch', arch, '--min-size', str(size),
                        '--repeats', str(args.repeats), '--variants', *args.variants], args)
            if r is None:
                continue
            base = r['median_s']['torchvision_default']
            for name, med in r['median_s'].items():
                mem = None
                if not args.no_memory and name in ('torchvision_default', 'ours'):
                    mem = _spawn(['--child', 'memory', '--arch', arch, '--min-size',
                                  str(size), '--variant', name], args)
                print(f'{arch:18s} {size:4d} {name:20s} {med:9.3f} {r["min_s"][name]:7.3f} '
                      f'{base / med:8.2f} {r["detections"][name]:4d} '
                      + (f'{mem["peak_rss_mib"]:8.0f}' if mem else f'{"":8s}'))
    for model_type in args.sam:
        r = _spawn(['--child', 'sam', '--sam-type', model_type, '--sam-repeats',
                    str(args.sam_repeats)], args)
        if r is not None:
            print(f'SAM {model_type} ({r["params_m"]:.0f} M parameters): build '
                  f'{r["build_s"]:.1f} s, image encoding {r["encode_s"]:.2f} s, {r["boxes"]} '
                  f'box prompts {r["prompts_s"]:.2f} s, peak RSS {r["peak_rss_mib"]:.0f} MiB '
                  f'(median of {r["repeats"]})')
    print(f'load average {os.getloadavg()[0]:.1f} at the end')
    return 0


if __name__ == '__main__':
    sys.exit(main())
