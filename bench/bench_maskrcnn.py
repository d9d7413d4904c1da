"""
Per-frame CPU time of the Mask R-CNN variants and of SAM box-prompt refinement.

Random-init weights (timing only). Random RPN scores differ from trained ones, so every
run is forced to exactly ``--detections`` detections (score threshold 0, the top N
kept), the same for the baseline and ours. The baseline is torchvision's own forward
with its defaults (1000/1000 test-time RPN proposals, full-image float mask pasting),
followed by the thresholding any caller needs; "ours" is the project's segmenter path
(``MaskRCNNSegmenter.segment``: input encoding, staged forward, fewer proposals, in-box
OpenCV pasting, minimum-area filter). Both run interleaved in the same process, so the
ratio holds even on a busy machine; absolute numbers move with the load, which is
printed. Each configuration runs in its own subprocess so that its peak RSS is its own.

Usage::

    .venv/bin/python bench/bench_maskrcnn.py                 # all Mask R-CNN variants
    .venv/bin/python bench/bench_maskrcnn.py --sam vit_b vit_h --archs none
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _frame(width: int = 640, height: int = 480) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    depth = np.full((height, width), 0.8, np.float32)
    depth[100:300, 200:400] = 0.75
    return rgb, depth


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_maskrcnn(arch: str, min_size: int, detections: int, repeats: int,
                 variants: list[str]) -> dict:
    """Time baseline and our variants of one arch at one input size (this process)."""
    import torch

    from grasp_perception.camera import CameraIntrinsics
    from grasp_perception.segmentation import maskrcnn as mr

    rgb, depth = _frame()
    k = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
    common = {'arch': arch, 'input': 'rgb', 'min_size': min_size, 'score_threshold': 0.0,
              'detections_per_image': detections, 'min_mask_area_px': 0, 'seed': 0}
    # Baseline: torchvision's forward with its defaults, same weights (same seed).
    base = mr.build_maskrcnn(None, 'cpu', rpn_pre_nms_top_n=1000, rpn_post_nms_top_n=1000,
                             **common).model
    base.roi_heads.detections_per_img = detections
    tensor = torch.from_numpy(mr.encode_input(rgb, None, 'rgb'))

    def baseline() -> int:
        with torch.inference_mode():
            out = base([tensor])[0]
        masks = out['masks'][:, 0].numpy() > 0.5
        return len(masks)

    segmenters = {}
    for v in variants:
        post = {'ours': 300, 'ours_cl': 300, 'ours_150': 150, 'paste_only': 1000}[v]
        pred = mr.build_maskrcnn(None, 'cpu', rpn_post_nms_top_n=post,
                                 rpn_pre_nms_top_n=1000 if v == 'paste_only' else None,
                                 channels_last=v == 'ours_cl', **common)
        segmenters[v] = mr.MaskRCNNSegmenter(pred)
    fns = {'torchvision_default': baseline}
    for v, seg in segmenters.items():
        fns[v] = lambda seg=seg: len(seg.segment(rgb, depth, k))
    times: dict[str, list[float]] = {name: [] for name in fns}
    counts = {}
    for name, fn in fns.items():  # warm-up
        counts[name] = fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    # Agreement of our masks with torchvision's pasting (same boxes: paste_only variant
    # keeps torchvision's proposals, so detections are identical).
    agree = None
    if 'paste_only' in segmenters:
        with torch.inference_mode():
            ref = base([tensor])[0]
        ours = segmenters['paste_only'].predictor.predict(rgb)
        ref_masks = ref['masks'][:, 0].numpy() > 0.5
        if ref_masks.shape == ours.masks.shape:
            agree = float((ref_masks == ours.masks).mean())
    return {'arch': arch, 'min_size': min_size, 'detections': counts,
            'median_s': {n: float(np.median(t)) for n, t in times.items()},
            'min_s': {n: float(np.min(t)) for n, t in times.items()},
            'mask_pixel_agreement': agree, 'peak_rss_mib': _peak_mib(),
            'threads': torch.get_num_threads()}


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
    return {'sam': model_type, 'boxes': int(masks.shape[0]), 'build_s': build_s,
            'encode_s': float(np.median(enc)), 'prompts_s': float(np.median(dec)),
            'repeats': repeats, 'peak_rss_mib': _peak_mib(),
            'threads': torch.get_num_threads()}


def _child(args: argparse.Namespace) -> int:
    import torch
    torch.set_num_threads(args.threads)
    if args.child == 'maskrcnn':
        out = run_maskrcnn(args.arch, args.min_size, args.detections, args.repeats,
                           args.variants)
    else:
        out = run_sam(args.sam_type, args.detections, args.repeats)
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


def main() -> int:
    """Run the benchmark and print a table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--archs', nargs='+',
                   default=['resnet50_fpn', 'resnet50_fpn_v2', 'mobilenet_v3_fpn'],
                   help="architectures, or 'none'")
    p.add_argument('--sizes', nargs='+', type=int, default=[480, 800])
    p.add_argument('--variants', nargs='+', default=['ours', 'ours_cl', 'paste_only'],
                   choices=['ours', 'ours_cl', 'ours_150', 'paste_only'])
    p.add_argument('--sam', nargs='*', default=['vit_b'], help='SAM variants to time')
    p.add_argument('--sam-repeats', type=int, default=1)
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--detections', type=int, default=20)
    p.add_argument('--threads', type=int, default=os.cpu_count() or 1)
    p.add_argument('--child', choices=['maskrcnn', 'sam'], help=argparse.SUPPRESS)
    p.add_argument('--arch', help=argparse.SUPPRESS)
    p.add_argument('--min-size', type=int, help=argparse.SUPPRESS)
    p.add_argument('--sam-type', help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return _child(args)
    print(f'CPU cores {os.cpu_count()}, torch threads {args.threads}, load average '
          f'{os.getloadavg()[0]:.1f} at start; 640x480 frames, {args.detections} detections')
    archs = [] if args.archs == ['none'] else args.archs
    if archs:
        print(f'{"arch":18s} {"size":>4s} {"variant":20s} {"median s":>9s} {"min s":>7s} '
              f'{"x faster":>8s} {"dets":>4s}')
    for arch in archs:
        for size in args.sizes:
            r = _spawn(['--child', 'maskrcnn', '--arch', arch, '--min-size', str(size),
                        '--repeats', str(args.repeats), '--variants', *args.variants], args)
            if r is None:
                continue
            base = r['median_s']['torchvision_default']
            for name, med in r['median_s'].items():
                print(f'{arch:18s} {size:4d} {name:20s} {med:9.3f} {r["min_s"][name]:7.3f} '
                      f'{base / med:8.2f} {r["detections"][name]:4d}')
            agree = r['mask_pixel_agreement']
            print(f'{"":23s} peak RSS {r["peak_rss_mib"]:.0f} MiB'
                  + (f', mask pixel agreement with torchvision pasting {agree:.5f}'
                     if agree is not None else ''))
    for model_type in args.sam:
        r = _spawn(['--child', 'sam', '--sam-type', model_type, '--repeats',
                    str(args.sam_repeats)], args)
        if r is not None:
            print(f'SAM {model_type}: build {r["build_s"]:.1f} s, image encoding '
                  f'{r["encode_s"]:.2f} s, {r["boxes"]} box prompts {r["prompts_s"]:.2f} s, '
                  f'peak RSS {r["peak_rss_mib"]:.0f} MiB ({r["repeats"]} run)')
    print(f'load average {os.getloadavg()[0]:.1f} at the end')
    return 0


if __name__ == '__main__':
    sys.exit(main())
