"""The pipeline's configuration: frozen dataclasses, the single source of parameter names.

Every leaf field carries a description and a range in its metadata. The ROS node
declares one parameter per leaf, named by its dotted path (``grasp.knn_k``), and
``config/params.yaml`` holds the same keys under ``grasp_perception_node.ros__parameters``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def param(default: Any, description: str, *, min: float | None = None,
          max: float | None = None, choices: tuple | None = None,
          length: int | None = None) -> Any:
    """A config field with its documentation and allowed range."""
    meta = {'description': description, 'min': min, 'max': max,
            'choices': choices, 'length': length}
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class DepthSegmenterConfig:
    """Weight-free segmentation from depth (and colour)."""

    support_distance_m: float = param(
        0.008, 'Points closer than this to the fitted bin floor are background (m).',
        min=0.0005, max=0.1)
    depth_edge_m: float = param(
        0.006, 'Depth jump between neighbouring pixels (per metre of range) that separates '
        'two objects (m/m).', min=0.0005, max=0.2)
    normal_edge_deg: float = param(
        35.0, 'Angle between neighbouring surface normals that marks an edge (deg).',
        min=1.0, max=90.0)
    color_edge: float = param(
        0.0, 'Colour gradient (0-1 units) that also separates regions; 0 disables.',
        min=0.0, max=1.0)
    min_area_px: int = param(150, 'Smallest region kept as an object (pixels).',
                             min=1, max=1000000)
    smoothing_px: int = param(2, 'Median filter radius applied to depth first (pixels).',
                              min=0, max=10)


@dataclass(frozen=True)
class MaskRCNNConfig:
    """Class-agnostic torchvision Mask R-CNN."""

    weights: str = param('', 'Path of the Mask R-CNN weights (state_dict or safetensors).')
    arch: str = param('resnet50_fpn', 'Backbone architecture.',
                      choices=('resnet50_fpn', 'resnet50_fpn_v2', 'mobilenet_v3_fpn'))
    input: str = param('rgb', 'Network input: colour, depth as 3 channels, or both.',
                       choices=('rgb', 'depth', 'rgbd'))
    device: str = param('auto', 'Torch device.', choices=('auto', 'cpu', 'cuda'))
    score_threshold: float = param(0.5, 'Detections below this score are dropped.',
                                   min=0.0, max=1.0)
    nms_threshold: float = param(0.5, 'IoU of box non-maximum suppression.', min=0.0, max=1.0)
    detections_per_image: int = param(50, 'Most detections kept per image.', min=1, max=1000)
    min_size: int = param(480, 'Shorter image side fed to the network (pixels).',
                          min=64, max=2048)
    rpn_post_nms_top_n: int = param(300, 'RPN proposals kept at test time.', min=10, max=5000)
    mask_threshold: float = param(0.5, 'Mask probability threshold.', min=0.0, max=1.0)
    min_mask_area_px: int = param(100, 'Smallest mask kept (pixels).', min=0, max=1000000)


@dataclass(frozen=True)
class SamConfig:
    """Optional SAM refinement of Mask R-CNN masks with their boxes as prompts."""

    enabled: bool = param(False, 'Refine masks with SAM (needs a checkpoint).')
    checkpoint: str = param('', 'Path of the SAM checkpoint.')
    model_type: str = param('vit_b', 'SAM variant.', choices=('vit_b', 'vit_l', 'vit_h', 'vit_t'))
    min_score: float = param(0.8, 'A refined mask replaces the original only above this '
                             'predicted IoU.', min=0.0, max=1.0)


@dataclass(frozen=True)
class SegmentationConfig:
    segmenter: str = param('depth', 'Segmenter: weight-free depth, or learned Mask R-CNN.',
                           choices=('depth', 'maskrcnn'))
    depth: DepthSegmenterConfig = field(default_factory=DepthSegmenterConfig)
    maskrcnn: MaskRCNNConfig = field(default_factory=MaskRCNNConfig)
    sam: SamConfig = field(default_factory=SamConfig)


@dataclass(frozen=True)
class GraspConfig:
    """Per-object suction grasp computation (second paper, section II-A)."""

    grasp_point: str = param(
        'skeleton', 'Grasp pixel: mask centroid projected onto the skeleton, or the raw '
        'centroid (baseline).', choices=('skeleton', 'centroid'))
    use_holes: bool = param(
        True, 'Parts with two interior holes: orientation from the big hole to the small '
        'one, grasp point halfway (first paper).')
    normal_method: str = param('theil_sen', 'Plane fit for the approach normal.',
                               choices=('theil_sen', 'lstsq'))
    voxel_size_m: float = param(0.003, 'Voxel edge of the downsampling (m); 0 disables.',
                                min=0.0, max=0.05)
    knn_k: int = param(50, 'Nearest points to the grasp point used for the plane fit.',
                       min=3, max=5000)
    theil_sen_subsets: int = param(300, 'Random 3-point subsets whose planes are medianed.',
                                   min=10, max=100000)
    min_mask_area_px: int = param(200, 'Objects with a smaller mask are rejected (pixels).',
                                  min=1, max=1000000)
    min_valid_depth_fraction: float = param(
        0.3, 'Objects with less valid depth inside the mask are rejected.', min=0.0, max=1.0)
    min_edge_distance_px: float = param(
        0.0, 'Grasp pixels closer than this to the mask boundary are rejected; 0 uses the '
        'suction cup radius.', min=0.0, max=500.0)
    seed: int = param(0, 'Seed of the Theil-Sen subset sampling (reproducible output).',
                      min=0, max=2**31 - 1)


@dataclass(frozen=True)
class SuctionConfig:
    cup_radius_m: float = param(0.01, 'Suction cup radius (m).', min=0.001, max=0.2)
    seal_tolerance_m: float = param(
        0.004, 'Points within the cup must lie this close to the fitted plane (m).',
        min=0.0001, max=0.05)
    seal_min_fraction: float = param(
        0.85, 'Fraction of points within the cup that must be within tolerance.',
        min=0.0, max=1.0)
    max_tilt_deg: float = param(
        45.0, 'Largest angle between the approach axis and straight down in the base '
        'frame (deg).', min=0.0, max=180.0)


@dataclass(frozen=True)
class FramesConfig:
    base_frame: str = param('base_link', 'Robot base frame (REP-105).')
    target_frame: str = param(
        'base_link', 'Frame of the published poses: base_frame, or empty for the camera frame.')
    camera_to_base_xyz: tuple = param(
        (0.0, 0.0, 0.8), 'Static camera optical frame origin in the base frame (m).', length=3)
    camera_to_base_quat: tuple = param(
        (1.0, 0.0, 0.0, 0.0), 'Static camera optical frame orientation in the base frame '
        '[x, y, z, w]; the default looks straight down.', length=4)


@dataclass(frozen=True)
class WorkspaceConfig:
    min_xyz: tuple = param((-0.4, -0.4, -0.05), 'Workspace box lower corner, base frame (m).',
                           length=3)
    max_xyz: tuple = param((0.4, 0.4, 0.6), 'Workspace box upper corner, base frame (m).',
                           length=3)


@dataclass(frozen=True)
class BinConfig:
    enabled: bool = param(True, 'Reject grasps on or near the bin.')
    center_xyz: tuple = param((0.0, 0.0, 0.0), 'Centre of the bin floor, base frame (m).',
                              length=3)
    yaw_deg: float = param(0.0, 'Bin rotation about base +Z (deg).', min=-180.0, max=180.0)
    inner_size: tuple = param((0.4, 0.3, 0.15), 'Inner length, width and wall height (m).',
                              length=3)
    wall_margin_m: float = param(0.015, 'Grasps closer than this to a wall are rejected (m).',
                                 min=0.0, max=0.2)
    floor_margin_m: float = param(0.006, 'Grasps lower than this above the floor are '
                                  'rejected (m).', min=0.0, max=0.2)


@dataclass(frozen=True)
class PipelineConfig:
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    suction: SuctionConfig = field(default_factory=SuctionConfig)
    frames: FramesConfig = field(default_factory=FramesConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    bin: BinConfig = field(default_factory=BinConfig)

    def __post_init__(self) -> None:
        for name, value, meta in iter_leaves(self):
            check_value(name, value, meta)
        lo = np.asarray(self.workspace.min_xyz)
        hi = np.asarray(self.workspace.max_xyz)
        if np.any(lo >= hi):
            raise ValueError(
                f'workspace.min_xyz {list(lo)} must be below workspace.max_xyz {list(hi)}')
        if np.linalg.norm(self.frames.camera_to_base_quat) < 1e-6:
            raise ValueError(
                f'frames.camera_to_base_quat {list(self.frames.camera_to_base_quat)} is zero')

    # -- flat views used by the ROS node and the YAML file --------------------------
    def to_flat(self) -> dict[str, Any]:
        """``{'grasp.knn_k': 50, ...}`` of every leaf."""
        return {name: value for name, value, _ in iter_leaves(self)}

    def replace(self, updates: dict[str, Any]) -> 'PipelineConfig':
        """A copy with dotted-name ``updates`` applied and validated."""
        return from_flat({**self.to_flat(), **updates})

    @classmethod
    def from_yaml(cls, path: str | Path, *, node_name: str = 'grasp_perception_node'
                  ) -> 'PipelineConfig':
        """Load a ROS 2 params file (``node: ros__parameters: ...``) or a plain nested dict."""
        import yaml
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except OSError as exc:
            raise ValueError(f'cannot read params file {path}: {exc}') from exc
        except yaml.YAMLError as exc:
            raise ValueError(f'params file {path} is not valid YAML: {exc}') from exc
        if not isinstance(data, dict):
            raise ValueError(f'params file {path} must hold a mapping')
        for key in (node_name, f'/{node_name}', '/**'):
            if isinstance(data.get(key), dict) and 'ros__parameters' in data[key]:
                data = data[key]['ros__parameters']
                break
        return from_flat(flatten(data))


def flatten(data: dict, prefix: str = '') -> dict[str, Any]:
    """Nested dict to dotted keys."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def iter_leaves(obj: Any, prefix: str = '') -> Iterator[tuple[str, Any, dict]]:
    """Yield ``(dotted_name, value, metadata)`` for every leaf field."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from iter_leaves(value, f'{prefix}{f.name}.')
        else:
            yield f'{prefix}{f.name}', value, dict(f.metadata)


def leaf_specs(cls: type = PipelineConfig) -> list[tuple[str, Any, dict]]:
    """``(name, default, metadata)`` of every leaf of a config class."""
    return list(iter_leaves(cls()))


def check_value(name: str, value: Any, meta: dict) -> None:
    """Raise ValueError naming ``name`` when ``value`` breaks its range."""
    length = meta.get('length')
    if length is not None:
        if not isinstance(value, tuple) or len(value) != length:
            raise ValueError(f'{name} must be a list of {length} numbers, got {value!r}')
        if not all(np.isfinite(float(v)) for v in value):
            raise ValueError(f'{name} must be finite, got {value!r}')
        return
    if meta.get('choices') and value not in meta['choices']:
        raise ValueError(f'{name}={value!r} is not one of {list(meta["choices"])}')
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if not np.isfinite(value):
            raise ValueError(f'{name}={value!r} is not finite')
        if meta.get('min') is not None and value < meta['min']:
            raise ValueError(f'{name}={value!r} is below its minimum {meta["min"]}')
        if meta.get('max') is not None and value > meta['max']:
            raise ValueError(f'{name}={value!r} is above its maximum {meta["max"]}')


def _coerce(name: str, value: Any, default: Any) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f'{name} must be true or false, got {value!r}')
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) and not (
                isinstance(value, float) and value.is_integer()):
            raise ValueError(f'{name} must be an integer, got {value!r}')
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
            raise ValueError(f'{name} must be a number, got {value!r}')
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f'{name} must be a string, got {value!r}')
        return value
    if isinstance(default, tuple):
        if isinstance(value, (str, bytes)) or not hasattr(value, '__iter__'):
            raise ValueError(f'{name} must be a list of numbers, got {value!r}')
        try:
            return tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f'{name} must be a list of numbers, got {value!r}') from None
    return value


def from_flat(values: dict[str, Any], cls: type = PipelineConfig) -> Any:
    """Build a config from dotted keys; unknown keys and bad values raise ValueError."""
    defaults = {name: default for name, default, _ in leaf_specs(cls)}
    unknown = sorted(set(values) - set(defaults))
    if unknown:
        raise ValueError(f'unknown parameter(s): {", ".join(unknown)}')
    merged = {k: _coerce(k, values[k], d) if k in values else d for k, d in defaults.items()}
    return _build(cls, merged, '')


def _build(cls: type, merged: dict[str, Any], prefix: str) -> Any:
    kwargs = {}
    for f in dataclasses.fields(cls):
        name = f'{prefix}{f.name}'
        if dataclasses.is_dataclass(f.type) or (isinstance(f.type, str) and name not in merged):
            sub = _field_class(cls, f.name)
            kwargs[f.name] = _build(sub, merged, name + '.')
        else:
            kwargs[f.name] = merged[name]
    return cls(**kwargs)


def _field_class(cls: type, name: str) -> type:
    return type(getattr(cls(), name))
