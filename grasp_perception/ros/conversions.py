"""
Conversions between ROS 2 messages and the core's numpy arrays and dataclasses.

Images honour ``step`` (row padding) and ``is_bigendian``; depth follows REP-118
(``16UC1`` millimetres with 0 invalid, ``32FC1`` metres with NaN invalid). Every
conversion is vectorised: a 640x480 frame costs well under a millisecond.
"""
from __future__ import annotations

import struct
from typing import Sequence

import cv2
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped
import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from ..camera import CameraIntrinsics, RigidTransform
from ..types import GraspCandidate, PipelineResult

#: Colour encodings: channels, numpy dtype and the channel order to reach RGB.
COLOR_ENCODINGS = {
    'rgb8': (3, np.uint8, None),
    'bgr8': (3, np.uint8, (2, 1, 0)),
    'rgba8': (4, np.uint8, (0, 1, 2)),
    'bgra8': (4, np.uint8, (2, 1, 0)),
    'mono8': (1, np.uint8, None),
    '8UC3': (3, np.uint8, None),
    '8UC1': (1, np.uint8, None),
}
#: Depth encodings: numpy dtype and metres per unit (REP-118).
DEPTH_ENCODINGS = {
    '16UC1': (np.uint16, 1e-3),
    'mono16': (np.uint16, 1e-3),
    '32FC1': (np.float32, 1.0),
}


def header_stamp_ns(data: bytes) -> int:
    """
    Header stamp (ns) of a serialised message whose first field is ``std_msgs/Header``.

    CDR layout: 4 encapsulation bytes (bit 0 of byte 1 set = little-endian), then
    ``sec`` (int32) and ``nanosec`` (uint32). Reading it avoids deserialising images
    that are only paired and then dropped.
    """
    if len(data) < 12:
        raise ValueError(f'serialised message of {len(data)} bytes has no header')
    sec, nanosec = struct.unpack_from('<iI' if data[1] & 1 else '>iI', data, 4)
    if nanosec >= 1_000_000_000:
        # Echoing it would publish an invalid stamp; a driver bug, not a time.
        raise ValueError(f'header stamp nanosec={nanosec} is not below 1e9')
    return sec * 1_000_000_000 + nanosec


def with_header_stamp(data: bytes, stamp_ns: int) -> bytes:
    """Return a copy of a serialised header-first message stamped ``stamp_ns``."""
    if len(data) < 12:
        raise ValueError(f'serialised message of {len(data)} bytes has no header')
    if stamp_ns < 0:
        raise ValueError(f'stamp_ns={stamp_ns} must be >= 0')
    buf = bytearray(data)
    struct.pack_into('<iI' if data[1] & 1 else '>iI', buf, 4, stamp_ns // 1_000_000_000,
                     stamp_ns % 1_000_000_000)
    return bytes(buf)


def quoted(text: str, limit: int = 40) -> str:
    """``repr`` of an input string, cut to ``limit`` characters (it may be anything)."""
    text = str(text)
    if len(text) <= limit:
        return repr(text)
    return repr(text[:limit]) + f'... ({len(text)} chars)'


def image_array(msg: Image, dtype: type, channels: int) -> np.ndarray:
    """
    View the pixels of ``msg`` as an ``(H, W)`` or ``(H, W, C)`` array, honouring ``step``.

    Parameters
    ----------
    msg : sensor_msgs/Image
        The image message.
    dtype : type
        Numpy dtype of one channel (byte order is taken from ``msg.is_bigendian``).
    channels : int
        Channels per pixel.

    Returns
    -------
    numpy.ndarray
        Native-endian pixels (a copy when the message is big-endian or padded).
        Raises ValueError naming the size, step or data length that is inconsistent.

    """
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ValueError(f'image {quoted(msg.encoding)} has size {width}x{height}')
    item = np.dtype(dtype).newbyteorder('>' if msg.is_bigendian else '<')
    row_bytes = width * channels * item.itemsize
    if step < row_bytes:
        raise ValueError(
            f'image {quoted(msg.encoding)} {width}x{height} has step {step} < {row_bytes} bytes '
            'per row')
    data = np.frombuffer(msg.data, dtype=np.uint8)
    # The last row needs no padding after it.
    needed = step * (height - 1) + row_bytes
    if data.size < needed:
        raise ValueError(
            f'image {quoted(msg.encoding)} {width}x{height} step {step} needs {needed} bytes, '
            f'data has {data.size}')
    rows = np.lib.stride_tricks.as_strided(data, shape=(height, row_bytes),
                                           strides=(step, 1), writeable=False)
    if step != row_bytes:
        rows = np.ascontiguousarray(rows)
    shape = (height, width) if channels == 1 else (height, width, channels)
    out = rows.reshape(-1).view(item).reshape(shape)
    if not item.isnative:
        out = out.astype(item.newbyteorder('='))
    return out


def image_to_rgb(msg: Image) -> np.ndarray:
    """
    Convert a colour image message to ``(H, W, 3) uint8`` in RGB order.

    Accepts rgb8, bgr8, rgba8, bgra8, mono8 (grey is repeated in the three channels);
    anything else raises ValueError naming the encoding.
    """
    spec = COLOR_ENCODINGS.get(msg.encoding)
    if spec is None:
        raise ValueError(
            f'unsupported colour encoding {quoted(msg.encoding)} (expected one of '
            f'{", ".join(COLOR_ENCODINGS)})')
    channels, dtype, order = spec
    arr = image_array(msg, dtype, channels)
    if channels == 1:
        return np.repeat(arr[:, :, None], 3, axis=2)
    if order is not None:
        arr = arr[:, :, list(order)]
    return np.ascontiguousarray(arr[:, :, :3])


def image_to_depth(msg: Image) -> np.ndarray:
    """
    Convert a depth image message to ``(H, W) float32`` metres, NaN invalid.

    ``16UC1``/``mono16`` are millimetres with 0 invalid; ``32FC1`` is metres with
    NaN, inf and values <= 0 invalid (REP-118). Other encodings raise ValueError.
    """
    spec = DEPTH_ENCODINGS.get(msg.encoding)
    if spec is None:
        raise ValueError(
            f'unsupported depth encoding {quoted(msg.encoding)} (expected one of '
            f'{", ".join(DEPTH_ENCODINGS)})')
    dtype, scale = spec
    raw = image_array(msg, dtype, 1)
    if raw.dtype == np.uint16:
        depth = raw.astype(np.float32) * np.float32(scale)
        depth[raw == 0] = np.nan
        return depth
    depth = np.array(raw, dtype=np.float32)
    with np.errstate(invalid='ignore'):
        depth[~(depth > 0) | ~np.isfinite(depth)] = np.nan
    return depth


def rgb_to_image(rgb: np.ndarray, header: Header | None = None, *,
                 encoding: str = 'rgb8') -> Image:
    """Build an Image message from ``(H, W, 3) uint8`` RGB (``encoding`` rgb8 or bgr8)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f'rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}')
    if encoding == 'bgr8':
        rgb = rgb[:, :, ::-1]
    elif encoding != 'rgb8':
        raise ValueError(f'encoding must be rgb8 or bgr8, got {encoding!r}')
    msg = Image(header=header or Header(), height=rgb.shape[0], width=rgb.shape[1],
                encoding=encoding, is_bigendian=0, step=rgb.shape[1] * 3)
    msg.data = np.ascontiguousarray(rgb).tobytes()
    return msg


def depth_to_image(depth: np.ndarray, header: Header | None = None, *,
                   encoding: str = '16UC1') -> Image:
    """Build a depth Image from ``(H, W) float32`` metres (NaN invalid), as 16UC1 or 32FC1."""
    depth = np.asarray(depth)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f'depth must be (H, W) float metres, got {depth.dtype} {depth.shape}')
    if encoding == '16UC1':
        mm = np.rint(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * 1000.0)
        mm[(mm < 0) | (mm > 65535)] = 0
        data, step = mm.astype('<u2'), depth.shape[1] * 2
    elif encoding == '32FC1':
        data, step = depth.astype('<f4'), depth.shape[1] * 4
    else:
        raise ValueError(f'encoding must be 16UC1 or 32FC1, got {encoding!r}')
    msg = Image(header=header or Header(), height=depth.shape[0], width=depth.shape[1],
                encoding=encoding, is_bigendian=0, step=step)
    msg.data = np.ascontiguousarray(data).tobytes()
    return msg


def camera_info_to_intrinsics(msg: CameraInfo) -> CameraIntrinsics:
    """
    Pinhole intrinsics from ``CameraInfo.k``, ``width`` and ``height``.

    The images are assumed rectified/aligned (realsense-ros' colour and aligned depth);
    distortion is ignored. A zero or non-finite K, or a zero size, raises ValueError.
    """
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.size != 9 or not np.all(np.isfinite(k)) or not np.any(k):
        raise ValueError(f'camera_info K is invalid: {k.tolist()}')
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        raise ValueError(f'camera_info size is {msg.width}x{msg.height}')
    return CameraIntrinsics.from_matrix(k, int(msg.width), int(msg.height))


def intrinsics_to_camera_info(intrinsics: CameraIntrinsics,
                              header: Header | None = None) -> CameraInfo:
    """Build the CameraInfo of a distortion-free pinhole camera (plumb_bob, zero D)."""
    k = intrinsics.matrix
    p = np.zeros((3, 4))
    p[:, :3] = k
    return CameraInfo(header=header or Header(), width=int(intrinsics.width),
                      height=int(intrinsics.height), distortion_model='plumb_bob',
                      d=[0.0] * 5, k=k.reshape(-1).tolist(), r=np.eye(3).reshape(-1).tolist(),
                      p=p.reshape(-1).tolist())


def transform_to_pose(transform: RigidTransform) -> Pose:
    """Pose message of a grasp-to-frame transform (position and quaternion x, y, z, w)."""
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (
        float(v) for v in transform.translation)
    q = transform.quaternion
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(v) for v in q)
    return pose


def candidate_pose(candidate: GraspCandidate, *, target: str) -> RigidTransform:
    """Return the candidate's grasp pose in the base (``target='base'``) or camera frame."""
    if target not in ('base', 'camera'):
        raise ValueError(f"target must be 'base' or 'camera', got {target!r}")
    pose = candidate.pose_base if target == 'base' else candidate.pose_camera
    if pose is None:
        raise ValueError(f'candidate {candidate.instance} has no {target} pose')
    return pose


def pose_stamped(candidate: GraspCandidate, header: Header, *, target: str) -> PoseStamped:
    """Build the PoseStamped of one candidate; ``header`` gives stamp and target frame."""
    return PoseStamped(header=header, pose=transform_to_pose(
        candidate_pose(candidate, target=target)))


def pose_array(candidates: Sequence[GraspCandidate], header: Header, *,
               target: str) -> PoseArray:
    """Build the PoseArray of the candidates in their given (ranked) order."""
    return PoseArray(header=header, poses=[
        transform_to_pose(candidate_pose(c, target=target)) for c in candidates])


def markers(candidates: Sequence[GraspCandidate], header: Header, *, target: str,
            namespace: str = 'grasps', arrow_length_m: float = 0.06) -> MarkerArray:
    """
    Approach arrows and rank labels for RViz/Foxglove.

    The first marker deletes the previous frame's markers. Each arrow ends on the
    grasp point and points along the approach axis (+Z of the grasp pose); the best
    grasp is green, the others shade to red; the label shows the rank (1 = best).
    """
    out = MarkerArray()
    out.markers.append(Marker(header=header, ns=namespace, action=Marker.DELETEALL))
    n = len(candidates)
    for rank, cand in enumerate(candidates):
        pose = candidate_pose(cand, target=target)
        tip = pose.translation
        tail = tip - arrow_length_m * pose.rotation[:, 2]
        shade = rank / max(n - 1, 1)
        color = ColorRGBA(r=float(shade), g=float(1.0 - 0.7 * shade), b=0.1, a=1.0)
        arrow = Marker(header=header, ns=namespace, id=2 * rank, type=Marker.ARROW,
                       action=Marker.ADD, color=color)
        arrow.pose.orientation.w = 1.0
        arrow.points = [Point(x=float(tail[0]), y=float(tail[1]), z=float(tail[2])),
                        Point(x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))]
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.004, 0.008, 0.012
        label = Marker(header=header, ns=namespace, id=2 * rank + 1,
                       type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, text=str(rank + 1),
                       color=ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0))
        label.pose.position.x, label.pose.position.y, label.pose.position.z = (
            float(v) for v in tail)
        label.pose.orientation.w = 1.0
        label.scale.z = 0.02
        out.markers.extend([arrow, label])
    return out


_PALETTE = np.array([[230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200],
                     [245, 130, 48], [145, 30, 180], [70, 240, 240], [240, 50, 230],
                     [210, 245, 60], [250, 190, 212], [0, 128, 128], [220, 190, 255]],
                    dtype=np.float32)


def overlay(rgb: np.ndarray, result: PipelineResult, *, alpha: float = 0.45) -> np.ndarray:
    """
    Debug overlay: tinted masks, rejected points (red x), accepted grasps with rank.

    Parameters
    ----------
    rgb : (H, W, 3) uint8
        The colour image, RGB.
    result : PipelineResult
        The frame's result.
    alpha : float
        Opacity of the mask tint.

    Returns
    -------
    numpy.ndarray
        (H, W, 3) uint8, RGB.

    """
    out = rgb.astype(np.float32)
    masks = result.segmentation.masks
    if len(masks) and masks.shape[1:] == rgb.shape[:2]:
        # Label image: the last mask wins where masks overlap.
        labels = np.zeros(rgb.shape[:2], np.int32)
        for i, m in enumerate(masks):
            labels[m] = i + 1
        fg = labels > 0
        colors = _PALETTE[(labels[fg] - 1) % len(_PALETTE)]
        out[fg] = (1.0 - alpha) * out[fg] + alpha * colors
    out = np.clip(out, 0, 255).astype(np.uint8)
    for cand in result.rejected:
        if np.all(np.isfinite(cand.pixel)):
            u, v = (int(round(x)) for x in cand.pixel[:2])
            cv2.drawMarker(out, (u, v), (255, 0, 0), cv2.MARKER_TILTED_CROSS, 10, 2)
    for rank, cand in enumerate(result.accepted):
        u, v = (int(round(x)) for x in cand.pixel[:2])
        cv2.circle(out, (u, v), 6, (0, 255, 0) if rank == 0 else (255, 255, 0), 2)
        cv2.putText(out, str(rank + 1), (u + 8, v - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 255, 255), 2, cv2.LINE_AA)
    return out
