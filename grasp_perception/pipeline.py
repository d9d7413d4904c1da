"""
One RGB-D frame in, ranked suction grasps out, with per-stage timings.

Per object (second paper, II-A): mask centroid projected onto the skeleton of
(mask AND valid depth), or the point halfway between two holes (first paper);
back-projection of the object's depth, voxel downsampling, the K nearest points
to the grasp point, a Theil-Sen plane giving the approach normal; then the pose,
the filters (when the seal or tilt check fails, up to ``grasp.max_attempts`` - 1
further interior points of the object are tried; when the cup does not fit at the
grasp pixel, the mask's widest spot), and ranking by height in the
base frame, objects something seems to lie on last.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import cv2
import numpy as np

from .camera import backproject_depth, CameraIntrinsics, check_depth, RigidTransform
from .config import PipelineConfig
from .grasping.filters import (can_occlude, check_bin, check_seal, check_tilt, check_workspace,
                               is_occluded)
from .grasping.grasp_point import (clearest_pixel, edge_clearance, fallback_grasp_pixels,
                                   fill_small_holes, mask_centroid, skeleton_grasp_point)
from .grasping.order_statistics import median
from .grasping.orientation import find_hole_pair, mask_major_axis
from .grasping.pose import grasp_pose, image_axis_on_plane
from .grasping.surface_normal import fit_plane, k_nearest, voxel_downsample
from .segmentation.base import build_segmenter, Segmenter
from .types import CellGeometry, GraspCandidate, PipelineResult, RejectReason, Segmentation


def camera_to_base_from_config(config: PipelineConfig) -> RigidTransform:
    """Return the config's static camera optical frame -> base transform."""
    return RigidTransform.from_xyz_quat(config.frames.camera_to_base_xyz,
                                        config.frames.camera_to_base_quat)


def check_rgb(rgb: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Validate an (H, W, 3) uint8 RGB image of the given (H, W)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f'rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}')
    if rgb.shape[:2] != tuple(shape):
        raise ValueError(f'rgb has shape {rgb.shape[:2]}, depth {tuple(shape)}')
    return rgb


# Rejections that the object's other interior points may avoid (a grasp too near
# the mask edge has its own retry, at the mask's widest spot).
_RETRY_REASONS = (RejectReason.SEAL, RejectReason.TILT)


@dataclass(frozen=True)
class _ObjectCrop:
    """One object's mask bounding box and what every grasp attempt on it reads."""

    mask: np.ndarray          # (H, W) bool, full frame
    box: tuple                # (x0, y0, x1, y1) pixels of the crop in the frame
    m: np.ndarray             # mask, cropped
    d: np.ndarray             # depth (m, NaN invalid), cropped
    valid: np.ndarray         # m & finite depth
    k: CameraIntrinsics       # intrinsics of the crop
    z_med: float              # median range of the object (m)


class GraspPipeline:
    """
    Segment objects and compute one suction grasp per object.

    Parameters
    ----------
    config
        PipelineConfig
    segmenter : Segmenter, optional
        Overrides the segmenter the config names (built once, here).

    """

    def __init__(self, config: PipelineConfig | None = None, *,
                 segmenter: Segmenter | None = None) -> None:
        self.config = config or PipelineConfig()
        self._segmenter = segmenter
        self.camera_to_base = camera_to_base_from_config(self.config)

    @property
    def segmenter(self) -> Segmenter:
        """Return the segmenter, built on first use so geometry-only callers need no weights."""
        if self._segmenter is None:
            self._segmenter = build_segmenter(self.config.segmentation)
        return self._segmenter

    def process(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics, *,
                camera_to_base: RigidTransform | None = None,
                segmentation: Segmentation | None = None) -> PipelineResult:
        """
        Compute ranked grasps for one frame.

        Parameters
        ----------
        rgb
            (H, W, 3) uint8, RGB
        depth
            (H, W) float32, metres, NaN = invalid, aligned to ``rgb``
        intrinsics
            CameraIntrinsics of both images
        camera_to_base : RigidTransform, optional
            Camera optical frame -> base; defaults to the config's static extrinsic.
        segmentation : Segmentation, optional
            Masks to use instead of running the segmenter (e.g. ground truth).

        Returns
        -------
        PipelineResult with accepted candidates ranked best (highest) first.

        """
        timing: dict[str, float] = {}
        t0 = time.perf_counter()
        depth = check_depth(depth, intrinsics)
        rgb = check_rgb(rgb, depth.shape)
        cam_to_base = camera_to_base or self.camera_to_base
        t = time.perf_counter()
        if segmentation is None:
            cell = CellGeometry(cam_to_base, self.config.bin)
            segmentation = self.segmenter.segment(rgb, depth, intrinsics, cell=cell)
        elif segmentation.masks.shape[1:] != depth.shape:
            raise ValueError(
                f'segmentation masks have shape {segmentation.masks.shape[1:]}, '
                f'depth {depth.shape}')
        timing['segmentation'] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        rng = np.random.default_rng(self.config.grasp.seed)
        candidates = [self._grasp_for(i, mask, depth, intrinsics, cam_to_base, rng)
                      for i, mask in enumerate(segmentation.masks)]
        timing['grasps'] = (time.perf_counter() - t) * 1e3
        # Highest first (second paper); objects something lies on go last.
        accepted = sorted((c for c in candidates if c.accepted),
                          key=lambda c: (c.occluded, -c.score))
        rejected = [c for c in candidates if not c.accepted]
        timing['total'] = (time.perf_counter() - t0) * 1e3
        return PipelineResult(segmentation, accepted, rejected, timing)

    # -- one object -----------------------------------------------------------------
    def _grasp_for(self, index: int, mask: np.ndarray, depth: np.ndarray,
                   intrinsics: CameraIntrinsics, cam_to_base: RigidTransform,
                   rng: np.random.Generator) -> GraspCandidate:
        cfg = self.config
        g = cfg.grasp
        cand = GraspCandidate(instance=index, pixel=np.full(2, np.nan))

        def reject(reason: RejectReason, detail: str) -> GraspCandidate:
            cand.reason, cand.detail = reason, detail
            return cand

        # Work in the mask's bounding box (1 px border for the distance
        # transforms): full-frame operations per object dominated the cost.
        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
        if w == 0 or h == 0:
            return reject(RejectReason.SMALL_MASK, f'0 px < {g.min_mask_area_px}')
        x0, y0 = max(x - 1, 0), max(y - 1, 0)
        x1, y1 = min(x + w + 1, mask.shape[1]), min(y + h + 1, mask.shape[0])
        offset = np.array([x0, y0], dtype=np.float64)
        m = mask[y0:y1, x0:x1]
        d = depth[y0:y1, x0:x1]
        k = CameraIntrinsics(fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx - x0,
                             cy=intrinsics.cy - y0, width=x1 - x0, height=y1 - y0)
        area = int(np.count_nonzero(m))
        cand.mask_area_px = area
        centroid = mask_centroid(m)
        cand.pixel = centroid + offset
        if area < g.min_mask_area_px:
            return reject(RejectReason.SMALL_MASK, f'{area} px < {g.min_mask_area_px}')
        valid = m & np.isfinite(d)
        n_valid = int(np.count_nonzero(valid))
        if n_valid < max(3, g.min_valid_depth_fraction * area):
            return reject(RejectReason.LOW_VALID_DEPTH,
                          f'{n_valid} of {area} mask pixels have depth')
        # The median range of a large object needs no more than ~2000 samples.
        z_med = median(d[valid][::max(1, n_valid // 2000)])
        cup_px = cfg.suction.cup_radius_m * k.fx / z_med
        min_clear = (g.min_edge_distance_px or cup_px) + g.edge_margin_px
        # Pinhole dropouts inside the mask are not edges: fill holes smaller than
        # the cup so the skeleton is not pushed towards the boundary (nothing to
        # fill when every mask pixel has depth).
        region = valid if n_valid == area else (
            fill_small_holes(valid, max_area_px=int(np.pi * cup_px ** 2)) & m)

        # Grasp pixel and 2-D orientation.
        holes = find_hole_pair(m) if g.use_holes else None
        axis_2d = None
        pixel = None
        if holes is not None:
            hp = holes.grasp_pixel
            if valid[int(round(hp[1])), int(round(hp[0]))]:
                pixel, axis_2d = hp, holes.axis
        if pixel is None:
            if g.grasp_point == 'centroid':
                pixel = centroid
            else:
                pixel = skeleton_grasp_point(m, valid=region, min_clearance_px=min_clear,
                                             centroid=centroid)
        if pixel is None:
            return reject(RejectReason.NO_GRASP_POINT, 'empty skeleton')
        pixel = np.asarray(pixel, dtype=np.float64)
        crop = _ObjectCrop(mask, (x0, y0, x1, y1), m, d, valid, k, z_med)
        first = self._grasp_at(crop, cand, pixel, axis_2d, depth, intrinsics, cam_to_base, rng)
        if g.max_attempts < 2:
            return first

        def retry_at(attempt: int, alt: np.ndarray, **kwargs) -> GraspCandidate:
            retry = GraspCandidate(instance=index, pixel=alt + offset, mask_area_px=area,
                                   attempt=attempt)
            return self._grasp_at(crop, retry, alt, axis_2d, depth, intrinsics, cam_to_base,
                                  rng, **kwargs)

        if first.reason is RejectReason.NEAR_EDGE:
            # The skeleton point of a thin part (a ring, a bracket's arm) may sit
            # where it narrows, or where depth dropouts pulled the skeleton off
            # the mask's middle: the cup may still fit where the part is widest.
            # No disc wider than the mask's area fits (most small fragments).
            needed = (g.min_edge_distance_px or cup_px) + g.widest_edge_margin_px
            if np.sqrt(area / np.pi) < needed:
                return first
            widest = clearest_pixel(m, valid=valid, centroid=centroid)
            if widest is None or widest[1] < edge_clearance(m, pixel) + 0.5:
                return first
            # The widest spot of a mask that bled over a few pixels is where it
            # bled, so the retry keeps a wider margin from the edge.
            retry = retry_at(1, widest[0], edge_margin_px=g.widest_edge_margin_px)
            return retry if retry.accepted else first
        if first.reason not in _RETRY_REASONS:
            return first
        # A cup that does not seal or is too tilted at the first point (a crease,
        # a step between merged objects, a curved side) may fit elsewhere on the
        # object: try other interior points, nearest the centroid first.
        others = fallback_grasp_pixels(region, centroid=centroid, tried=pixel,
                                       min_clearance_px=min_clear, spacing_px=2.0 * cup_px,
                                       count=g.max_attempts - 1)
        for attempt, alt in enumerate(others, start=1):
            retry = retry_at(attempt, alt)
            if retry.accepted:
                return retry
        return first

    def _grasp_at(self, crop: _ObjectCrop, cand: GraspCandidate, pixel: np.ndarray,
                  axis_2d: np.ndarray | None, depth: np.ndarray, intrinsics: CameraIntrinsics,
                  cam_to_base: RigidTransform, rng: np.random.Generator, *,
                  edge_margin_px: float | None = None) -> GraspCandidate:
        """
        Fit, pose and filter one grasp ``pixel`` (crop coordinates) of an object.

        ``edge_margin_px`` overrides ``grasp.edge_margin_px``.
        """
        cfg = self.config
        g = cfg.grasp
        m, d, valid, k, z_med = crop.m, crop.d, crop.valid, crop.k, crop.z_med
        cand.pixel = pixel + np.array(crop.box[:2], dtype=np.float64)

        def reject(reason: RejectReason, detail: str) -> GraspCandidate:
            cand.reason, cand.detail = reason, detail
            return cand

        # The cup must fit on the mask at the grasp point's own depth; checked before
        # the plane fit because it is the most common rejection and cheap.
        u, v = int(round(pixel[0])), int(round(pixel[1]))
        query_z = float(d[v, u]) if valid[v, u] else z_med
        margin = g.edge_margin_px if edge_margin_px is None else edge_margin_px
        min_clear_here = ((g.min_edge_distance_px or cfg.suction.cup_radius_m * k.fx / query_z)
                          + margin)
        clearance = edge_clearance(m, pixel)
        if clearance < min_clear_here:
            return reject(RejectReason.NEAR_EDGE,
                          f'{clearance:.1f} px from the mask edge (< {min_clear_here:.1f})')

        # Only the object's points near the grasp pixel are back-projected: the
        # window grows until it holds twice K voxels (or a smaller one provably
        # holds the same K nearest), which saves most of the work on large objects
        # without changing which neighbours the fit sees.
        query = k.backproject(pixel[0], pixel[1], query_z)
        points = self._object_points(valid, d, k, pixel, z_med, query)
        if len(points) < 3:
            return reject(RejectReason.LOW_VALID_DEPTH, f'{len(points)} points near the grasp')
        nearest = k_nearest(points, query, k=g.knn_k)  # nearest first
        try:
            # A first fit on the closest points finds the local surface; the K
            # neighbours that lie on it (not over a crease onto another face) then
            # give the final, less noisy fit.
            plane = fit_plane(nearest[:g.knn_k_local], method=g.normal_method,
                              n_subsets=g.theil_sen_subsets, rng=rng)
            tol = max(0.002, g.surface_tolerance_sigmas * cfg.suction.depth_noise_at_1m_m
                      * query_z ** 2)
            on_surface = nearest[np.abs(plane.signed_distance(nearest)) <= tol]
            if len(on_surface) > g.knn_k_local:
                plane = fit_plane(on_surface, method=g.normal_method,
                                  n_subsets=g.theil_sen_subsets, rng=rng)
        except ValueError as exc:
            return reject(RejectReason.DEGENERATE_FIT, str(exc))
        position = plane.intersect_ray(k.backproject(pixel[0], pixel[1], 1.0))
        if position is None or np.linalg.norm(position - query) > 0.05:
            position = query
        cand.position_camera = position
        cand.normal_camera = plane.normal
        if axis_2d is None:  # only now: most objects are rejected before
            major = mask_major_axis(m)
            axis_2d = major[0] if major is not None else None
        axis_3d = None
        if axis_2d is not None:
            axis_3d = image_axis_on_plane(pixel, axis_2d, plane, k)
        cand.pose_camera = grasp_pose(position, plane.normal, axis_3d)
        cand.pose_base = cam_to_base @ cand.pose_camera
        p_base = cand.pose_base.translation
        cand.score = self._score(p_base, valid, d, k, cam_to_base)

        # The other filters, cheapest first; each rejection says what it measured.
        detail = check_workspace(p_base, cfg.workspace)
        if detail:
            return reject(RejectReason.OUTSIDE_WORKSPACE, detail)
        detail = check_tilt(cand.pose_base.rotation[:, 2], max_tilt_deg=cfg.suction.max_tilt_deg)
        if detail:
            return reject(RejectReason.TILT, detail)
        detail = check_bin(p_base, cfg.bin)
        if detail:
            return reject(RejectReason.ON_BIN, detail)
        detail = check_seal(depth, intrinsics, plane, position, cfg.suction)
        if detail:
            return reject(RejectReason.SEAL, detail)
        if cfg.ranking.demote_occluded:  # only ranking needs it
            def may_occlude(u: np.ndarray, v: np.ndarray) -> np.ndarray:
                return can_occlude(u, v, depth, intrinsics, cam_to_base, cfg.bin,
                                   top_z=cand.score,
                                   below_top_m=cfg.ranking.occluder_below_top_m)

            cand.occluded = is_occluded(crop.mask, depth, crop.box,
                                        step_m=cfg.ranking.occluder_step_m,
                                        min_fraction=cfg.ranking.occluder_fraction,
                                        min_side_fraction=cfg.ranking.occluder_side_fraction,
                                        may_occlude=may_occlude)
        return cand

    def _score(self, p_base: np.ndarray, valid: np.ndarray, depth: np.ndarray,
               intrinsics: CameraIntrinsics, cam_to_base: RigidTransform) -> float:
        """Rank height (m, base frame): the grasp point's, or the object's top (robust)."""
        if self.config.ranking.height == 'grasp_point':
            return float(p_base[2])
        vv, uu = np.nonzero(valid)
        if len(uu) > 4000:  # a regular subsample gives the same percentile
            keep = slice(None, None, len(uu) // 4000 + 1)
            vv, uu = vv[keep], uu[keep]
        z = cam_to_base.apply(intrinsics.backproject(uu, vv, depth[vv, uu]))[:, 2]
        return float(np.percentile(z, 95))

    def _object_points(self, valid: np.ndarray, depth: np.ndarray,
                       intrinsics: CameraIntrinsics, pixel: np.ndarray,
                       z: float, query: np.ndarray | None = None) -> np.ndarray:
        """
        Voxel-downsampled object points around ``pixel`` holding >= 2 K voxels.

        With ``query`` (the grasp point, camera frame) a window of half that
        size is tried first and returned when it provably holds the same K
        voxels nearest to ``query``: usually, at a quarter of the pixels.
        """
        g = self.config.grasp
        voxel = g.voxel_size_m
        # Radius (m) of a disc holding K voxels, doubled for margin.
        radius = (2.0 * max(voxel, 0.001) * np.sqrt(g.knn_k / np.pi)
                  + self.config.suction.cup_radius_m)
        h, w = valid.shape

        def voxels(half: int) -> tuple[np.ndarray, int, int, int, int]:
            u0, u1 = max(int(pixel[0]) - half, 0), min(int(pixel[0]) + half + 1, w)
            v0, v1 = max(int(pixel[1]) - half, 0), min(int(pixel[1]) + half + 1, h)
            pts, _ = backproject_depth(depth, intrinsics, valid, window=(u0, v0, u1, v1))
            return voxel_downsample(pts, voxel_size=voxel), u0, v0, u1, v1

        if query is not None:
            pts, u0, v0, u1, v1 = voxels(int(np.ceil(0.5 * radius * intrinsics.fx / z)) + 1)
            if len(pts) >= g.knn_k:
                # Every point of a voxel lies within sqrt(3) voxel of its centroid, so
                # if all pixels whose points lie within r = (K-th nearest centroid
                # distance + sqrt(3) voxel) of the query are inside this window, the
                # voxels that near are complete here and in any larger window: the
                # same K nearest. A point p with |p - q| <= r projects within
                # f r |(q_z, q_x)| / ((q_z - r) q_z) pixels of q's pixel (in u; v alike).
                diff = pts - query
                d2 = np.einsum('ij,ij->i', diff, diff)
                r = np.sqrt(np.partition(d2, g.knn_k - 1)[g.knn_k - 1]) + np.sqrt(3) * voxel
                qx, qy, qz = query.tolist()
                if qz > r:
                    reach = r / ((qz - r) * qz)
                    du = intrinsics.fx * reach * np.hypot(qz, qx) + 1.0  # +1 px: rounding
                    dv = intrinsics.fy * reach * np.hypot(qz, qy) + 1.0
                    # A side clipped to the crop has nothing of the object beyond it.
                    if ((u0 == 0 or u0 <= pixel[0] - du) and (u1 == w or pixel[0] + du < u1)
                            and (v0 == 0 or v0 <= pixel[1] - dv)
                            and (v1 == h or pixel[1] + dv < v1)):
                        return pts
        while True:
            half = int(np.ceil(radius * intrinsics.fx / z)) + 1
            pts, u0, v0, u1, v1 = voxels(half)
            whole = u0 == 0 and v0 == 0 and u1 == w and v1 == h
            if len(pts) >= 2 * g.knn_k or whole:
                return pts
            radius *= 2.0
