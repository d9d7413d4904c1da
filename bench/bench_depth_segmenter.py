"""
Benchmark of the weight-free depth segmenter: milliseconds per 640x480 frame.

Prints the median and 90th percentile over generated bin scenes (easy and medium), on
one OpenCV thread (the pipeline's budget is 10 Hz on 2 cores), with the calibrated cell
as the pipeline passes it, for the default config
and, as the baseline run in the same process, the same segmenter at full resolution
(``downsample=1``).

    .venv/bin/python bench/bench_depth_segmenter.py --scenes 20 --seed 0
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import cv2
from grasp_perception.config import BinConfig, DepthSegmenterConfig
from grasp_perception.segmentation.depth import DepthSegmenter
from grasp_perception.sim.scene import generate_scene
from grasp_perception.types import CellGeometry
import numpy as np


def time_segmenter(segmenter: DepthSegmenter, frames: list, repeats: int) -> np.ndarray:
    """Milliseconds of each ``segment`` call over ``frames`` (each run ``repeats`` times)."""
    out = []
    for rgb, depth, intrinsics, cell in frames:
        segmenter.segment(rgb, depth, intrinsics, cell=cell)  # warm caches
        for _ in range(repeats):
            t = time.perf_counter()
            segmenter.segment(rgb, depth, intrinsics, cell=cell)
            out.append((time.perf_counter() - t) * 1e3)
    return np.asarray(out)


def main() -> None:
    """Run the benchmark and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scenes', type=int, default=10, help='scenes per set')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--threads', type=int, default=1, help='OpenCV threads')
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)
    base_cfg = DepthSegmenterConfig()
    configs = {'default': base_cfg,
               'full-res baseline': dataclasses.replace(base_cfg, downsample=1)}
    print(f'depth segmenter, {args.scenes} scenes per set, seed {args.seed}, '
          f'{args.threads} OpenCV thread(s), 640x480')
    print(f'{"set":8s} {"config":18s} {"median ms":>10s} {"p90 ms":>8s} {"ratio":>6s}')
    for difficulty in ('easy', 'medium'):
        frames = []
        for i in range(args.scenes):
            s = generate_scene(rng=args.seed + i, difficulty=difficulty)
            # The calibrated cell, as the pipeline passes it every frame.
            cell = CellGeometry(s.camera_to_base, BinConfig(
                center_xyz=tuple(s.bin.center_xyz), yaw_deg=float(s.bin.yaw_deg),
                inner_size=tuple(s.bin.inner_size)))
            frames.append((s.rgb, s.depth, s.intrinsics, cell))
        results = {name: time_segmenter(DepthSegmenter(cfg), frames, args.repeats)
                   for name, cfg in configs.items()}
        base = np.median(results['full-res baseline'])
        for name, ms in results.items():
            print(f'{difficulty:8s} {name:18s} {np.median(ms):10.1f} '
                  f'{np.percentile(ms, 90):8.1f} {np.median(ms) / base:6.2f}')


if __name__ == '__main__':
    main()
