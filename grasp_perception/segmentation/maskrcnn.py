"""
Class-agnostic torchvision Mask R-CNN: model construction, safe weight loading, inference.

Three backbones share one interface: ResNet-50-FPN (v1 and v2, as torchvision builds them)
and MobileNetV3-Large-FPN (a Mask R-CNN on torchvision's MobileNetV3 FPN backbone, for
speed). All are built with ``weights=None`` and ``weights_backbone=None``: nothing is ever
downloaded. Weights come from a file, either a checkpoint written by
``grasp-perception train`` (a state dict plus its ``arch``/``input`` metadata) or
torchvision's own COCO checkpoint (91 classes), whose foreground classes are merged into
one "object" class by class-agnostic non-maximum suppression.

The network input is one of

* ``rgb``: the colour image, 3 channels;
* ``depth``: depth rendered as 3 identical channels (as SD Mask R-CNN does), so that the
  unchanged 3-channel stem (and COCO-initialised filters) can be used;
* ``rgbd``: 4 channels, colour plus the normalised depth, with the first convolution
  widened to 4 input channels (the depth filter starts as the mean of the colour filters).

On the CPU the loaded model is prepared for inference (:func:`optimize_for_cpu`): batch
norms are folded into the convolutions and 3x3 stride-1 convolutions run with NNPACK's
Winograd kernels, which need about a fifth of the multiplications; the outputs are the
same to float rounding. With fewer test-time proposals and in-box mask pasting this makes
the CPU path 1.6x (ResNet-50-FPN v1: 2.33 -> 1.42 s per 640x480 frame with 20 detections
on 2 cores) to 2.1x (v2 at the 800 size) as fast as torchvision's defaults
(``bench/bench_maskrcnn.py``).
"""
from __future__ import annotations

from dataclasses import dataclass
import functools
import logging
import os
from pathlib import Path
from typing import Any, TYPE_CHECKING

import numpy as np

from ..camera import CameraIntrinsics
from ..checkpoint import load_torch_file
from ..config import SegmentationConfig
from ..types import CellGeometry, Segmentation

if TYPE_CHECKING:
    import torch
    # torchvision ships no types: its MaskRCNN (a torch.nn.Module) is Any to mypy.
    from torchvision.models.detection import MaskRCNN

    from .sam import SamRefiner

log = logging.getLogger(__name__)

ARCHS = ('resnet50_fpn', 'resnet50_fpn_v2', 'mobilenet_v3_fpn')
INPUTS = ('rgb', 'depth', 'rgbd')
INPUT_CHANNELS = {'rgb': 3, 'depth': 3, 'rgbd': 4}
CHECKPOINT_FORMAT = 'grasp_perception.maskrcnn'
CHECKPOINT_VERSION = 1

_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)
# The rendered depth lies in [0.05, 1] with 0 = invalid; roughly centred.
_DEPTH_MEAN = 0.5
_DEPTH_STD = 0.25


class WeightsError(ValueError):
    """A weights file is missing, unreadable, or holds another model than configured."""


# -- input encoding --------------------------------------------------------------------

def depth_intensity(depth: np.ndarray) -> np.ndarray:
    """
    Render depth as a normalised intensity image, near = bright.

    Parameters
    ----------
    depth
        (H, W) float, metres, NaN or <= 0 = invalid

    Returns
    -------
    (H, W) float32 in [0, 1]: valid pixels map linearly from the 99th percentile
    of valid depth (0.05) to the 1st percentile (1.0), clipped; invalid pixels are 0.
    Normalising per image makes the rendering independent of the camera height, which
    is what lets a model trained on synthetic bins transfer to another set-up.

    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f'depth must be (H, W), got shape {depth.shape}')
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape, np.float32)
    if not valid.any():
        return out
    lo, hi = np.percentile(depth[valid], [1.0, 99.0])
    span = max(float(hi - lo), 1e-3)
    scaled = (hi - depth[valid]) / span
    out[valid] = 0.05 + 0.95 * np.clip(scaled, 0.0, 1.0)
    return out


def encode_input(rgb: np.ndarray | None, depth: np.ndarray | None,
                 input: str) -> np.ndarray:  # noqa: A002
    """
    Encode one frame as the network input.

    Parameters
    ----------
    rgb
        (H, W, 3) uint8 RGB, needed for ``rgb`` and ``rgbd``
    depth
        (H, W) float32 metres, NaN = invalid, needed for ``depth`` and ``rgbd``
    input
        'rgb' | 'depth' | 'rgbd'

    Returns
    -------
    (C, H, W) float32 in [0, 1], C = 3, 3 or 4.

    """
    if input not in INPUTS:
        raise ValueError(f'input {input!r} is not one of {list(INPUTS)}')
    planes: list[np.ndarray] = []
    if input in ('rgb', 'rgbd'):
        if rgb is None:
            raise ValueError(f'input {input!r} needs an rgb image')
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f'rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}')
        planes.extend(np.moveaxis(rgb, 2, 0).astype(np.float32) / 255.0)
    if input in ('depth', 'rgbd'):
        if depth is None:
            raise ValueError(f'input {input!r} needs a depth image')
        d = depth_intensity(depth)
        if planes and d.shape != planes[0].shape:
            raise ValueError(f'depth has shape {d.shape}, rgb {planes[0].shape}')
        planes.extend([d] * (3 if input == 'depth' else 1))
    return np.ascontiguousarray(np.stack(planes))


def _norm_stats(input: str) -> tuple[list[float], list[float]]:  # noqa: A002
    if input == 'rgb':
        return list(_RGB_MEAN), list(_RGB_STD)
    if input == 'depth':
        return [_DEPTH_MEAN] * 3, [_DEPTH_STD] * 3
    return [*_RGB_MEAN, _DEPTH_MEAN], [*_RGB_STD, _DEPTH_STD]


# -- model construction ----------------------------------------------------------------

def create_model(arch: str, *, input: str = 'rgb',  # noqa: A002
                 num_classes: int = 2, min_size: int = 480,
                 max_size: int | None = None, score_threshold: float = 0.05,
                 nms_threshold: float = 0.5, detections_per_image: int = 100,
                 rpn_pre_nms_top_n_test: int = 1000, rpn_post_nms_top_n_test: int = 1000,
                 rois_per_image: int = 512, frozen_bn: bool = False) -> MaskRCNN:
    """
    Build a randomly initialised torchvision ``MaskRCNN`` (nothing is downloaded).

    Parameters
    ----------
    arch
        one of :data:`ARCHS`
    input
        one of :data:`INPUTS`; sets the first convolution's channels and the
        normalisation statistics
    num_classes
        classes including background (2 = background + object)
    min_size, max_size
        the internal resize (shorter side, longest side cap; pixels);
        ``max_size`` defaults to ``min_size * 1333 / 800`` as torchvision's 800/1333
    score_threshold, nms_threshold, detections_per_image
        box post-processing
    rpn_pre_nms_top_n_test, rpn_post_nms_top_n_test
        RPN proposals per level / in all
        at test time
    rois_per_image
        RoIs sampled per training image for the box and mask heads (a
        quarter of them positive); the mask head's cost grows with it
    frozen_bn
        use FrozenBatchNorm2d in the backbone (fine-tuning from pretrained
        weights with small batches); otherwise BatchNorm2d (training from scratch)

    """
    import torch
    from torchvision.models.detection import mask_rcnn
    from torchvision.ops import misc

    if arch not in ARCHS:
        raise ValueError(f'arch {arch!r} is not one of {list(ARCHS)}')
    if input not in INPUTS:
        raise ValueError(f'input {input!r} is not one of {list(INPUTS)}')
    if num_classes < 2:
        raise ValueError(f'num_classes {num_classes} must be >= 2 (background + object)')
    if max_size is None:
        max_size = int(round(min_size * 1333 / 800))
    mean, std = _norm_stats(input)
    kwargs = {'min_size': min_size, 'max_size': max_size, 'image_mean': mean,
              'image_std': std, 'box_score_thresh': score_threshold,
              'box_nms_thresh': nms_threshold, 'box_detections_per_img': detections_per_image,
              'rpn_pre_nms_top_n_test': rpn_pre_nms_top_n_test,
              'rpn_post_nms_top_n_test': rpn_post_nms_top_n_test,
              'box_batch_size_per_image': rois_per_image}
    norm = misc.FrozenBatchNorm2d if frozen_bn else torch.nn.BatchNorm2d
    if arch == 'resnet50_fpn':
        from torchvision.models import resnet50
        from torchvision.models.detection.backbone_utils import _resnet_fpn_extractor
        backbone = _resnet_fpn_extractor(resnet50(weights=None, norm_layer=norm), 5)
        model = mask_rcnn.MaskRCNN(backbone, num_classes=num_classes, **kwargs)
    elif arch == 'resnet50_fpn_v2':
        if frozen_bn:
            # v2 is trained with BatchNorm throughout; torchvision builds it the same way.
            norm = torch.nn.BatchNorm2d
        from torchvision.models import resnet50
        from torchvision.models.detection.backbone_utils import _resnet_fpn_extractor
        from torchvision.models.detection.faster_rcnn import (FastRCNNConvFCHead,
                                                              _default_anchorgen)
        from torchvision.models.detection.rpn import RPNHead
        backbone = _resnet_fpn_extractor(resnet50(weights=None, norm_layer=norm), 5,
                                         norm_layer=torch.nn.BatchNorm2d)
        anchors = _default_anchorgen()
        rpn_head = RPNHead(backbone.out_channels, anchors.num_anchors_per_location()[0],
                           conv_depth=2)
        box_head = FastRCNNConvFCHead((backbone.out_channels, 7, 7), [256, 256, 256, 256],
                                      [1024], norm_layer=torch.nn.BatchNorm2d)
        mask_head = mask_rcnn.MaskRCNNHeads(backbone.out_channels, [256, 256, 256, 256], 1,
                                            norm_layer=torch.nn.BatchNorm2d)
        model = mask_rcnn.MaskRCNN(backbone, num_classes=num_classes,
                                   rpn_anchor_generator=anchors, rpn_head=rpn_head,
                                   box_head=box_head, mask_head=mask_head, **kwargs)
    else:
        from torchvision.models.detection.anchor_utils import AnchorGenerator
        from torchvision.models.detection.backbone_utils import mobilenet_backbone
        from torchvision.ops import MultiScaleRoIAlign
        backbone = mobilenet_backbone(backbone_name='mobilenet_v3_large', weights=None,
                                      fpn=True, trainable_layers=6, norm_layer=norm)
        # The FPN returns two maps (strides 16, 32) plus 'pool', as torchvision's
        # fasterrcnn_mobilenet_v3_large_fpn; anchors and RoI pooling follow from that.
        anchors = AnchorGenerator(((32, 64, 128, 256, 512),) * 3, ((0.5, 1.0, 2.0),) * 3)
        model = mask_rcnn.MaskRCNN(
            backbone, num_classes=num_classes, rpn_anchor_generator=anchors,
            box_roi_pool=MultiScaleRoIAlign(['0', '1'], 7, 2),
            mask_roi_pool=MultiScaleRoIAlign(['0', '1'], 14, 2), **kwargs)
    if INPUT_CHANNELS[input] != 3:
        _widen_first_conv(model, INPUT_CHANNELS[input])
    return model


def first_conv_name(model: MaskRCNN) -> str:
    """Dotted name of the backbone's first convolution (the image stem)."""
    import torch
    for name, module in model.backbone.body.named_modules():
        if isinstance(module, torch.nn.Conv2d):
            return f'backbone.body.{name}'
    raise ValueError('model has no convolution in its backbone')


def _widen_first_conv(model: MaskRCNN, channels: int) -> None:
    import torch
    name = first_conv_name(model)
    parent_name, _, leaf = name.rpartition('.')
    parent = model.get_submodule(parent_name)
    old = getattr(parent, leaf)
    new = torch.nn.Conv2d(channels, old.out_channels, old.kernel_size, old.stride,
                          old.padding, bias=old.bias is not None)
    with torch.no_grad():
        new.weight.copy_(widen_conv_weight(old.weight, channels))
        if old.bias is not None and new.bias is not None:
            new.bias.copy_(old.bias)
    setattr(parent, leaf, new)


def widen_conv_weight(weight: torch.Tensor, channels: int) -> torch.Tensor:
    """
    Widen a 3-channel stem filter ``(O, 3, k, k)`` to ``channels`` inputs.

    Extra input channels get the mean of the colour filters (the usual way to start a
    depth filter from colour features).
    """
    import torch
    extra = channels - weight.shape[1]
    if extra <= 0:
        return weight[:, :channels].clone()
    mean = weight.mean(dim=1, keepdim=True)
    return torch.cat([weight, mean.expand(-1, extra, -1, -1)], dim=1)


# -- weights files ---------------------------------------------------------------------

@dataclass(frozen=True)
class WeightsInfo:
    """
    What a weights file holds.

    ``arch`` is read from the metadata of the project's checkpoints, or recognised
    from the state dict's keys (torchvision files); ``input`` is None when unknown.
    """

    path: str
    arch: str
    input: str | None  # noqa: A003
    num_classes: int
    in_channels: int
    from_trainer: bool
    metadata: dict


def identify_arch(state_dict: dict) -> str | None:
    """Recognise the architecture of a Mask R-CNN state dict by its keys."""
    keys = set(state_dict)
    if 'backbone.body.conv1.weight' in keys:
        if 'roi_heads.box_head.fc6.weight' in keys:
            return 'resnet50_fpn'
        if 'roi_heads.box_head.0.0.weight' in keys:
            return 'resnet50_fpn_v2'
    if 'backbone.body.0.0.weight' in keys and 'roi_heads.box_head.fc6.weight' in keys:
        return 'mobilenet_v3_fpn'
    return None


def _upgrade_keys(state_dict: dict) -> dict:
    """Rename keys of older torchvision checkpoints (RPN head before conv_depth)."""
    out = {}
    for key, value in state_dict.items():
        if key in ('rpn.head.conv.weight', 'rpn.head.conv.bias'):
            key = key.replace('rpn.head.conv.', 'rpn.head.conv.0.0.')
        out[key] = value
    return out


def read_weights(path: str | os.PathLike) -> tuple[dict, WeightsInfo]:
    """
    Load a weights file safely (no code execution) and describe it.

    Accepts the trainer's checkpoint (``--out`` file or its ``.ckpt`` resume file), a
    plain state dict (torchvision's COCO checkpoint) or, where the ``safetensors``
    package is installed, a ``.safetensors`` file.

    Raises
    ------
    WeightsError
        For an empty path, a missing file, a file that is not a readable checkpoint,
        or one that is not a torchvision Mask R-CNN.

    """
    import torch
    if not str(path):
        raise WeightsError('no Mask R-CNN weights given (maskrcnn.weights is empty); '
                           'train some with `grasp-perception train`')
    p = Path(path)
    metadata: dict = {}
    if p.suffix != '.safetensors':
        obj: Any = load_torch_file(p, what='Mask R-CNN weights file', error=WeightsError)
    elif not p.is_file():
        raise WeightsError(f'Mask R-CNN weights file {p} does not exist')
    else:
        try:
            from safetensors import safe_open
            with safe_open(str(p), framework='pt') as f:
                metadata = dict(f.metadata() or {})
                obj = {k: f.get_tensor(k) for k in f.keys()}
        except ImportError as exc:
            raise WeightsError(f'{p}: reading .safetensors needs the safetensors package '
                               f'({exc})') from exc
        except Exception as exc:  # safetensors raises many types for corrupt files
            raise WeightsError(f'Mask R-CNN weights file {p} is corrupt or not a '
                               f'safetensors file: {type(exc).__name__}: {exc}') from exc
    from_trainer = isinstance(obj, dict) and obj.get('format') == CHECKPOINT_FORMAT
    if from_trainer:
        metadata = {k: v for k, v in obj.items() if k not in ('state_dict', 'optimizer')}
        state_dict = obj.get('state_dict')
    elif isinstance(obj, dict) and 'model' in obj and isinstance(obj['model'], dict):
        state_dict = obj['model']  # torchvision reference-scripts checkpoint
    else:
        state_dict = obj
    if not isinstance(state_dict, dict) or not state_dict or not all(
            isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise WeightsError(f'{p} does not hold a state dict of tensors '
                           f'(found {type(state_dict).__name__})')
    state_dict = _upgrade_keys(dict(state_dict))
    found = identify_arch(state_dict)
    if found is None:
        raise WeightsError(f'{p} is not a torchvision Mask R-CNN checkpoint of a known '
                           f'architecture {list(ARCHS)} (first keys: '
                           f'{sorted(state_dict)[:3]})')
    if 'roi_heads.box_predictor.cls_score.weight' not in state_dict or \
            'roi_heads.mask_predictor.mask_fcn_logits.weight' not in state_dict:
        raise WeightsError(f'{p} has no box or mask predictor (a detector, not Mask R-CNN?)')
    if metadata.get('arch') not in (None, found):
        raise WeightsError(f'{p}: metadata says arch {metadata["arch"]!r} but the tensors '
                           f'are a {found} model')
    in_channels = int(state_dict[first_conv_name_for(found)].shape[1])
    info = WeightsInfo(
        path=str(p), arch=found, input=metadata.get('input'),
        num_classes=int(state_dict['roi_heads.box_predictor.cls_score.weight'].shape[0]),
        in_channels=in_channels, from_trainer=from_trainer, metadata=metadata)
    return state_dict, info


def first_conv_name_for(arch: str) -> str:
    """State-dict key of the stem convolution's weight for ``arch``."""
    if arch == 'mobilenet_v3_fpn':
        return 'backbone.body.0.0.weight'
    return 'backbone.body.conv1.weight'


def check_weights(info: WeightsInfo, *, arch: str, input: str) -> None:  # noqa: A002
    """Raise WeightsError when a weights file does not fit the configured model."""
    if info.arch != arch:
        raise WeightsError(f'{info.path} holds a {info.arch} Mask R-CNN but maskrcnn.arch '
                           f'is {arch!r}: set maskrcnn.arch to {info.arch!r} or give '
                           f'{arch} weights')
    if info.input is not None and info.input != input:
        raise WeightsError(f'{info.path} was trained with input {info.input!r} but '
                           f'maskrcnn.input is {input!r}')
    if info.in_channels != INPUT_CHANNELS[input]:
        raise WeightsError(f'{info.path} takes {info.in_channels}-channel images but input '
                           f'{input!r} has {INPUT_CHANNELS[input]} channels')


def load_state_dict_checked(model: torch.nn.Module, state_dict: dict, *, path: str = '') -> None:
    """
    ``model.load_state_dict`` with a clear WeightsError for any key or shape mismatch.

    BatchNorm ``num_batches_tracked`` counters (absent with FrozenBatchNorm) are ignored.
    """
    own = model.state_dict()
    missing = [k for k in own if k not in state_dict and not k.endswith('num_batches_tracked')]
    unexpected = [k for k in state_dict
                  if k not in own and not k.endswith('num_batches_tracked')]
    shapes = [f'{k}: file {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}'
              for k in state_dict if k in own and state_dict[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f'{len(missing)} missing keys (e.g. {missing[:3]})')
        if unexpected:
            parts.append(f'{len(unexpected)} unexpected keys (e.g. {unexpected[:3]})')
        if shapes:
            parts.append(f'{len(shapes)} shape mismatches (e.g. {shapes[:2]})')
        raise WeightsError(f'weights {path} do not fit the model: ' + '; '.join(parts))
    model.load_state_dict({k: v for k, v in state_dict.items() if k in own}, strict=False)


def save_weights(model: MaskRCNN, path: str | os.PathLike, *, arch: str, input: str,  # noqa: A002
                 extra: dict | None = None) -> None:
    """
    Write the model's weights with their metadata (what ``maskrcnn.weights`` takes).

    The file is a plain dict of tensors and primitives, so ``torch.load(...,
    weights_only=True)`` reads it; written to a temporary file first, then renamed.
    """
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    obj = {'format': CHECKPOINT_FORMAT, 'version': CHECKPOINT_VERSION, 'arch': arch,
           'input': input,
           'num_classes': int(state['roi_heads.box_predictor.cls_score.weight'].shape[0]),
           'min_size': int(_min_size(model)), **(extra or {}), 'state_dict': state}
    _atomic_save(obj, path)


def _min_size(model: MaskRCNN) -> int:
    size = model.transform.min_size
    return int(size[0] if isinstance(size, (tuple, list)) else size)


def _atomic_save(obj: Any, path: str | os.PathLike) -> None:
    import torch
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp')
    torch.save(obj, tmp)
    os.replace(tmp, path)


def resolve_device(device: str) -> torch.device:
    """``'auto'`` -> cuda when available, else cpu; 'cuda' without a GPU raises."""
    import torch
    if device not in ('auto', 'cpu', 'cuda') and not str(device).startswith('cuda:'):
        raise ValueError(f'device {device!r} is not one of auto, cpu, cuda')
    if device == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    if str(device).startswith('cuda') and not torch.cuda.is_available():
        raise ValueError(f'device {device!r} asked for but torch sees no CUDA GPU')
    return torch.device(device)


# -- CPU inference kernels -------------------------------------------------------------

def fold_batchnorm(model: torch.nn.Module) -> int:
    """
    Fold each inference-mode batch norm into the convolution before it, in place.

    Covers the layouts torchvision's detection models use: containers that run their
    children in order (``Sequential``, such as ``Conv2dNormActivation`` and ResNet's
    ``downsample``, and the ``IntermediateLayerGetter`` that holds the ResNet stem) with a
    ``Conv2d`` child directly followed by a ``BatchNorm2d`` or ``FrozenBatchNorm2d``
    child, and ResNet blocks (``convK`` followed by ``bnK``). The convolution's weight is
    scaled per output channel by ``s = gamma / sqrt(var + eps)``, it gains the bias
    ``beta + (bias - mean) * s``, and the norm becomes ``Identity``: the same function up
    to float rounding. Norms in other places are left as they are.

    Parameters
    ----------
    model
        a ``torch.nn.Module`` in eval mode; it must not be trained afterwards

    Returns
    -------
    The number of norms folded.

    """
    import torch
    from torchvision.models.detection.backbone_utils import IntermediateLayerGetter
    from torchvision.models.resnet import BasicBlock, Bottleneck
    from torchvision.ops.misc import FrozenBatchNorm2d

    if model.training:
        raise ValueError('fold_batchnorm needs a model in eval mode (model.eval())')
    norm_types = (torch.nn.BatchNorm2d, FrozenBatchNorm2d)
    pairs = []
    for parent in model.modules():
        if isinstance(parent, (torch.nn.Sequential, IntermediateLayerGetter)):
            names = list(parent._modules)
            pairs += [(parent, a, b) for a, b in zip(names, names[1:])]
        elif isinstance(parent, (Bottleneck, BasicBlock)):
            pairs += [(parent, f'conv{i}', f'bn{i}') for i in (1, 2, 3)
                      if hasattr(parent, f'conv{i}')]
    folded = 0
    for parent, conv_name, norm_name in pairs:
        conv = getattr(parent, conv_name)
        norm = getattr(parent, norm_name)
        if not (type(conv) is torch.nn.Conv2d and isinstance(norm, norm_types)):
            continue
        # Both are None together (track_running_stats=False).
        running_var = getattr(norm, 'running_var', None)
        running_mean = getattr(norm, 'running_mean', None)
        if running_var is None or running_mean is None:
            continue  # batch statistics even in eval: nothing to fold
        with torch.no_grad():
            gamma = norm.weight if norm.weight is not None else torch.ones_like(running_var)
            beta = norm.bias if norm.bias is not None else torch.zeros_like(running_var)
            scale = gamma * torch.rsqrt(running_var + norm.eps)
            bias = conv.bias if conv.bias is not None else torch.zeros_like(scale)
            conv.weight.mul_(scale.reshape(-1, 1, 1, 1))
            conv.bias = torch.nn.Parameter(beta + (bias - running_mean) * scale,
                                           requires_grad=False)
        setattr(parent, norm_name, torch.nn.Identity())
        folded += 1
    return folded


@functools.lru_cache(maxsize=None)
def _winograd_conv2d_type() -> type:
    import torch

    class WinogradConv2d(torch.nn.Conv2d):
        """
        A 3x3, stride-1 ``Conv2d`` run by NNPACK's Winograd kernels where it can be.

        Winograd F(6x6, 3x3) needs about a fifth of the multiplications of a direct
        convolution; on a 2-core AVX2 CPU that makes the FPN and RPN convolutions on the
        stride-4 map 3-4x faster than oneDNN's. Float32 CPU inference only: anything else
        (CUDA, half precision, autograd, an empty batch) runs the ordinary convolution.
        """

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            if x.device.type != 'cpu' or x.dtype != torch.float32 or x.dim() != 4 \
                    or x.shape[0] == 0 or self.weight.dtype != torch.float32 \
                    or isinstance(self.padding, str) \
                    or (torch.is_grad_enabled()
                        and (x.requires_grad or self.weight.requires_grad)):
                return super().forward(x)
            return torch._nnpack_spatial_convolution(x.contiguous(), self.weight,
                                                     self.bias, list(self.padding))

    return WinogradConv2d


def winograd_available() -> bool:
    """Whether this torch build has working NNPACK (Winograd) CPU convolutions."""
    import torch
    try:
        # Also initialises NNPACK, which its convolutions need first.
        return bool(torch._nnpack_available())
    except (AttributeError, RuntimeError):
        return False


def use_winograd_convs(model: torch.nn.Module) -> int:
    """
    Swap every 3x3, stride-1, ungrouped ``Conv2d`` of ``model`` for a Winograd one.

    The new modules share the old parameters; outputs agree to float rounding (relative
    error ~1e-5). Returns the number of convolutions swapped, 0 where NNPACK is missing.
    """
    import torch
    if not winograd_available():
        return 0
    cls = _winograd_conv2d_type()
    swapped = 0
    for parent in list(model.modules()):
        for name, conv in list(parent._modules.items()):
            if type(conv) is not torch.nn.Conv2d or conv.kernel_size != (3, 3) \
                    or conv.stride != (1, 1) or conv.dilation != (1, 1) or conv.groups != 1 \
                    or conv.padding_mode != 'zeros' or isinstance(conv.padding, str):
                continue
            new = cls(conv.in_channels, conv.out_channels, 3, padding=conv.padding,
                      bias=conv.bias is not None, device='meta')
            new.weight = conv.weight
            new.bias = conv.bias
            new.train(conv.training)
            setattr(parent, name, new)
            swapped += 1
    return swapped


def optimize_for_cpu(model: torch.nn.Module) -> dict:
    """
    Prepare a Mask R-CNN for CPU inference, in place: eval mode, folded norms, Winograd.

    Returns ``{'folded_norms': n, 'winograd_convs': m}``. The model is for inference
    only afterwards (its norms are gone).
    """
    model.eval()
    model.requires_grad_(False)
    return {'folded_norms': fold_batchnorm(model),
            'winograd_convs': use_winograd_convs(model)}


# -- inference -------------------------------------------------------------------------

class MaskRCNNPredictor:
    """
    A loaded Mask R-CNN: numpy frame in, :class:`Segmentation` out.

    Built by :func:`build_maskrcnn`. The forward pass runs the model's stages one by one
    (transform, backbone, RPN, box head, mask head) so that classes can be merged before
    the mask head, and masks are pasted with OpenCV only inside each box instead of
    torchvision's full-image float pasting.
    """

    def __init__(self, model: MaskRCNN, *, arch: str, input: str,  # noqa: A002
                 device: torch.device | str,
                 half: bool = False, score_threshold: float = 0.5,
                 nms_threshold: float = 0.5, detections_per_image: int = 50,
                 mask_threshold: float = 0.5, min_mask_area_px: int = 0,
                 fast_paste: bool = True, channels_last: bool = False) -> None:
        import torch
        self.model = model
        self.arch = arch
        self.input = input
        self.device = torch.device(device)
        self.half = bool(half) and self.device.type == 'cuda'
        self.num_classes = int(model.roi_heads.box_predictor.cls_score.out_features)
        self.score_threshold = float(score_threshold)
        self.nms_threshold = float(nms_threshold)
        self.detections_per_image = int(detections_per_image)
        self.mask_threshold = float(mask_threshold)
        self.min_mask_area_px = int(min_mask_area_px)
        self.fast_paste = bool(fast_paste)
        self.channels_last = bool(channels_last)
        rh = model.roi_heads
        rh.score_thresh = self.score_threshold
        rh.nms_thresh = self.nms_threshold
        # Multi-class (COCO) weights: keep more per-class detections for the merge.
        rh.detections_per_img = self.detections_per_image * (
            1 if self.num_classes == 2 else 4)
        if self.channels_last:
            model.to(memory_format=torch.channels_last)
        model.eval()

    def predict(self, rgb: np.ndarray | None = None, depth: np.ndarray | None = None
                ) -> Segmentation:
        """
        Segment one frame.

        Parameters
        ----------
        rgb
            (H, W, 3) uint8 RGB (inputs 'rgb', 'rgbd')
        depth
            (H, W) float32 metres, NaN = invalid (inputs 'depth', 'rgbd')

        Returns
        -------
        Segmentation with masks (N, H, W) bool, scores (N,) float32 best first, boxes
        (N, 4) float32 xyxy pixels of the detector.

        """
        image = encode_input(rgb, depth, self.input)
        return self.predict_image(image)

    def predict_image(self, image: np.ndarray) -> Segmentation:
        """Segment an already encoded ``(C, H, W)`` float32 network input."""
        import torch
        h, w = image.shape[1:]
        with torch.inference_mode(), torch.autocast('cuda', dtype=torch.float16,
                                                    enabled=self.half):
            boxes_t, scores_t, probs_t = self._forward(
                torch.from_numpy(image).to(self.device))
        boxes = boxes_t.float().cpu().numpy()
        scores = scores_t.float().cpu().numpy()
        probs = probs_t.float().cpu().numpy()
        if self.fast_paste:
            masks = paste_masks(probs, boxes, (h, w), threshold=self.mask_threshold)
        else:
            from torchvision.models.detection.roi_heads import paste_masks_in_image
            pasted = paste_masks_in_image(torch.from_numpy(probs)[:, None],
                                          torch.from_numpy(boxes), (h, w))
            masks = pasted[:, 0].numpy() > self.mask_threshold
        keep = masks.reshape(len(masks), h * w).sum(axis=1) >= max(self.min_mask_area_px, 1)
        return Segmentation(masks[keep], scores[keep], boxes[keep])

    def _forward(self, tensor: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        import torch
        import torchvision
        from torchvision.models.detection.roi_heads import maskrcnn_inference
        from torchvision.models.detection.transform import resize_boxes
        model = self.model
        original = tuple(tensor.shape[1:])
        images, _ = model.transform([tensor])
        batch = images.tensors
        if self.channels_last:
            batch = batch.contiguous(memory_format=torch.channels_last)
        features = model.backbone(batch)
        proposals, _ = model.rpn(images, features)
        rh = model.roi_heads
        sizes = images.image_sizes
        feats = rh.box_head(rh.box_roi_pool(features, proposals, sizes))
        logits, regression = rh.box_predictor(feats)
        boxes, scores, labels = rh.postprocess_detections(logits, regression, proposals,
                                                          sizes)
        boxes, scores, labels = boxes[0], scores[0], labels[0]
        if self.num_classes > 2:
            # Merge the foreground classes into "object": class-agnostic NMS keeps the
            # best-scoring class of overlapping detections (= max over class scores).
            keep = torchvision.ops.nms(boxes.float(), scores.float(), self.nms_threshold)
            keep = keep[:self.detections_per_image]
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        if len(boxes):
            mask_feats = rh.mask_head(rh.mask_roi_pool(features, [boxes], sizes))
            probs = maskrcnn_inference(rh.mask_predictor(mask_feats), [labels])[0][:, 0]
        else:
            probs = boxes.new_zeros((0, 28, 28))
        boxes = resize_boxes(boxes, sizes[0], original)
        return boxes, scores, probs


def paste_masks(probs: np.ndarray, boxes: np.ndarray, shape: tuple[int, int], *,
                threshold: float = 0.5, padding: int = 1) -> np.ndarray:
    """
    Paste ``(N, M, M)`` box-relative mask probabilities into ``(N, H, W)`` bool masks.

    Same geometry as torchvision's ``paste_masks_in_image`` (one pixel of zero padding,
    the box expanded to match, bilinear resize), but resized with OpenCV only over each
    box and thresholded there, so no full-size float mask is ever built.
    """
    import cv2
    h, w = shape
    n = len(probs)
    out = np.zeros((n, h, w), bool)
    if n == 0:
        return out
    m = probs.shape[-1]
    scale = (m + 2 * padding) / m
    padded = np.pad(probs.astype(np.float32), ((0, 0), (padding, padding), (padding, padding)))
    for i in range(n):
        x0, y0, x1, y1 = boxes[i]
        cx, cy = (x0 + x1) * 0.5, (y0 + y1) * 0.5
        hw, hh = (x1 - x0) * 0.5 * scale, (y1 - y0) * 0.5 * scale
        bx0, by0 = int(cx - hw), int(cy - hh)
        bx1, by1 = int(cx + hw), int(cy + hh)
        bw, bh = max(bx1 - bx0 + 1, 1), max(by1 - by0 + 1, 1)
        xa, xb = max(bx0, 0), min(bx1 + 1, w)
        ya, yb = max(by0, 0), min(by1 + 1, h)
        if xa >= xb or ya >= yb:
            continue
        resized = cv2.resize(padded[i], (bw, bh), interpolation=cv2.INTER_LINEAR)
        out[i, ya:yb, xa:xb] = resized[ya - by0:yb - by0, xa - bx0:xb - bx0] > threshold
    return out


def build_maskrcnn(weights_path: str | os.PathLike | None, device: str = 'auto', *,
                   arch: str = 'resnet50_fpn', input: str = 'rgb',  # noqa: A002
                   min_size: int = 480,
                   score_threshold: float = 0.5, nms_threshold: float = 0.5,
                   detections_per_image: int = 50, rpn_pre_nms_top_n: int | None = None,
                   rpn_post_nms_top_n: int = 300, mask_threshold: float = 0.5,
                   min_mask_area_px: int = 100, half: bool = True, fast_paste: bool = True,
                   channels_last: bool = False, cpu_kernels: bool = True,
                   seed: int = 0) -> MaskRCNNPredictor:
    """
    Build a Mask R-CNN predictor, loading its weights once.

    Parameters
    ----------
    weights_path
        the trainer's checkpoint or torchvision's COCO checkpoint; None builds
        a randomly initialised model (seeded by ``seed``; for tests and timing only)
    device
        'auto' | 'cpu' | 'cuda'
    arch, input
        must match the weights file, else WeightsError names both
    min_size
        shorter side fed to the network (pixels)
    score_threshold, nms_threshold, detections_per_image
        detection post-processing
    rpn_pre_nms_top_n, rpn_post_nms_top_n
        test-time RPN proposals (per level before
        NMS, in all after it); pre defaults to ``max(post, 500)``. torchvision's
        defaults are 1000 and 1000
    mask_threshold
        mask probability threshold
    min_mask_area_px
        smaller masks are dropped (pixels)
    half
        fp16 autocast on CUDA (ignored on CPU)
    fast_paste
        OpenCV in-box mask pasting (else torchvision's)
    channels_last
        channels-last memory format for the convolutions
    cpu_kernels
        on the CPU, fold the batch norms into the convolutions and run the 3x3
        convolutions with Winograd kernels (:func:`optimize_for_cpu`; same outputs to
        float rounding; ResNet-50-FPN 1.4x faster on 2 cores)
    seed
        torch seed of the random initialisation (when ``weights_path`` is None)

    Raises
    ------
    WeightsError
        Missing, corrupt or mismatching weights.

    """
    import torch
    if arch not in ARCHS:
        raise ValueError(f'arch {arch!r} is not one of {list(ARCHS)}')
    if input not in INPUTS:
        raise ValueError(f'input {input!r} is not one of {list(INPUTS)}')
    dev = resolve_device(device)
    state_dict: dict | None = None
    info: WeightsInfo | None = None
    num_classes = 2
    if weights_path is not None:
        state_dict, info = read_weights(weights_path)
        check_weights(info, arch=arch, input=input)
        num_classes = info.num_classes
    if rpn_pre_nms_top_n is None:
        rpn_pre_nms_top_n = max(rpn_post_nms_top_n, 500)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = create_model(arch, input=input, num_classes=num_classes, min_size=min_size,
                             score_threshold=score_threshold, nms_threshold=nms_threshold,
                             detections_per_image=detections_per_image,
                             rpn_pre_nms_top_n_test=rpn_pre_nms_top_n,
                             rpn_post_nms_top_n_test=rpn_post_nms_top_n)
    if state_dict is not None and info is not None:  # both are read together
        load_state_dict_checked(model, state_dict, path=info.path)
        if num_classes > 2:
            log.info('%s has %d classes; merging its foreground classes into "object"',
                     info.path, num_classes - 1)
    model.to(dev)
    if cpu_kernels and dev.type == 'cpu':
        done = optimize_for_cpu(model)
        log.debug('CPU kernels: %(folded_norms)d norms folded, %(winograd_convs)d '
                  'Winograd convolutions', done)
    return MaskRCNNPredictor(model, arch=arch, input=input, device=dev, half=half,
                             score_threshold=score_threshold, nms_threshold=nms_threshold,
                             detections_per_image=detections_per_image,
                             mask_threshold=mask_threshold,
                             min_mask_area_px=min_mask_area_px, fast_paste=fast_paste,
                             channels_last=channels_last)


# -- the pipeline's segmenter ----------------------------------------------------------

class MaskRCNNSegmenter:
    """The ``maskrcnn`` segmenter: Mask R-CNN, optionally refined by SAM box prompts."""

    name = 'maskrcnn'

    def __init__(self, predictor: MaskRCNNPredictor, *, refiner: SamRefiner | None = None) -> None:
        self.predictor = predictor
        self.refiner = refiner

    def segment(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics, *,
                cell: CellGeometry | None = None) -> Segmentation:
        """
        Segment the objects of one frame.

        Parameters
        ----------
        rgb
            (H, W, 3) uint8, RGB order
        depth
            (H, W) float32, metres, NaN = invalid, aligned to ``rgb``
        intrinsics
            CameraIntrinsics of both images (checked against their size)
        cell
            Calibrated cell geometry; unused (the network needs no prior).

        """
        rgb = np.asarray(rgb)
        depth = np.asarray(depth)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f'rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}')
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f'depth has shape {depth.shape}, rgb {rgb.shape[:2]}')
        if (intrinsics.height, intrinsics.width) != rgb.shape[:2]:
            raise ValueError(f'intrinsics are for {intrinsics.width}x{intrinsics.height} '
                             f'but the images are {rgb.shape[1]}x{rgb.shape[0]}')
        seg = self.predictor.predict(rgb, depth.astype(np.float32, copy=False))
        if self.refiner is not None and len(seg):
            seg = self.refiner.refine(rgb, seg)
        return seg


def build_maskrcnn_segmenter(config: SegmentationConfig) -> MaskRCNNSegmenter:
    """
    Build the ``maskrcnn`` segmenter from the config (loads the weights once).

    ``config.sam.enabled`` adds SAM refinement (its checkpoint is loaded now too).
    """
    mc = config.maskrcnn
    predictor = build_maskrcnn(
        mc.weights, mc.device, arch=mc.arch, input=mc.input, min_size=mc.min_size,
        score_threshold=mc.score_threshold, nms_threshold=mc.nms_threshold,
        detections_per_image=mc.detections_per_image,
        rpn_post_nms_top_n=mc.rpn_post_nms_top_n, mask_threshold=mc.mask_threshold,
        min_mask_area_px=mc.min_mask_area_px, half=mc.half, cpu_kernels=mc.cpu_kernels)
    refiner = None
    if config.sam.enabled:
        from .sam import build_sam_refiner
        refiner = build_sam_refiner(config.sam, device=mc.device)
    return MaskRCNNSegmenter(predictor, refiner=refiner)
