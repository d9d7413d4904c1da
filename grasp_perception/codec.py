"""
One codec of the ROS messages, for the node (rclpy) and the bag tools (rosbags); ROS-free.

rclpy's message classes and the rosbags type store's dataclasses have the same field
names, so decoding only reads fields (image ``data`` may be bytes, ``array.array`` or
a numpy uint8 array) and :class:`MessageCodec` builds messages through a
:class:`MessageFactory` of either kind. Images honour ``step`` (row padding) and
``is_bigendian``; depth follows REP-118 (``16UC1`` millimetres with 0 invalid,
``32FC1`` metres with NaN invalid). The grasp JSON and the target frame are the same
for the node's service and ``process``. Every conversion is vectorised: a 640x480
frame costs well under a millisecond.
"""
from __future__ import annotations

import struct
from typing import Any, Protocol, Sequence

import numpy as np

from .camera import CameraIntrinsics, check_depth, depth_from_millimetres
from .camera import depth_to_millimetres, RigidTransform
from .config import FramesConfig
from .types import GraspCandidate, RejectReason

#: Encoding: numpy dtype of a channel, channels.
ENCODINGS: dict[str, tuple[str, int]] = {
    'rgb8': ('u1', 3), 'bgr8': ('u1', 3), 'rgba8': ('u1', 4), 'bgra8': ('u1', 4),
    'mono8': ('u1', 1), '8UC1': ('u1', 1), '8UC3': ('u1', 3),
    'mono16': ('u2', 1), '16UC1': ('u2', 1), '16UC3': ('u2', 3),
    '32FC1': ('f4', 1), '32FC3': ('f4', 3),
}
#: Colour encodings and the channel order that reaches RGB (None: grey).
COLOR_ENCODINGS: dict[str, tuple[int, int, int] | None] = {
    'rgb8': (0, 1, 2), 'bgr8': (2, 1, 0), 'rgba8': (0, 1, 2), 'bgra8': (2, 1, 0),
    'mono8': None, '8UC3': (0, 1, 2), '8UC1': None,
}
#: Depth encodings (REP-118): millimetres, or metres for 32FC1.
DEPTH_ENCODINGS = ('16UC1', 'mono16', '32FC1')
ARROW_LENGTH_M = 0.06


def quoted(text: str, limit: int = 40) -> str:
    """``repr`` of an input string, cut to ``limit`` characters (it may be anything)."""
    text = str(text)
    if len(text) <= limit:
        return repr(text)
    return repr(text[:limit]) + f'... ({len(text)} chars)'


# -- stamps -----------------------------------------------------------------------------

def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (``sec``, ``nanosec``)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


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


# -- decoding ---------------------------------------------------------------------------

def image_pixels(msg: Any) -> np.ndarray:
    """
    Pixels of a ``sensor_msgs/Image`` as a native-endian array, honouring ``step``.

    Returns ``(H, W)`` for one channel, ``(H, W, C)`` otherwise, channels in the
    message's order. Raises ValueError naming the encoding, size, step or data length
    that is wrong; the last row needs no padding after it.
    """
    spec = ENCODINGS.get(msg.encoding)
    if spec is None:
        raise ValueError(f'unsupported image encoding {quoted(msg.encoding)} (expected one '
                         f'of {", ".join(ENCODINGS)})')
    dtype, channels = spec
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    name = quoted(msg.encoding)
    if height <= 0 or width <= 0:
        raise ValueError(f'image {name} has size {width}x{height}')
    item = np.dtype(dtype).newbyteorder('>' if msg.is_bigendian else '<')
    row_bytes = width * channels * item.itemsize
    if step < row_bytes:
        raise ValueError(
            f'image {name} {width}x{height} has step {step} < {row_bytes} bytes per row')
    data = msg.data
    data = (np.asarray(data, np.uint8).reshape(-1) if isinstance(data, np.ndarray)
            else np.frombuffer(data, dtype=np.uint8))
    needed = step * (height - 1) + row_bytes
    if data.size < needed:
        raise ValueError(f'image {name} {width}x{height} step {step} needs {needed} bytes, '
                         f'data has {data.size} bytes')
    rows = np.lib.stride_tricks.as_strided(data, shape=(height, row_bytes),
                                           strides=(step, 1), writeable=False)
    if step != row_bytes:
        rows = np.ascontiguousarray(rows)
    shape = (height, width) if channels == 1 else (height, width, channels)
    out = rows.reshape(-1).view(item).reshape(shape)
    return out if item.isnative else out.astype(item.newbyteorder('='))


def image_to_rgb(msg: Any) -> np.ndarray:
    """
    Convert a colour image message to ``(H, W, 3) uint8`` in RGB order.

    Accepts rgb8, bgr8, rgba8, bgra8, 8UC3, mono8 and 8UC1 (grey is repeated in the
    three channels); anything else raises ValueError naming the encoding.
    """
    if msg.encoding not in COLOR_ENCODINGS:
        raise ValueError(f'unsupported colour encoding {quoted(msg.encoding)} (expected one '
                         f'of {", ".join(COLOR_ENCODINGS)})')
    order = COLOR_ENCODINGS[msg.encoding]
    pixels = image_pixels(msg)
    if order is None:
        return np.repeat(pixels[:, :, None], 3, axis=2)
    # Slices, not a fancy index: that copies channel by channel (2.4 ms vs 0.2 ms).
    rgb = pixels[:, :, :3] if order == (0, 1, 2) else pixels[:, :, 2::-1]
    return np.ascontiguousarray(rgb)


def image_to_depth(msg: Any) -> np.ndarray:
    """
    Convert a depth image message to ``(H, W) float32`` metres, NaN invalid.

    ``16UC1``/``mono16`` are millimetres with 0 invalid; ``32FC1`` is metres with
    NaN, inf and values <= 0 invalid (REP-118). Other encodings raise ValueError.
    """
    if msg.encoding not in DEPTH_ENCODINGS:
        raise ValueError(f'unsupported depth encoding {quoted(msg.encoding)} (expected one '
                         f'of {", ".join(DEPTH_ENCODINGS)})')
    pixels = image_pixels(msg)
    return check_depth(pixels) if msg.encoding == '32FC1' else depth_from_millimetres(pixels)


def camera_info_to_intrinsics(msg: Any) -> CameraIntrinsics:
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


class FrameError(ValueError):
    """A frame that cannot be processed; ``reason`` is its category, the message the detail."""

    def __init__(self, reason: str, message: str) -> None:
        """Keep the category."""
        super().__init__(message)
        self.reason = reason


def decode_frame(color: Any, depth: Any, info: Any | None, *, info_source: str = 'camera_info'
                 ) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
    """
    Decode a colour/depth pair and its camera_info as the node does: ``(rgb, depth, K)``.

    Raises FrameError with a ``reason`` of ``no camera_info`` (``info`` is None),
    ``bad colour image``, ``bad depth image``, ``size mismatch``, ``bad camera_info``
    (its errors name ``info_source``) or ``no valid depth``.
    """
    if info is None:
        raise FrameError('no camera_info', f'no camera_info received on {info_source}')
    try:
        rgb = image_to_rgb(color)
    except ValueError as exc:
        raise FrameError('bad colour image', str(exc)) from None
    try:
        metres = image_to_depth(depth)
    except ValueError as exc:
        raise FrameError('bad depth image', str(exc)) from None
    if rgb.shape[:2] != metres.shape:
        raise FrameError('size mismatch', f'colour image is {rgb.shape[1]}x{rgb.shape[0]} but '
                         f'depth is {metres.shape[1]}x{metres.shape[0]}')
    try:
        intrinsics = camera_info_to_intrinsics(info)
    except ValueError as exc:
        raise FrameError('bad camera_info', f'{info_source}: {exc}') from None
    if intrinsics.shape != metres.shape:
        raise FrameError('size mismatch', f'camera_info is {intrinsics.width}x'
                         f'{intrinsics.height} but the images are {metres.shape[1]}x'
                         f'{metres.shape[0]}')
    if not np.isfinite(metres).any():
        # The encoding is a known one by now: no need to quote it.
        raise FrameError('no valid depth', f'depth image ({depth.encoding}) has no valid '
                         'pixel (all zero or NaN)')
    return rgb, metres, intrinsics


# -- grasps -----------------------------------------------------------------------------

def resolve_target(frames: FramesConfig, camera_frame: str) -> tuple[str, str]:
    """
    Return ``('base' | 'camera', frame_id)``: where the grasps of a ``camera_frame`` image go.

    An empty ``frames.target_frame`` (or the camera frame itself) means the camera
    frame; any other value is ``frames.base_frame`` (the config allows no other).
    """
    if not frames.target_frame or frames.target_frame == camera_frame:
        return 'camera', camera_frame
    return 'base', frames.target_frame


def candidate_pose(candidate: GraspCandidate, *, target: str) -> RigidTransform:
    """Return the candidate's grasp pose in the base (``target='base'``) or camera frame."""
    if target not in ('base', 'camera'):
        raise ValueError(f"target must be 'base' or 'camera', got {target!r}")
    pose = candidate.pose_base if target == 'base' else candidate.pose_camera
    if pose is None:
        raise ValueError(f'candidate {candidate.instance} has no {target} pose')
    return pose


def _floats(values: Any) -> list[float]:
    return [float(v) for v in values]


def grasp_json(candidate: GraspCandidate, *, target: str) -> dict:
    """
    JSON of an accepted grasp: its pose in ``target`` ('base' or 'camera') and more.

    ``position`` (m) and ``quaternion`` [x, y, z, w] in the target frame,
    ``rank_height_m`` (the ranking height in the base frame), ``position_camera``,
    ``normal_camera`` and ``pixel`` [u, v].
    """
    pose = candidate_pose(candidate, target=target)
    return {'position': _floats(pose.translation), 'quaternion': _floats(pose.quaternion),
            'rank_height_m': float(candidate.rank_height_m),
            'position_camera': _floats(candidate.position_camera),
            'normal_camera': _floats(candidate.normal_camera),
            'pixel': _floats(candidate.pixel)}


def rejection_json(candidate: GraspCandidate) -> dict:
    """JSON of a rejected candidate: ``pixel`` [u, v] (None if unknown), ``reason``, ``detail``."""
    return {'pixel': [float(v) if np.isfinite(v) else None for v in candidate.pixel],
            'reason': rejection_reason(candidate).value, 'detail': candidate.detail}


def rejection_reason(candidate: GraspCandidate) -> RejectReason:
    """Return the reason of a rejected candidate (ValueError for an accepted one)."""
    if candidate.reason is None:
        raise ValueError(f'candidate {candidate.instance} was accepted: it has no '
                         'rejection reason')
    return candidate.reason


# -- encoding ---------------------------------------------------------------------------

class MessageFactory(Protocol):
    """Builds the messages of one library (rclpy or rosbags) by ``pkg/msg/Name``."""

    def message_class(self, msgtype: str) -> type[Any]:
        """Return the class of ``msgtype`` (for its constants)."""

    def __call__(self, msgtype: str, **fields: Any) -> Any:
        """Build a ``msgtype`` with ``fields``, the others zero or empty."""


class MessageCodec:
    """
    Builds messages through ``make``: headers, images, camera_info, poses and markers.

    Numeric arrays are given as lists and image data as bytes, which both libraries'
    factories accept.
    """

    def __init__(self, make: MessageFactory) -> None:
        """Build with ``make``."""
        self.make = make

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        """Build a ``std_msgs/Header`` stamped ``stamp_ns`` in ``frame_id``."""
        stamp_ns = int(stamp_ns)
        if stamp_ns < 0:
            raise ValueError(f'stamp_ns={stamp_ns} must be >= 0')
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self.make('std_msgs/msg/Header', frame_id=str(frame_id), stamp=self.make(
            'builtin_interfaces/msg/Time', sec=sec, nanosec=nanosec))

    def image(self, pixels: np.ndarray, encoding: str, header: Any = None) -> Any:
        """Build an unpadded little-endian Image of ``pixels`` (dtype, channels of encoding)."""
        if encoding not in ENCODINGS:
            raise ValueError(f'unsupported image encoding {encoding!r} (expected one of '
                             f'{", ".join(ENCODINGS)})')
        dtype, channels = ENCODINGS[encoding]
        pixels = np.asarray(pixels)
        shape = pixels.shape if pixels.ndim == 3 else pixels.shape + (1,)
        if pixels.ndim not in (2, 3) or shape[2] != channels:
            raise ValueError(f'{encoding} image needs {channels} channel(s), got shape '
                             f'{pixels.shape}')
        if pixels.dtype != np.dtype(dtype):
            raise ValueError(f'{encoding} image needs dtype {np.dtype(dtype)}, got '
                             f'{pixels.dtype}')
        data = np.ascontiguousarray(pixels, dtype=np.dtype(dtype).newbyteorder('<'))
        return self.make('sensor_msgs/msg/Image', header=header or self.header(0, ''),
                         height=shape[0], width=shape[1], encoding=encoding, is_bigendian=0,
                         step=shape[1] * channels * data.itemsize, data=data.tobytes())

    def rgb_to_image(self, rgb: np.ndarray, header: Any = None, *,
                     encoding: str = 'rgb8') -> Any:
        """Build an Image from ``(H, W, 3) uint8`` RGB (``encoding`` rgb8 or bgr8)."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f'rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}')
        if encoding not in ('rgb8', 'bgr8'):
            raise ValueError(f'encoding must be rgb8 or bgr8, got {encoding!r}')
        return self.image(rgb[:, :, ::-1] if encoding == 'bgr8' else rgb, encoding, header)

    def depth_to_image(self, depth: np.ndarray, header: Any = None, *,
                       encoding: str = '16UC1') -> Any:
        """Build a depth Image from ``(H, W)`` float metres (NaN invalid), 16UC1 or 32FC1."""
        depth = np.asarray(depth)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f'depth must be (H, W) float metres, got {depth.dtype} '
                             f'{depth.shape}')
        if encoding == '16UC1':
            return self.image(depth_to_millimetres(depth), encoding, header)
        if encoding == '32FC1':
            return self.image(depth.astype(np.float32), encoding, header)
        raise ValueError(f'encoding must be 16UC1 or 32FC1, got {encoding!r}')

    def intrinsics_to_camera_info(self, intrinsics: CameraIntrinsics, header: Any = None
                                  ) -> Any:
        """Build the CameraInfo of a distortion-free pinhole camera (plumb_bob, zero D)."""
        k = intrinsics.matrix
        p = np.zeros((3, 4))
        p[:, :3] = k
        return self.make('sensor_msgs/msg/CameraInfo', header=header or self.header(0, ''),
                         width=int(intrinsics.width), height=int(intrinsics.height),
                         distortion_model='plumb_bob', d=[0.0] * 5, k=_floats(k.flat),
                         r=_floats(np.eye(3).flat), p=_floats(p.flat))

    def point(self, xyz: Sequence[float] | np.ndarray) -> Any:
        """Build a ``geometry_msgs/Point``."""
        x, y, z = _floats(xyz)
        return self.make('geometry_msgs/msg/Point', x=x, y=y, z=z)

    def pose(self, transform: RigidTransform) -> Any:
        """Pose of a grasp-to-frame transform (position and quaternion x, y, z, w)."""
        x, y, z, w = _floats(transform.quaternion)
        return self.make('geometry_msgs/msg/Pose', position=self.point(transform.translation),
                         orientation=self.make('geometry_msgs/msg/Quaternion', x=x, y=y, z=z,
                                               w=w))

    def pose_stamped(self, candidate: GraspCandidate, header: Any, *, target: str) -> Any:
        """Build the PoseStamped of one candidate; ``header`` gives stamp and target frame."""
        return self.make('geometry_msgs/msg/PoseStamped', header=header,
                         pose=self.pose(candidate_pose(candidate, target=target)))

    def pose_array(self, candidates: Sequence[GraspCandidate], header: Any, *,
                   target: str) -> Any:
        """Build the PoseArray of the candidates in their given (ranked) order."""
        return self.make('geometry_msgs/msg/PoseArray', header=header, poses=[
            self.pose(candidate_pose(c, target=target)) for c in candidates])

    def markers(self, candidates: Sequence[GraspCandidate], header: Any, *, target: str,
                namespace: str = 'grasps', arrow_length_m: float = ARROW_LENGTH_M) -> Any:
        """
        Approach arrows and rank labels for RViz/Foxglove.

        The first marker deletes the previous frame's markers. Each arrow ends on the
        grasp point and points along the approach axis (+Z of the grasp pose); the best
        grasp is green, the others shade to red; the label shows the rank (1 = best).
        """
        marker = self.make.message_class('visualization_msgs/msg/Marker')

        def make_marker(**fields: Any) -> Any:
            return self.make('visualization_msgs/msg/Marker', header=header, ns=namespace,
                             **fields)

        def color(r: float, g: float, b: float) -> Any:
            return self.make('std_msgs/msg/ColorRGBA', r=float(r), g=float(g), b=float(b),
                             a=1.0)

        def scale(x: float, y: float, z: float) -> Any:
            return self.make('geometry_msgs/msg/Vector3', x=x, y=y, z=z)

        def at(xyz: Sequence[float] | np.ndarray) -> Any:  # unrotated: the marker's own frame
            return self.make('geometry_msgs/msg/Pose', position=self.point(xyz),
                             orientation=self.make('geometry_msgs/msg/Quaternion', w=1.0))

        out = [make_marker(action=marker.DELETEALL, pose=at((0.0, 0.0, 0.0)))]
        for rank, cand in enumerate(candidates):
            pose = candidate_pose(cand, target=target)
            tip = pose.translation
            tail = tip - arrow_length_m * pose.rotation[:, 2]
            shade = rank / max(len(candidates) - 1, 1)
            out.append(make_marker(
                id=2 * rank, type=marker.ARROW, action=marker.ADD, pose=at((0.0, 0.0, 0.0)),
                points=[self.point(tail), self.point(tip)], scale=scale(0.004, 0.008, 0.012),
                color=color(shade, 1.0 - 0.7 * shade, 0.1)))
            out.append(make_marker(
                id=2 * rank + 1, type=marker.TEXT_VIEW_FACING, action=marker.ADD,
                text=str(rank + 1), pose=at(tail),
                scale=scale(0.0, 0.0, 0.02), color=color(1.0, 1.0, 1.0)))
        return self.make('visualization_msgs/msg/MarkerArray', markers=out)
