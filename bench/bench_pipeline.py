"""
Speed of the grasp pipeline on generated 640x480 bin scenes (prints numbers, no asserts).

1. The geometry stage (grasp point, plane fit, pose, filters) per object and per
   20-object frame, with ground-truth masks, next to a naive baseline whose plane
   fit step (``GraspSteps.plane_fit``) is scikit-learn's TheilSenRegressor with
   default settings (z regressed on x, y in the camera frame, the same points),
   measured in this process.
2. The whole default pipeline (depth segmenter + grasps) per frame: median, p90
   and the implied rate.
3. The per-stage breakdown, and inside the geometry stage the time of each step.

Usage: .venv/bin/python bench/bench_pipeline.py [--scenes 20] [--seed 0]
"""
from __future__ import annotations

import argparse
from collections import defaultdict
from dataclasses import replace
import os
import time

from grasp_perception import pipeline as pipeline_module
from grasp_perception.config import PipelineConfig
from grasp_perception.evaluation.metrics import GroundTruth
from grasp_perception.evaluation.run import gt_segmentation, scene_rng
from grasp_perception.grasping import filters as filters_module, pose as pose_module
from grasp_perception.grasping import steps as steps_module
from grasp_perception.grasping.steps import GraspSteps
from grasp_perception.grasping.surface_normal import PlaneFit
from grasp_perception.pipeline import GraspPipeline
from grasp_perception.segmentation.base import build_segmenter
from grasp_perception.sim.scene import generate_scene
import numpy as np


def sklearn_plane(points: np.ndarray, **_) -> PlaneFit:
    """Naive baseline: default TheilSenRegressor of z on (x, y), camera frame."""
    from sklearn.linear_model import TheilSenRegressor
    reg = TheilSenRegressor().fit(points[:, :2], points[:, 2])
    a, b = reg.coef_
    normal = np.array([a, b, -1.0])
    normal /= np.linalg.norm(normal)
    centre = points.mean(axis=0)
    point = np.array([centre[0], centre[1], reg.predict(centre[None, :2])[0]])
    if normal @ (-point) < 0:
        normal = -normal
    mad = float(np.median(np.abs((points - point) @ normal)))
    return PlaneFit(normal, point, mad)


def frame_with(n_objects: int, seed: int):
    """Generate a medium-set scene with ``n_objects`` objects; return it and its config."""
    scene = generate_scene(rng=np.random.default_rng(seed), difficulty='medium',
                           n_objects=n_objects)
    return scene, PipelineConfig().replace(scene.config_overrides())


def geometry_ms(scene, config, seg, *, repeat: int,
                steps: GraspSteps | None = None) -> tuple[float, float]:
    """
    Median 'grasps' stage time (ms) of ``repeat`` runs on given masks, and the CPU time.

    The CPU time (this process's, per ``process()`` call, so it includes the
    few checks around the stage) is what other workers on a shared machine
    disturb least.
    """
    pipe = GraspPipeline(config, steps=steps)
    times, cpu = [], []
    for _ in range(repeat):
        c = time.process_time()
        r = pipe.process(scene.rgb, scene.depth, scene.intrinsics,
                         camera_to_base=scene.camera_to_base, segmentation=seg)
        cpu.append((time.process_time() - c) * 1e3)
        times.append(r.timing_ms['grasps'])
    return float(np.median(times)), float(np.median(cpu))


class StepTimer:
    """Wrap the functions the grasp steps call, where they call them, to time them."""

    # The modules whose functions call these (restored on exit).
    MODULES = (pipeline_module, steps_module, pose_module, filters_module)
    STEPS = ('mask_centroid', 'fill_small_holes', 'find_hole_pair', 'skeleton_grasp_point',
             'clearest_pixel', 'fallback_grasp_pixels', 'mask_major_axis',
             'voxel_downsample', 'k_nearest', 'theil_sen_plane', 'lstsq_plane',
             'image_axis_on_plane', 'grasp_pose', 'edge_clearance', 'is_occluded',
             'check_workspace', 'check_tilt', 'check_bin', 'check_seal')

    def __init__(self) -> None:
        self.ms: dict[str, list[float]] = defaultdict(list)
        self._saved: list[tuple[object, str, object]] = []

    def __enter__(self) -> 'StepTimer':
        for module in self.MODULES:
            for name in self.STEPS:
                fn = getattr(module, name, None)
                if fn is None:
                    continue
                self._saved.append((module, name, fn))

                def timed(*a, _fn=fn, _name=name, **kw):
                    t = time.perf_counter()
                    try:
                        return _fn(*a, **kw)
                    finally:
                        self.ms[_name].append((time.perf_counter() - t) * 1e3)
                setattr(module, name, timed)
        return self

    def __exit__(self, *exc) -> None:
        for module, name, fn in self._saved:
            setattr(module, name, fn)


def main() -> None:
    """Run the three measurements and print them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--scenes', type=int, default=20, help='frames per set for part 2')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--repeat', type=int, default=5, help='repeats of the geometry runs')
    args = parser.parse_args()
    print(f'cpus available: {len(os.sched_getaffinity(0))}')

    # 1. Geometry stage, ours vs the default-sklearn plane fit.
    scene, config = frame_with(20, args.seed)
    truth = GroundTruth.from_scene(scene)
    seg = gt_segmentation(truth)
    n = len(seg)
    ours, ours_cpu = geometry_ms(scene, config, seg, repeat=args.repeat)
    steps = GraspSteps.from_config(config)
    naive, _ = geometry_ms(scene, config, seg, repeat=1,
                           steps=replace(steps, plane_fit=sklearn_plane))
    print('\n1. geometry stage (ground-truth masks, 20-object medium scene, '
          f'{n} visible objects)')
    print(f'   ours:                 {ours:8.2f} ms/frame  {ours / n:7.2f} ms/object  '
          f'(CPU {ours_cpu:.2f} ms per process() call)')
    print(f'   sklearn TheilSen:     {naive:8.2f} ms/frame  {naive / n:7.2f} ms/object')
    print(f'   ratio sklearn / ours: {naive / ours:8.1f}x')
    # The plane fit alone on K nearest points of a tilted noisy patch.
    k = config.grasp.knn_k
    rng = np.random.default_rng(args.seed)
    xy = rng.uniform(-0.02, 0.02, (k, 2))
    pts = np.column_stack([xy, 0.7 + 0.5 * xy[:, 0] + rng.normal(0, 0.001, k)])
    t = time.perf_counter()
    for _ in range(50):
        steps.plane_fit(pts, config=config.grasp, rng=0)
    ours_fit = (time.perf_counter() - t) / 50 * 1e3
    t = time.perf_counter()
    for _ in range(3):
        sklearn_plane(pts)
    naive_fit = (time.perf_counter() - t) / 3 * 1e3
    print(f'   plane fit alone, K={k}: ours {ours_fit:.3f} ms, sklearn {naive_fit:.1f} ms, '
          f'ratio {naive_fit / ours_fit:.0f}x')

    # 2. + 3. The whole default pipeline per frame, and its stages.
    segmenter = build_segmenter(PipelineConfig().segmentation)
    totals, stages = [], defaultdict(list)
    wall = []
    with StepTimer() as steps:
        for set_name in ('easy', 'medium'):
            for i in range(args.scenes):
                scene = generate_scene(rng=scene_rng(args.seed, set_name, i),
                                       difficulty=set_name)
                cfg = PipelineConfig().replace(scene.config_overrides())
                pipe = GraspPipeline(cfg, segmenter=segmenter)
                t = time.perf_counter()
                r = pipe.process(scene.rgb, scene.depth, scene.intrinsics,
                                 camera_to_base=scene.camera_to_base)
                wall.append((time.perf_counter() - t) * 1e3)
                totals.append(r.timing_ms['total'])
                for key, v in r.timing_ms.items():
                    stages[key].append(v)
    med, p90 = float(np.median(wall)), float(np.percentile(wall, 90))
    shape = scene.depth.shape
    print(f'\n2. whole default pipeline, {len(wall)} frames {shape[1]}x{shape[0]} '
          f'(easy + medium)')
    print(f'   per frame: median {med:.1f} ms, p90 {p90:.1f} ms -> {1000 / med:.1f} Hz median, '
          f'{1000 / p90:.1f} Hz p90 (target 10 Hz)')
    print('\n3. per stage (median ms per frame)')
    for key, v in stages.items():
        print(f'   {key:<14}{np.median(v):8.2f}  (p90 {np.percentile(v, 90):.2f})')
    frames = len(wall)
    print('   inside the geometry stage (ms per frame, all calls):')
    for name, v in sorted(steps.ms.items(), key=lambda kv: -sum(kv[1])):
        print(f'     {name:<22}{sum(v) / frames:8.2f}  ({len(v) / frames:.1f} calls/frame, '
              f'{np.mean(v):.3f} ms/call)')


if __name__ == '__main__':
    main()
