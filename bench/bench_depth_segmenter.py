"""
Benchmark of the weight-free depth segmenter: milliseconds per 640x480 frame.

Prints the median and 90th percentile over generated bin scenes (easy and medium), on
one OpenCV thread (the pipeline's budget is 10 Hz on 2 cores), with the calibrated cell
as the pipeline passes it, for the default config and, as baselines run in the same
process on the same frames (interleaved, so that load on a shared machine hits all
alike): the same segmenter at full resolution (``downsample=1``) and, with
``--baseline-ref``, the segmenter as it is in that git revision (its modules read with
``git show``; the rest of the package is the working tree's).

    .venv/bin/python bench/bench_depth_segmenter.py --scenes 20 --seed 0
    .venv/bin/python bench/bench_depth_segmenter.py --scenes 10 --baseline-ref HEAD
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
from pathlib import Path
import re
import subprocess
import sys
import tempfile
import time

import cv2
from grasp_perception.config import BinConfig, DepthSegmenterConfig
from grasp_perception.segmentation.depth import DepthSegmenter
from grasp_perception.sim.scene import generate_scene
from grasp_perception.types import CellGeometry
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODULES = ('depth', '_depth_geometry', '_depth_regions', '_depth_tuning')


def segmenter_at(ref: str, workdir: Path):
    """Return the ``DepthSegmenter`` class of git revision ``ref``, loaded beside this one."""
    package = f'depthseg_{re.sub(r"[^0-9A-Za-z]", "_", ref)}'
    target = workdir / package
    target.mkdir(parents=True, exist_ok=True)
    (target / '__init__.py').write_text('')
    for name in MODULES:
        path = f'grasp_perception/segmentation/{name}.py'
        shown = subprocess.run(['git', 'show', f'{ref}:{path}'], cwd=ROOT,
                               capture_output=True, text=True)
        if shown.returncode and name == '_depth_tuning':
            continue  # older revisions keep their constants in the other modules
        shown.check_returncode()
        text = shown.stdout
        # Package-relative imports: siblings from the copy, the rest from the package.
        text = re.sub(r'from \.\.(\w+) import', r'from grasp_perception.\1 import', text)
        text = re.sub(r'from \.(_depth_\w+) import', rf'from {package}.\1 import', text)
        (target / f'{name}.py').write_text(text)
    sys.path.insert(0, str(workdir))
    return importlib.import_module(f'{package}.depth').DepthSegmenter


def time_all(segmenters: dict, frames: list, repeats: int) -> dict[str, np.ndarray]:
    """Milliseconds of each ``segment`` call per segmenter, interleaved frame by frame."""
    out = {name: [] for name in segmenters}
    for rgb, depth, intrinsics, cell in frames:
        for seg in segmenters.values():
            seg.segment(rgb, depth, intrinsics, cell=cell)  # warm caches
        for rep in range(repeats):
            # Alternate the order so that neither always runs first.
            names = list(segmenters) if rep % 2 == 0 else list(segmenters)[::-1]
            for name in names:
                t = time.perf_counter()
                segmenters[name].segment(rgb, depth, intrinsics, cell=cell)
                out[name].append((time.perf_counter() - t) * 1e3)
    return {name: np.asarray(ms) for name, ms in out.items()}


def main() -> None:
    """Run the benchmark and print a table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--scenes', type=int, default=10, help='scenes per set')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--threads', type=int, default=1, help='OpenCV threads')
    parser.add_argument('--baseline-ref', default=None, metavar='REF',
                        help='also time the segmenter of this git revision (e.g. HEAD)')
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)
    base_cfg = DepthSegmenterConfig()
    segmenters = {'default': DepthSegmenter(base_cfg),
                  'full-res baseline': DepthSegmenter(
                      dataclasses.replace(base_cfg, downsample=1))}
    tmp = tempfile.TemporaryDirectory()
    if args.baseline_ref:
        segmenters[f'{args.baseline_ref} default'] = segmenter_at(
            args.baseline_ref, Path(tmp.name))(base_cfg)
    reference = f'{args.baseline_ref} default' if args.baseline_ref else 'full-res baseline'
    print(f'depth segmenter, {args.scenes} scenes per set, seed {args.seed}, '
          f'{args.threads} OpenCV thread(s), 640x480; ratio against {reference!r}')
    print(f'{"set":8s} {"config":22s} {"median ms":>10s} {"p90 ms":>8s} {"ratio":>6s}')
    for difficulty in ('easy', 'medium'):
        frames = []
        for i in range(args.scenes):
            s = generate_scene(rng=args.seed + i, difficulty=difficulty)
            # The calibrated cell, as the pipeline passes it every frame.
            cell = CellGeometry(s.camera_to_base, BinConfig(
                center_xyz=tuple(s.bin.center_xyz), yaw_deg=float(s.bin.yaw_deg),
                inner_size=tuple(s.bin.inner_size)))
            frames.append((s.rgb, s.depth, s.intrinsics, cell))
        results = time_all(segmenters, frames, args.repeats)
        base = np.median(results[reference])
        for name, ms in results.items():
            print(f'{difficulty:8s} {name:22s} {np.median(ms):10.1f} '
                  f'{np.percentile(ms, 90):8.1f} {np.median(ms) / base:6.2f}')
    tmp.cleanup()


if __name__ == '__main__':
    main()
