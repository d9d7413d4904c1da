"""
``grasp_perception_node``: RGB-D images in, ranked suction grasp poses out.

Subscriptions (sensor-data QoS, relative and remappable, realsense-ros names):
``color/image_raw``, ``aligned_depth_to_color/image_raw``, ``color/camera_info``.
Publications (reliable): ``~/grasp_pose``, ``~/grasp_poses``, ``~/markers``,
``~/debug_image`` (built only while subscribed) and ``/diagnostics``. Service:
``~/compute_grasp`` (std_srvs/Trigger). See ``docs/node.md``.

Threading: subscription callbacks only pair colour with depth (by header stamp) and
store the newest pair; a worker thread decodes and runs the pipeline, so a slow
frame drops older ones (counted) instead of queueing them. Images are subscribed
raw (serialised) so frames that are dropped are never deserialised.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass
import json
import re
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from . import conversions as conv
from .params import config_value, descriptor, ros_value
from .sync import ApproximateTimeSync, LatestSlot
from ..config import from_flat, leaf_specs, PipelineConfig
from ..pipeline import GraspPipeline
from ..types import PipelineResult

NODE_NAME = 'grasp_perception_node'
COLOR_TOPIC = 'color/image_raw'
DEPTH_TOPIC = 'aligned_depth_to_color/image_raw'
INFO_TOPIC = 'color/camera_info'


class StartupError(RuntimeError):
    """The node cannot start (invalid parameters); the message says why."""


@dataclass
class RawFrame:
    """A synchronised colour/depth pair, still serialised."""

    stamp_ns: int
    color: bytes
    depth: bytes
    received_ns: int


@dataclass
class Outcome:
    """What processing one frame gave: a result, or the reason it could not."""

    stamp_ns: int
    header: Header | None = None
    result: PipelineResult | None = None
    target: str = 'base'
    error: str | None = None


class _Throttle:
    """Per-kind log throttling: the same problem is logged at most once per period."""

    def __init__(self) -> None:
        self._last: dict[str, float] = {}
        self._suppressed: Counter = Counter()

    def check(self, message: str, period_s: float) -> tuple[bool, int]:
        key = re.sub(r'-?\d[\d.e+-]*', '#', message)
        now = time.monotonic()
        if now - self._last.get(key, -np.inf) >= period_s:
            self._last[key] = now
            return True, self._suppressed.pop(key, 0)
        self._suppressed[key] += 1
        return False, 0


class GraspPerceptionNode(Node):
    """The grasp perception node; every PipelineConfig leaf is a declared parameter."""

    def __init__(self, *, node_name: str = NODE_NAME, **kwargs) -> None:
        """Declare the parameters, build the pipeline, start the worker thread."""
        super().__init__(node_name, **kwargs)
        self._specs = {name: (default, meta) for name, default, meta in leaf_specs()}
        self.config = self._declare_parameters()
        try:
            self._pipeline = self._build_pipeline(self.config, None)
        except (ValueError, OSError, RuntimeError) as exc:  # e.g. missing or bad weights
            raise StartupError(f'cannot build the segmenter: {exc}') from exc
        self._model_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._throttle = _Throttle()
        node_cfg = self.config.node
        self._sync = ApproximateTimeSync(slop_ns=int(node_cfg.sync_slop_s * 1e9),
                                         queue_size=node_cfg.sync_queue_size)
        self._slot: LatestSlot[RawFrame] = LatestSlot()
        self._info: CameraInfo | None = None
        self._info_ready = threading.Event()
        self._counts: Counter = Counter()
        self._processed = 0
        self._bad_frames = 0
        self._no_grasp = 0
        self._last_error = ''
        self._last_error_time = 0.0
        self._camera_frame = ''
        # (monotonic s, latency, processing, pipeline, overhead, total ms) per frame
        self._recent: deque = deque(maxlen=200)
        self._callback_s: deque = deque(maxlen=200)

        sensors = MutuallyExclusiveCallbackGroup()
        self._subs = [
            self.create_subscription(Image, COLOR_TOPIC, self._on_color,
                                     qos_profile_sensor_data, callback_group=sensors,
                                     raw=True),
            self.create_subscription(Image, DEPTH_TOPIC, self._on_depth,
                                     qos_profile_sensor_data, callback_group=sensors,
                                     raw=True),
            self.create_subscription(CameraInfo, INFO_TOPIC, self._on_info,
                                     qos_profile_sensor_data, callback_group=sensors),
        ]
        out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pose_pub = self.create_publisher(PoseStamped, '~/grasp_pose', out_qos)
        self._poses_pub = self.create_publisher(PoseArray, '~/grasp_poses', out_qos)
        self._markers_pub = self.create_publisher(MarkerArray, '~/markers', out_qos)
        self._debug_pub = self.create_publisher(Image, '~/debug_image', out_qos)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', out_qos)
        self._service = self.create_service(
            Trigger, '~/compute_grasp', self._on_compute_grasp,
            callback_group=MutuallyExclusiveCallbackGroup())
        self._diag_timer = self.create_timer(node_cfg.diagnostics_period_s,
                                             self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._work, name='grasp_worker', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f'ready: mode={node_cfg.mode}, segmenter={self.config.segmentation.segmenter}, '
            f'inputs {self._topic(COLOR_TOPIC)}, {self._topic(DEPTH_TOPIC)}, '
            f'{self._topic(INFO_TOPIC)}; target_frame='
            f'{self.config.frames.target_frame or "<camera frame>"}')

    # -- parameters -------------------------------------------------------------------
    def _declare_parameters(self) -> PipelineConfig:
        values = {}
        for name, (default, meta) in self._specs.items():
            try:
                param = self.declare_parameter(name, ros_value(default),
                                               descriptor(name, default, meta))
            except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
                raise StartupError(f'parameter {name}: {exc}') from exc
            values[name] = config_value(param.value)
        try:
            config = from_flat(values)
            self._check_config(config)
        except ValueError as exc:
            raise StartupError(str(exc)) from exc
        return config

    def _check_config(self, config: PipelineConfig) -> None:
        """Node-level checks beyond the config's own validation."""
        target = config.frames.target_frame
        if target and not re.fullmatch(r'[A-Za-z0-9_/]+', target):
            raise ValueError(f'frames.target_frame={target!r} is not a valid frame id')

    def _build_pipeline(self, config: PipelineConfig,
                        previous: GraspPipeline | None) -> GraspPipeline:
        """Build a pipeline for ``config``, reusing the segmenter (weights) if unchanged."""
        reuse = None
        if previous is not None:
            old = {k: v for k, v in previous.config.to_flat().items()
                   if k.startswith('segmentation.')}
            new = {k: v for k, v in config.to_flat().items() if k.startswith('segmentation.')}
            if old == new:
                reuse = previous.segmenter
        pipeline = GraspPipeline(config, segmenter=reuse)
        pipeline.segmenter  # load weights now: failures reject the parameters, not a frame
        return pipeline

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        updates = {p.name: config_value(p.value) for p in params if p.name in self._specs}
        if not updates:
            return SetParametersResult(successful=True)
        try:
            config = self.config.replace(updates)
            self._check_config(config)
            pipeline = self._build_pipeline(config, self._pipeline)
        except ValueError as exc:
            self.get_logger().warn(f'rejected parameters {sorted(updates)}: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # a segmenter that fails to build: keep the old one
            reason = f'{type(exc).__name__}: {exc}'
            self.get_logger().error(f'rejected parameters {sorted(updates)}: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        old_node = self.config.node
        with self._model_lock:
            self.config, self._pipeline = config, pipeline
        node_cfg = config.node
        if (node_cfg.sync_slop_s, node_cfg.sync_queue_size) != (
                old_node.sync_slop_s, old_node.sync_queue_size):
            self._sync.configure(slop_ns=int(node_cfg.sync_slop_s * 1e9),
                                 queue_size=node_cfg.sync_queue_size)
        if node_cfg.diagnostics_period_s != old_node.diagnostics_period_s:
            # rclpy timers cannot change period: replace it.
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(node_cfg.diagnostics_period_s,
                                                 self._publish_diagnostics)
        self.get_logger().info(
            'parameters set: ' + ', '.join(f'{k}={v!r}' for k, v in sorted(updates.items())))
        return SetParametersResult(successful=True)

    # -- inputs (callbacks only pair and store) ---------------------------------------
    def _on_color(self, raw: bytes) -> None:
        self._on_image('color', raw)

    def _on_depth(self, raw: bytes) -> None:
        self._on_image('depth', raw)

    def _on_image(self, stream: str, raw: bytes) -> None:
        t0 = time.perf_counter()
        self._counts[stream] += 1
        try:
            stamp = conv.header_stamp_ns(raw)
        except ValueError as exc:
            self._report_bad(f'{stream} image: {exc}')
            return
        pair = self._sync.add(stream, stamp, raw)
        if pair is not None:
            self._slot.put(RawFrame(pair[0], pair[1], pair[2], time.time_ns()))
        self._callback_s.append(time.perf_counter() - t0)

    def _on_info(self, msg: CameraInfo) -> None:
        self._counts['info'] += 1
        self._info = msg
        self._info_ready.set()

    # -- processing -------------------------------------------------------------------
    def _work(self) -> None:
        while not self._stop.is_set():
            frame = self._slot.take(timeout=0.2)
            if frame is None or self.config.node.mode != 'continuous':
                continue
            try:
                self._process_and_publish(frame)
            except Exception as exc:  # never let the worker die; say what happened
                self._report_bad(f'internal error: {type(exc).__name__}: {exc}')

    def _decode(self, frame: RawFrame) -> tuple[Header, np.ndarray, np.ndarray, object]:
        # The first camera_info may arrive just after the first images (another topic).
        if not self._info_ready.is_set():
            self._info_ready.wait(timeout=0.5)
        info = self._info
        color = deserialize_message(frame.color, Image)
        depth_msg = deserialize_message(frame.depth, Image)
        self._camera_frame = color.header.frame_id
        if info is None:
            raise ValueError(f'no camera_info received on {self._topic(INFO_TOPIC)}')
        rgb = conv.image_to_rgb(color)
        depth = conv.image_to_depth(depth_msg)
        if rgb.shape[:2] != depth.shape:
            raise ValueError(
                f'colour image is {rgb.shape[1]}x{rgb.shape[0]} but depth is '
                f'{depth.shape[1]}x{depth.shape[0]}')
        try:
            intrinsics = conv.camera_info_to_intrinsics(info)
        except ValueError as exc:
            raise ValueError(f'{self._topic(INFO_TOPIC)}: {exc}') from None
        if intrinsics.shape != depth.shape:
            raise ValueError(
                f'camera_info is {intrinsics.width}x{intrinsics.height} but the images are '
                f'{depth.shape[1]}x{depth.shape[0]}')
        if not np.isfinite(depth).any():
            raise ValueError(f'depth image ({depth_msg.encoding}) has no valid pixel '
                             '(all zero or NaN)')
        return color.header, rgb, depth, intrinsics

    def _target(self, camera_frame: str) -> tuple[str, str]:
        """``('base'|'camera', frame_id)`` of the published poses."""
        frames = self.config.frames
        target = frames.target_frame
        if not target or target == camera_frame:
            return 'camera', camera_frame
        if target == frames.base_frame:
            return 'base', target
        raise ValueError(
            f'frames.target_frame={target!r} is neither frames.base_frame '
            f'{frames.base_frame!r} nor the camera frame {camera_frame!r}')

    def _process(self, frame: RawFrame) -> tuple[Outcome, np.ndarray | None, float]:
        """Decode and run the pipeline; returns the outcome, the RGB and overhead (s)."""
        t0 = time.perf_counter()
        try:
            header, rgb, depth, intrinsics = self._decode(frame)
            kind, target = self._target(header.frame_id)
        except ValueError as exc:
            return Outcome(frame.stamp_ns, error=str(exc)), None, 0.0
        t1 = time.perf_counter()
        with self._model_lock:
            try:
                result = self._pipeline.process(rgb, depth, intrinsics)
            except ValueError as exc:
                return Outcome(frame.stamp_ns, error=f'pipeline: {exc}'), None, 0.0
        out_header = Header(stamp=header.stamp, frame_id=target)
        return (Outcome(frame.stamp_ns, out_header, result, kind), rgb, t1 - t0)

    def _process_and_publish(self, frame: RawFrame) -> Outcome:
        t_start = time.perf_counter()
        outcome, rgb, decode_s = self._process(frame)
        if outcome.error is not None:
            self._report_bad(outcome.error)
            return outcome
        t_pub = time.perf_counter()
        self._publish(outcome, rgb)
        t_end = time.perf_counter()
        now_ns = time.time_ns()
        callbacks = float(np.mean(self._callback_s)) * 2 if self._callback_s else 0.0
        overhead = decode_s + (t_end - t_pub) + callbacks
        pipeline_ms = outcome.result.timing_ms.get('total', np.nan)
        with self._stats_lock:
            self._processed += 1
            self._recent.append((time.monotonic(), (now_ns - frame.stamp_ns) * 1e-6,
                                 (now_ns - frame.received_ns) * 1e-6, pipeline_ms,
                                 overhead * 1e3, (t_end - t_start) * 1e3))
            if not outcome.result.accepted:
                self._no_grasp += 1
        if not outcome.result.accepted:
            reasons = Counter(c.reason.value for c in outcome.result.rejected)
            self._log_throttled(f'no valid grasp in the frame: {self._reasons(reasons)}',
                                level='info')
        return outcome

    @staticmethod
    def _reasons(counts: Counter) -> str:
        if not counts:
            return 'no object segmented'
        return ', '.join(f'{n} {reason}' for reason, n in counts.most_common())

    def _publish(self, outcome: Outcome, rgb: np.ndarray | None) -> None:
        header, result, target = outcome.header, outcome.result, outcome.target
        accepted = result.accepted
        if accepted:
            self._pose_pub.publish(conv.pose_stamped(accepted[0], header, target=target))
        self._poses_pub.publish(conv.pose_array(accepted, header, target=target))
        # Markers and the overlay cost milliseconds: build them only for a listener.
        if self._markers_pub.get_subscription_count() > 0:
            self._markers_pub.publish(conv.markers(accepted, header, target=target))
        if rgb is not None and self._debug_pub.get_subscription_count() > 0:
            image_header = Header(stamp=header.stamp, frame_id=self._camera_frame)
            self._debug_pub.publish(conv.rgb_to_image(conv.overlay(rgb, result), image_header))

    # -- service ----------------------------------------------------------------------
    def _on_compute_grasp(self, request: Trigger.Request,
                          response: Trigger.Response) -> Trigger.Response:
        frame = self._slot.newest(timeout=self.config.node.service_timeout_s)
        if frame is None:
            response.success = False
            response.message = (
                f'no frame received within {self.config.node.service_timeout_s:.1f} s on '
                f'{self._topic(COLOR_TOPIC)} ({self._counts["color"]} msgs), '
                f'{self._topic(DEPTH_TOPIC)} ({self._counts["depth"]} msgs), '
                f'{self._topic(INFO_TOPIC)} ({self._counts["info"]} msgs)')
            return response
        try:
            outcome = self._process_and_publish(frame)
        except Exception as exc:
            outcome = Outcome(frame.stamp_ns, error=f'internal error: {type(exc).__name__}: '
                              f'{exc}')
            self._report_bad(outcome.error)
        if outcome.error is not None:
            response.success = False
            response.message = f'frame at {frame.stamp_ns * 1e-9:.6f} s: {outcome.error}'
            return response
        accepted = outcome.result.accepted
        if not accepted:
            reasons = Counter(c.reason.value for c in outcome.result.rejected)
            response.success = False
            response.message = f'no valid grasp: {self._reasons(reasons)}'
            return response
        response.success = True
        response.message = json.dumps(self._grasps_json(outcome), separators=(',', ':'))
        return response

    @staticmethod
    def _grasps_json(outcome: Outcome) -> dict:
        header = outcome.header
        grasps = []
        for cand in outcome.result.accepted:
            pose = conv.candidate_pose(cand, target=outcome.target)
            grasps.append({'position': [round(float(v), 6) for v in pose.translation],
                           'quaternion': [round(float(v), 6) for v in pose.quaternion],
                           'score': round(float(cand.score), 6)})
        stamp_ns = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
        return {'frame': header.frame_id, 'stamp': stamp_ns * 1e-9, 'stamp_ns': stamp_ns,
                'grasps': grasps}

    # -- problems and diagnostics -----------------------------------------------------
    def _report_bad(self, message: str) -> None:
        with self._stats_lock:
            self._bad_frames += 1
            self._last_error = message
            self._last_error_time = time.monotonic()
        self._log_throttled(f'skipped frame: {message}', level='warn')

    def _log_throttled(self, message: str, *, level: str) -> None:
        ok, suppressed = self._throttle.check(message, self.config.node.log_throttle_s)
        if ok:
            if suppressed:
                message += f' ({suppressed} similar suppressed)'
            getattr(self.get_logger(), level)(message)

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        with self._stats_lock:
            recent = list(self._recent)
            processed, bad, no_grasp = self._processed, self._bad_frames, self._no_grasp
            last_error, error_age = self._last_error, now - self._last_error_time
        window = [r for r in recent if now - r[0] <= 10.0]
        rate = 0.0
        if len(window) >= 2 and window[-1][0] > window[0][0]:
            rate = (len(window) - 1) / (window[-1][0] - window[0][0])
        cols = np.array([r[1:] for r in recent]) if recent else np.zeros((0, 5))

        def stat(col: int, q: float) -> str:
            return f'{np.percentile(cols[:, col], q):.2f}' if len(cols) else 'nan'

        status = DiagnosticStatus(name=f'{self.get_name()}: grasp pipeline',
                                  hardware_id=self._camera_frame or 'unknown')
        period = self.config.node.diagnostics_period_s
        if last_error and error_age <= max(2.0 * period, 1.0):
            status.level, status.message = DiagnosticStatus.WARN, last_error
        elif self._slot.received == 0:
            status.level = DiagnosticStatus.WARN
            status.message = f'no synchronised frame yet on {self._topic(COLOR_TOPIC)}'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'processing'
        values = {
            'mode': self.config.node.mode,
            'frames_received': self._slot.received,
            'frames_processed': processed,
            'frames_dropped': self._slot.dropped,
            'sync_unpaired': self._sync.stats.dropped,
            'bad_frames': bad,
            'frames_without_grasp': no_grasp,
            'rate_hz': f'{rate:.2f}',
            'latency_ms_median': stat(0, 50), 'latency_ms_p95': stat(0, 95),
            'processing_ms_median': stat(1, 50),
            'pipeline_ms_median': stat(2, 50),
            'overhead_ms_median': stat(3, 50), 'overhead_ms_p95': stat(3, 95),
            'color_msgs': self._counts['color'], 'depth_msgs': self._counts['depth'],
            'camera_info_msgs': self._counts['info'],
            'last_error': last_error,
            'last_error_age_s': f'{error_age:.1f}' if last_error else '',
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)

    def _topic(self, name: str) -> str:
        return self.resolve_topic_name(name)

    def destroy_node(self) -> None:
        """Stop the worker, then destroy the node."""
        self._stop.set()
        self._slot.close()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=5.0)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown (console script ``grasp_perception_node``)."""
    rclpy.init(args=args)
    node = None
    try:
        node = GraspPerceptionNode()
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        rclpy.logging.get_logger(NODE_NAME).fatal(f'cannot start: {exc}')
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
