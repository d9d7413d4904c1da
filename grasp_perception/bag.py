"""
rosbag2 reading and writing of RGB-D frames with ``rosbags`` (no rclpy needed).

Writing: :func:`write_rgbd_bag` stores colour (``rgb8``), aligned depth (``16UC1``
millimetres, 0 = invalid, REP-118) and ``camera_info`` with one shared header per
frame, plus the optional synthetic ground truth on ``/ground_truth/*``.

Reading: :func:`read_rgbd_frames` yields :class:`BagFrame` objects of colour and
depth synchronised by header stamp (exact, or nearest within a slop), with the
latest camera_info and any ground truth recorded at that stamp. Both ``mcap`` and
``sqlite3`` storage are read.

The image helpers (:func:`image_to_numpy`, :func:`numpy_to_image`, ...) work on the
message dataclasses of the rosbags type store, not on rclpy messages.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import lru_cache
import json
from pathlib import Path
import shutil
from typing import Any, Iterable, Iterator
import warnings

from grasp_perception.camera import CameraIntrinsics, check_depth, depth_from_millimetres
from grasp_perception.camera import depth_to_millimetres
import numpy as np

IMAGE_TYPE = 'sensor_msgs/msg/Image'
INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
STRING_TYPE = 'std_msgs/msg/String'
DEFAULT_COLOR_TOPIC = '/camera/color/image_raw'
DEFAULT_DEPTH_TOPIC = '/camera/aligned_depth_to_color/image_raw'
DEFAULT_INFO_TOPIC = '/camera/color/camera_info'
DEFAULT_FRAME_ID = 'camera_color_optical_frame'
GT_SCENE_TOPIC = '/ground_truth/scene'
GT_INSTANCES_TOPIC = '/ground_truth/instances'
GT_DEPTH_TOPIC = '/ground_truth/depth'
GT_NORMALS_TOPIC = '/ground_truth/normals'
GT_PREFIX = '/ground_truth/'

# encoding -> (numpy dtype, channels)
ENCODINGS: dict[str, tuple[str, int]] = {
    'rgb8': ('u1', 3), 'bgr8': ('u1', 3), 'rgba8': ('u1', 4), 'bgra8': ('u1', 4),
    'mono8': ('u1', 1), '8UC1': ('u1', 1), '8UC3': ('u1', 3),
    'mono16': ('u2', 1), '16UC1': ('u2', 1), '16UC3': ('u2', 3),
    '32FC1': ('f4', 1), '32FC3': ('f4', 3),
}
COLOR_ENCODINGS = ('rgb8', 'bgr8', 'mono8', 'rgba8', 'bgra8')
DEPTH_ENCODINGS = ('16UC1', 'mono16', '32FC1')


@dataclass
class BagFrame:
    """
    One synchronised RGB-D frame of a bag.

    Attributes
    ----------
    stamp_ns : int
        Header stamp of the colour image (nanoseconds).
    rgb : (H, W, 3) uint8, RGB order
    depth : (H, W) float32, metres, NaN = invalid; aligned to the colour image
    intrinsics : CameraIntrinsics
        Of the colour image (from camera_info).
    frame_id : str
        Camera optical frame of the colour header.
    ground_truth : dict, optional
        JSON-able scene ground truth (``Scene.ground_truth()`` of the synthetic bins).
    gt_instances : (H, W) uint16, optional
        Instance ids of the visible pixels, 0 = bin/background.
    gt_depth : (H, W) float32, optional
        Noise-free depth in metres, NaN where no surface.
    gt_normals : (H, W, 3) float32, optional
        Camera-frame unit surface normals pointing towards the camera, NaN where none.

    """

    stamp_ns: int
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    frame_id: str = DEFAULT_FRAME_ID
    ground_truth: dict | None = None
    gt_instances: np.ndarray | None = None
    gt_depth: np.ndarray | None = None
    gt_normals: np.ndarray | None = None

    @property
    def stamp(self) -> float:
        """Stamp in seconds."""
        return self.stamp_ns * 1e-9


@lru_cache(maxsize=1)
def typestore() -> Any:
    """Return the rosbags type store of ROS 2 Jazzy messages (cached)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


# -- message <-> numpy --------------------------------------------------------------

def make_header(stamp_ns: int, frame_id: str) -> Any:
    """Build a ``std_msgs/Header`` dataclass with the given stamp (ns) and frame."""
    types = typestore().types
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f'stamp_ns must be >= 0, got {stamp_ns}')
    time = types['builtin_interfaces/msg/Time'](sec=stamp_ns // 1_000_000_000,
                                                nanosec=stamp_ns % 1_000_000_000)
    return types['std_msgs/msg/Header'](stamp=time, frame_id=str(frame_id))


def stamp_to_ns(stamp: Any) -> int:
    """Return the nanoseconds of a ``builtin_interfaces/Time`` dataclass."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def numpy_to_image(array: np.ndarray, encoding: str, *, stamp_ns: int = 0,
                   frame_id: str = DEFAULT_FRAME_ID) -> Any:
    """
    Build a rosbags ``sensor_msgs/Image`` of ``array``, little-endian, rows unpadded.

    Parameters
    ----------
    array
        (H, W) or (H, W, C) array whose dtype and channels fit ``encoding``
    encoding : str
        One of :data:`ENCODINGS` (e.g. ``rgb8``, ``16UC1``, ``32FC1``).
    stamp_ns : int
        Header stamp, nanoseconds.
    frame_id : str
        Header frame.

    """
    if encoding not in ENCODINGS:
        raise ValueError(f'unsupported image encoding {encoding!r}; known: {sorted(ENCODINGS)}')
    dtype, channels = ENCODINGS[encoding]
    array = np.asarray(array)
    shape = array.shape if array.ndim == 3 else array.shape + (1,)
    if array.ndim not in (2, 3) or shape[2] != channels:
        raise ValueError(f'{encoding} image needs {channels} channel(s), got shape {array.shape}')
    if array.dtype != np.dtype(dtype):
        raise ValueError(f'{encoding} image needs dtype {np.dtype(dtype)}, got {array.dtype}')
    height, width = shape[:2]
    data = np.ascontiguousarray(array.astype(np.dtype(dtype).newbyteorder('<'), copy=False))
    return typestore().types[IMAGE_TYPE](
        header=make_header(stamp_ns, frame_id), height=int(height), width=int(width),
        encoding=encoding, is_bigendian=0, step=int(width * channels * data.itemsize),
        data=data.view(np.uint8).reshape(-1))


def image_to_numpy(msg: Any) -> np.ndarray:
    """
    Return the pixels of a rosbags ``sensor_msgs/Image`` as a native-endian array.

    Honours ``step`` (row padding) and ``is_bigendian``. Returns (H, W) for one
    channel, (H, W, C) otherwise, channels in the message's order (no colour swap).
    """
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise ValueError(f'unsupported image encoding {encoding!r}; known: {sorted(ENCODINGS)}')
    dtype, channels = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    row_bytes = width * channels * itemsize
    if height <= 0 or width <= 0:
        raise ValueError(f'image has size {width}x{height}')
    if step < row_bytes:
        raise ValueError(f'image step {step} is below width*channels*itemsize = {row_bytes}')
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if data.size < step * (height - 1) + row_bytes:
        raise ValueError(
            f'image data has {data.size} bytes, {encoding} {width}x{height} with step {step} '
            f'needs {step * (height - 1) + row_bytes}')
    if data.size < step * height:
        # The last row's padding may be missing; pad to reshape.
        data = np.concatenate([data, np.zeros(step * height - data.size, np.uint8)])
    rows = data[:step * height].reshape(height, step)[:, :row_bytes]
    order = '>' if msg.is_bigendian else '<'
    pixels = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order))
    pixels = pixels.astype(np.dtype(dtype), copy=False).reshape(height, width, channels)
    return pixels[:, :, 0] if channels == 1 else pixels


def color_from_image(msg: Any) -> np.ndarray:
    """Return (H, W, 3) uint8 RGB of an ``rgb8``/``bgr8``/``mono8``/``rgba8``/``bgra8`` image."""
    encoding = str(msg.encoding)
    if encoding not in COLOR_ENCODINGS:
        raise ValueError(f'colour image encoding {encoding!r} is not one of {COLOR_ENCODINGS}')
    pixels = image_to_numpy(msg)
    if encoding == 'mono8':
        return np.repeat(pixels[:, :, None], 3, axis=2)
    if encoding.startswith('bgr'):
        pixels = pixels[:, :, 2::-1]
    return np.ascontiguousarray(pixels[:, :, :3])


def depth_from_image(msg: Any) -> np.ndarray:
    """Return (H, W) float32 metres, NaN invalid, of a ``16UC1``/``mono16`` or ``32FC1`` image."""
    encoding = str(msg.encoding)
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f'depth image encoding {encoding!r} is not one of {DEPTH_ENCODINGS}')
    pixels = image_to_numpy(msg)
    if encoding == '32FC1':
        return check_depth(pixels)
    return depth_from_millimetres(pixels)


def camera_info_msg(intrinsics: CameraIntrinsics, *, stamp_ns: int = 0,
                    frame_id: str = DEFAULT_FRAME_ID) -> Any:
    """Build a rosbags ``sensor_msgs/CameraInfo``: K, P, identity R, plumb_bob, zero D."""
    types = typestore().types
    k = intrinsics.matrix
    p = np.zeros((3, 4))
    p[:, :3] = k
    roi = types['sensor_msgs/msg/RegionOfInterest'](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return types[INFO_TYPE](
        header=make_header(stamp_ns, frame_id), height=int(intrinsics.height),
        width=int(intrinsics.width), distortion_model='plumb_bob', d=np.zeros(5),
        k=k.reshape(-1), r=np.eye(3).reshape(-1), p=p.reshape(-1), binning_x=0, binning_y=0,
        roi=roi)


def intrinsics_from_camera_info(msg: Any) -> CameraIntrinsics:
    """Return the intrinsics of a rosbags ``sensor_msgs/CameraInfo`` (ValueError if degenerate)."""
    k = np.asarray(msg.k, dtype=np.float64)
    if k.size != 9:
        raise ValueError(f'camera_info K has {k.size} values, expected 9')
    return CameraIntrinsics.from_matrix(k, int(msg.width), int(msg.height))


# -- writing ----------------------------------------------------------------------------

def _check_frame(frame: BagFrame, index: int) -> None:
    shape = frame.intrinsics.shape
    rgb = np.asarray(frame.rgb)
    if rgb.shape != shape + (3,) or rgb.dtype != np.uint8:
        raise ValueError(f'frame {index}: rgb is {rgb.dtype} {rgb.shape}, expected uint8 '
                         f'{shape + (3,)} from the intrinsics')
    depth = np.asarray(frame.depth)
    if depth.shape != shape or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f'frame {index}: depth is {depth.dtype} {depth.shape}, expected '
                         f'float metres {shape}')
    for name, want in (('gt_instances', shape), ('gt_depth', shape),
                       ('gt_normals', shape + (3,))):
        value = getattr(frame, name)
        if value is not None and np.asarray(value).shape != want:
            raise ValueError(f'frame {index}: {name} has shape {np.asarray(value).shape}, '
                             f'expected {want}')


def write_rgbd_bag(path: str | Path, frames: Iterable[BagFrame], *,
                   color_topic: str = DEFAULT_COLOR_TOPIC,
                   depth_topic: str = DEFAULT_DEPTH_TOPIC,
                   info_topic: str = DEFAULT_INFO_TOPIC,
                   storage: str = 'mcap', overwrite: bool = False) -> Path:
    """
    Write RGB-D frames (and their ground truth) to a rosbag2 directory.

    Parameters
    ----------
    path
        directory of the new bag (must not exist unless ``overwrite``)
    frames : iterable of BagFrame
        Written in order; each message's bag time is the frame's ``stamp_ns``.
        Colour is ``rgb8``, depth ``16UC1`` millimetres (0 invalid), camera_info
        plumb_bob with zero distortion, all with the same header. Ground truth goes
        to ``/ground_truth/scene`` (std_msgs/String, JSON), ``/ground_truth/instances``
        (16UC1), ``/ground_truth/depth`` (32FC1) and ``/ground_truth/normals`` (32FC3),
        each only for frames that carry it.
    color_topic, depth_topic, info_topic : str
        Topics of the colour image, the aligned depth and the camera_info.
    storage
        ``'mcap'`` or ``'sqlite3'``
    overwrite : bool
        Replace an existing bag directory at ``path``.

    Returns
    -------
    Path of the bag directory.

    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugins = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
    if storage not in plugins:
        raise ValueError(f'storage {storage!r} is not one of {sorted(plugins)}')
    topics = [color_topic, depth_topic, info_topic]
    if len(set(topics)) != 3 or any(not t.startswith('/') for t in topics):
        raise ValueError(f'topics must be distinct absolute names, got {topics}')
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise ValueError(f'bag {path} exists already (pass overwrite=True to replace it)')
        if not (path / 'metadata.yaml').exists() and any(path.iterdir()):
            raise ValueError(f'{path} exists and is not a bag; refusing to overwrite it')
        shutil.rmtree(path)
    store = typestore()
    written = 0
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugins[storage]) as writer:
        conns: dict[str, Any] = {}

        def conn(topic: str, msgtype: str) -> Any:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            return conns[topic]

        for topic, msgtype in ((info_topic, INFO_TYPE), (color_topic, IMAGE_TYPE),
                               (depth_topic, IMAGE_TYPE)):
            conn(topic, msgtype)
        for index, frame in enumerate(frames):
            _check_frame(frame, index)
            stamp, fid = int(frame.stamp_ns), frame.frame_id
            msgs = [
                (info_topic, INFO_TYPE, camera_info_msg(frame.intrinsics, stamp_ns=stamp,
                                                        frame_id=fid)),
                (color_topic, IMAGE_TYPE, numpy_to_image(
                    np.asarray(frame.rgb), 'rgb8', stamp_ns=stamp, frame_id=fid)),
                (depth_topic, IMAGE_TYPE, numpy_to_image(
                    depth_to_millimetres(frame.depth), '16UC1', stamp_ns=stamp, frame_id=fid)),
            ]
            if frame.ground_truth is not None:
                text = json.dumps(frame.ground_truth)
                msgs.append((GT_SCENE_TOPIC, STRING_TYPE, store.types[STRING_TYPE](data=text)))
            if frame.gt_instances is not None:
                ids = np.asarray(frame.gt_instances)
                if ids.size and (ids.min() < 0 or ids.max() > 65535):
                    raise ValueError(f'frame {index}: gt_instances outside 0..65535')
                msgs.append((GT_INSTANCES_TOPIC, IMAGE_TYPE, numpy_to_image(
                    ids.astype(np.uint16), '16UC1', stamp_ns=stamp, frame_id=fid)))
            if frame.gt_depth is not None:
                msgs.append((GT_DEPTH_TOPIC, IMAGE_TYPE, numpy_to_image(
                    np.asarray(frame.gt_depth, np.float32), '32FC1', stamp_ns=stamp,
                    frame_id=fid)))
            if frame.gt_normals is not None:
                msgs.append((GT_NORMALS_TOPIC, IMAGE_TYPE, numpy_to_image(
                    np.asarray(frame.gt_normals, np.float32), '32FC3', stamp_ns=stamp,
                    frame_id=fid)))
            for topic, msgtype, msg in msgs:
                writer.write(conn(topic, msgtype), stamp, store.serialize_cdr(msg, msgtype))
            written += 1
    if written == 0:
        warnings.warn(f'bag {path} was written without frames', stacklevel=2)
    return path


# -- reading ----------------------------------------------------------------------------

def _open_reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    if not path.exists():
        raise ValueError(f'bag {path} does not exist')
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as exc:  # rosbags raises many types for damaged bags
        raise ValueError(f'cannot open bag {path}: {type(exc).__name__}: {exc}') from exc
    return reader


def _first_message(reader: Any, conns: list, path: Path) -> Any | None:
    try:
        for conn, _, raw in reader.messages(connections=conns):
            return reader.deserialize(raw, conn.msgtype)
    except Exception as exc:
        raise ValueError(f'bag {path} is corrupt: {type(exc).__name__}: {exc}') from exc
    return None


def _pick_topics(reader: Any, path: Path, color_topic: str | None, depth_topic: str | None,
                 info_topic: str | None) -> tuple[str, str, str]:
    by_topic: dict[str, list] = {}
    for conn in reader.connections:
        by_topic.setdefault(conn.topic, []).append(conn)
    types = {topic: conns[0].msgtype for topic, conns in by_topic.items()}
    listing = ', '.join(f'{t} [{m}]' for t, m in sorted(types.items())) or 'none'

    def check(topic: str, msgtype: str, role: str) -> str:
        if topic not in types:
            raise ValueError(f'{role} topic {topic!r} is not in bag {path}; topics: {listing}')
        if types[topic] != msgtype:
            raise ValueError(f'{role} topic {topic!r} has type {types[topic]}, expected {msgtype}')
        return topic

    def choose(candidates: list[str], default: str, suffix: str, role: str) -> str:
        if default in candidates:
            return default
        if len(candidates) == 1:
            return candidates[0]
        named = [t for t in candidates if t.endswith(suffix)]
        if len(named) == 1:
            return named[0]
        if not candidates:
            raise ValueError(f'bag {path} has no {role} topic; topics: {listing}')
        raise ValueError(f'bag {path} has several {role} topic candidates {sorted(candidates)}; '
                         f'name one with {role}_topic=')

    if color_topic is None or depth_topic is None:
        images = [t for t, m in types.items() if m == IMAGE_TYPE and not t.startswith(GT_PREFIX)]
        colors, depths = [], []
        for topic in images:
            msg = _first_message(reader, by_topic[topic], path)
            encoding = str(msg.encoding) if msg is not None else ''
            if encoding in COLOR_ENCODINGS:
                colors.append(topic)
            elif encoding in DEPTH_ENCODINGS:
                depths.append(topic)
        if color_topic is None:
            color_topic = choose(colors, DEFAULT_COLOR_TOPIC, 'color/image_raw', 'color')
        if depth_topic is None:
            depth_topic = choose(depths, DEFAULT_DEPTH_TOPIC, 'aligned_depth_to_color/image_raw',
                                 'depth')
    check(color_topic, IMAGE_TYPE, 'color')
    check(depth_topic, IMAGE_TYPE, 'depth')
    if info_topic is None:
        infos = [t for t, m in types.items() if m == INFO_TYPE]
        sibling = color_topic.rsplit('/', 1)[0] + '/camera_info'
        info_topic = choose(infos, sibling if sibling in infos else DEFAULT_INFO_TOPIC,
                            'color/camera_info', 'info')
    check(info_topic, INFO_TYPE, 'info')
    return color_topic, depth_topic, info_topic


def find_rgbd_topics(path: str | Path, *, color_topic: str | None = None,
                     depth_topic: str | None = None, info_topic: str | None = None
                     ) -> tuple[str, str, str, int]:
    """
    Find a bag's colour, depth and camera_info topics and count its colour frames.

    Topics given are checked; missing ones are found from the message types and
    encodings when that is unambiguous.

    Parameters
    ----------
    path
        Bag directory or single .mcap/.db3 file.
    color_topic, depth_topic, info_topic
        Topics to use instead of searching.

    Returns
    -------
    (color_topic, depth_topic, info_topic, colour message count)

    Raises
    ------
    ValueError
        Missing or corrupt bag, missing or ambiguous topics.

    """
    path = Path(path)
    reader = _open_reader(path)
    try:
        topics = _pick_topics(reader, path, color_topic, depth_topic, info_topic)
        count = sum(c.msgcount for c in reader.connections if c.topic == topics[0])
    finally:
        reader.close()
    return (*topics, count)


class _Synchroniser:
    """Pairs colour and depth by header stamp; attaches camera_info and ground truth."""

    MAX_PENDING = 64

    def __init__(self, slop_ns: int, skip_invalid: bool) -> None:
        self.slop = slop_ns
        self.skip_invalid = skip_invalid
        self.colors: deque = deque()
        self.depths: deque = deque()
        self.ready: deque = deque()  # (stamp, color_msg, depth_msg)
        self.infos: deque = deque(maxlen=32)  # (stamp, msg)
        self.gt: dict[int, dict] = {}

    def add_image(self, queue: deque, stamp: int, msg: Any) -> None:
        queue.append((stamp, msg))
        if len(queue) > 1 and queue[-2][0] > stamp:  # keep sorted by stamp
            items = sorted(queue, key=lambda item: item[0])
            queue.clear()
            queue.extend(items)
        while len(queue) > self.MAX_PENDING:
            queue.popleft()
        self._match(final=False)

    def _match(self, final: bool) -> None:
        while self.colors and self.depths:
            c_stamp, c_msg = self.colors[0]
            best = min(range(len(self.depths)), key=lambda i: abs(self.depths[i][0] - c_stamp))
            d_stamp = self.depths[best][0]
            # Decide only when no later depth can be closer (or the bag has ended).
            if d_stamp != c_stamp and not final and self.depths[-1][0] <= c_stamp + self.slop:
                return
            self.colors.popleft()
            if abs(d_stamp - c_stamp) <= self.slop:
                d_msg = self.depths[best][1]
                for _ in range(best + 1):
                    self.depths.popleft()
                self.ready.append((c_stamp, c_msg, d_msg))
            while self.depths and self.depths[0][0] < c_stamp - self.slop:
                self.depths.popleft()

    def add_gt(self, stamp: int, key: str, value: Any) -> None:
        self.gt.setdefault(stamp, {})[key] = value
        while len(self.gt) > self.MAX_PENDING:  # ground truth without frames
            del self.gt[min(self.gt)]

    def emit(self, now_ns: int | None) -> Iterator[BagFrame]:
        """Yield ready frames whose stamp is older than bag time ``now_ns`` (None = all)."""
        if now_ns is None:
            self._match(final=True)
        while self.ready:
            stamp = self.ready[0][0]
            if now_ns is not None and now_ns <= stamp + self.slop and \
                    len(self.ready) < self.MAX_PENDING:
                return
            if not self.infos and now_ns is not None and len(self.ready) < self.MAX_PENDING:
                return  # wait for the first camera_info
            _, c_msg, d_msg = self.ready.popleft()
            frame = self._build(stamp, c_msg, d_msg)
            for old in [s for s in self.gt if s <= stamp + self.slop]:
                if old < stamp - self.slop or old == stamp:
                    del self.gt[old]
            if frame is not None:
                yield frame

    def _build(self, stamp: int, c_msg: Any, d_msg: Any) -> BagFrame | None:
        try:
            if not self.infos:
                raise ValueError(f'no camera_info received for the frame at {stamp} ns')
            earlier = [m for s, m in self.infos if s <= stamp + self.slop]
            info = earlier[-1] if earlier else self.infos[0][1]
            intrinsics = intrinsics_from_camera_info(info)
            rgb = color_from_image(c_msg)
            depth = depth_from_image(d_msg)
            if rgb.shape[:2] != depth.shape:
                raise ValueError(f'colour is {rgb.shape[:2]} but depth is {depth.shape}')
            if rgb.shape[:2] != intrinsics.shape:
                raise ValueError(f'colour is {rgb.shape[:2]} but camera_info says '
                                 f'{intrinsics.shape}')
            frame = BagFrame(stamp_ns=stamp, rgb=rgb, depth=depth, intrinsics=intrinsics,
                             frame_id=str(c_msg.header.frame_id))
            gt = self.gt.get(stamp)
            if gt is None:
                near = [s for s in self.gt if abs(s - stamp) <= self.slop]
                gt = self.gt[min(near, key=lambda s: abs(s - stamp))] if near else {}
            frame.ground_truth = gt.get('scene')
            if 'instances' in gt:
                frame.gt_instances = image_to_numpy(gt['instances']).astype(np.uint16)
            if 'depth' in gt:
                frame.gt_depth = image_to_numpy(gt['depth']).astype(np.float32)
            if 'normals' in gt:
                frame.gt_normals = image_to_numpy(gt['normals']).astype(np.float32)
            return frame
        except ValueError as exc:
            if not self.skip_invalid:
                raise ValueError(f'frame at stamp {stamp} ns: {exc}') from exc
            warnings.warn(f'skipping frame at stamp {stamp} ns: {exc}', stacklevel=3)
            return None


def read_rgbd_frames(path: str | Path, *, color_topic: str | None = None,
                     depth_topic: str | None = None, info_topic: str | None = None,
                     slop_s: float = 0.02, skip_invalid: bool = False) -> Iterator[BagFrame]:
    """
    Iterate over the synchronised RGB-D frames of a rosbag2 (mcap or sqlite3).

    Parameters
    ----------
    path
        bag directory (or a single ``.mcap`` / ``.db3`` file)
    color_topic, depth_topic, info_topic : str, optional
        ``None`` finds them: the synthetic-bag defaults when present, else the only
        Image topic with a colour (depth) encoding, or the only CameraInfo topic;
        ambiguity raises ValueError listing the candidates.
    slop_s : float
        Colour and depth whose header stamps differ by at most this (s) form a frame;
        each colour image is paired with the nearest depth image.
    skip_invalid : bool
        Skip (with a warning) frames that cannot be decoded instead of raising.

    Yields
    ------
    BagFrame, in stamp order, with the latest camera_info at or before the frame and
    the ``/ground_truth/*`` messages of the same stamp when the bag has them.

    Raises
    ------
    ValueError
        Missing or corrupt bag, missing or ambiguous topics, unknown encodings,
        mismatched image sizes, degenerate camera_info (unless ``skip_invalid``).

    """
    if not np.isfinite(slop_s) or slop_s < 0:
        raise ValueError(f'slop_s must be >= 0, got {slop_s}')
    path = Path(path)
    reader = _open_reader(path)
    try:
        color_topic, depth_topic, info_topic = _pick_topics(
            reader, path, color_topic, depth_topic, info_topic)
        gt_keys = {GT_SCENE_TOPIC: 'scene', GT_INSTANCES_TOPIC: 'instances',
                   GT_DEPTH_TOPIC: 'depth', GT_NORMALS_TOPIC: 'normals'}
        wanted = {color_topic, depth_topic, info_topic, *gt_keys}
        conns = [c for c in reader.connections if c.topic in wanted]
        sync = _Synchroniser(int(round(slop_s * 1e9)), skip_invalid)
        messages = reader.messages(connections=conns)
        while True:
            try:
                item = next(messages, None)
                if item is None:
                    break
                conn, bag_ns, raw = item
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise ValueError(
                    f'bag {path} is corrupt: {type(exc).__name__}: {exc}') from exc
            topic = conn.topic
            if topic == GT_SCENE_TOPIC:
                try:
                    sync.add_gt(int(bag_ns), 'scene', json.loads(msg.data))
                except json.JSONDecodeError as exc:
                    raise ValueError(f'{GT_SCENE_TOPIC} holds invalid JSON: {exc}') from exc
            elif topic in gt_keys:
                sync.add_gt(stamp_to_ns(msg.header.stamp), gt_keys[topic], msg)
            elif topic == info_topic:
                sync.infos.append((stamp_to_ns(msg.header.stamp), msg))
            elif topic == color_topic:
                sync.add_image(sync.colors, stamp_to_ns(msg.header.stamp), msg)
            elif topic == depth_topic:
                sync.add_image(sync.depths, stamp_to_ns(msg.header.stamp), msg)
            yield from sync.emit(int(bag_ns))
        yield from sync.emit(None)
    finally:
        reader.close()
