"""
Fuzz the node over real DDS: a seeded storm of malformed messages mixed with good frames.

The node runs as its own process; this process publishes like a camera driver. After
the storm the node must still be running, must have met every case without an
internal error or a traceback, its counters must add up (every received frame is
processed, dropped or bad), its log must stay short, and good frames must still give
the same grasp as before the storm.

``GRASP_FUZZ_CASES`` (default 300) and ``GRASP_FUZZ_SEED`` (default 0) set the size and
the seed; a long run: ``GRASP_FUZZ_CASES=5000 .venv/bin/python -m pytest test/test_ros_fuzz.py``.
"""
import itertools
import os
import struct
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from grasp_perception.ros import conversions as conv
from grasp_perception.ros.testing import CameraPublisher, Client, FRAME_FATES, node_command
from grasp_perception.ros.testing import node_diagnostics, private_domain_id, Proc, wait_until
from grasp_perception.sim.scene import generate_scene
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo

DOMAIN = private_domain_id(0)
CASES = int(os.environ.get('GRASP_FUZZ_CASES', '300'))
SEED = int(os.environ.get('GRASP_FUZZ_SEED', '0'))
POSE = '/fuzz/grasp_perception_node/grasp_pose'
NAME = '/fuzz/grasp_perception_node'


def text(rng, longest):
    """Return a random string, ASCII or not, of up to ``longest`` characters."""
    n = int(rng.integers(0, longest + 1))
    return ''.join(chr(int(c)) for c in rng.integers(1, 0x2FF, n))


class Cases:
    """The fuzz cases: each makes one frame's (colour, depth, camera_info) from a good one."""

    def __init__(self, scene, rng):
        self.scene, self.rng = scene, rng
        self.small = generate_small(rng)
        self.makers = [getattr(self, name) for name in sorted(dir(self))
                       if name.startswith('case_')]

    def good(self, stamp):
        return list(CameraPublisher.frame(self.scene, stamp))

    def make(self, stamp):
        maker = self.makers[int(self.rng.integers(len(self.makers)))]
        return maker.__name__, maker(stamp)

    # -- encodings and layout ---------------------------------------------------------
    def case_color_encoding(self, stamp):
        f = self.good(stamp)
        f[0].encoding = text(self.rng, 2000)
        return f

    def case_depth_encoding(self, stamp):
        f = self.good(stamp)
        f[1].encoding = self.rng.choice(['rgb8', '8UC1', '16SC1', '64FC1', text(self.rng, 50)])
        return f

    def case_step(self, stamp):
        f = self.good(stamp)
        msg = f[int(self.rng.integers(2))]
        msg.step = int(self.rng.choice([0, 1, msg.step - 1, msg.step * 3, 2 ** 32 - 1]))
        return f

    def case_size(self, stamp):
        f = self.good(stamp)
        msg = f[int(self.rng.integers(2))]
        big = [0, 1, 2 ** 31 - 1, 2 ** 32 - 1]
        msg.width, msg.height = (int(self.rng.choice(big + [msg.width])),
                                 int(self.rng.choice(big + [msg.height])))
        return f

    def case_truncated_data(self, stamp):
        f = self.good(stamp)
        msg = f[int(self.rng.integers(2))]
        msg.data = bytes(msg.data)[:int(self.rng.integers(0, len(msg.data)))]
        return f

    def case_bigendian(self, stamp):
        f = self.good(stamp)
        f[int(self.rng.integers(2))].is_bigendian = 1
        return f

    def case_other_colour_encodings(self, stamp):
        f = self.good(stamp)
        enc = self.rng.choice(['mono8', 'bgra8', 'rgba8', 'bgr8'])
        rgb = self.scene.rgb
        if enc == 'mono8':
            f[0].encoding, f[0].step, f[0].data = enc, rgb.shape[1], rgb[:, :, 0].tobytes()
        else:
            alpha = np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])
            f[0].encoding, f[0].step = enc, rgb.shape[1] * (3 if enc == 'bgr8' else 4)
            f[0].data = (rgb[:, :, ::-1] if enc == 'bgr8' else alpha).tobytes()
        return f

    def case_size_mismatch(self, stamp):
        f = self.good(stamp)
        h = CameraPublisher.header(stamp)
        f[1] = conv.depth_to_image(self.scene.depth[: int(self.rng.integers(1, 480))], h)
        return f

    # -- depth values -----------------------------------------------------------------
    def case_depth_values(self, stamp):
        h = CameraPublisher.header(stamp)
        small = self.small
        shape = small.depth.shape
        kind = self.rng.choice(['nan', 'inf', 'negative', 'huge', 'noise', 'zero'])
        depth = {'nan': np.full(shape, np.nan), 'inf': np.full(shape, np.inf),
                 'negative': -small.depth, 'huge': np.full(shape, 1e30),
                 'noise': self.rng.uniform(0.0, 5.0, shape),
                 'zero': np.zeros(shape)}[kind].astype(np.float32)
        msg = conv.depth_to_image(np.abs(small.depth), h, encoding='32FC1')
        msg.data = depth.tobytes()
        return [conv.rgb_to_image(small.rgb, h), msg, conv.intrinsics_to_camera_info(
            small.intrinsics, h)]

    def case_depth_16bit_noise(self, stamp):
        h = CameraPublisher.header(stamp)
        small = self.small
        msg = conv.depth_to_image(small.depth, h)
        msg.data = self.rng.integers(0, 65536, small.depth.shape, dtype=np.uint16).tobytes()
        return [conv.rgb_to_image(small.rgb, h), msg,
                conv.intrinsics_to_camera_info(small.intrinsics, h)]

    def case_tiny_image(self, stamp):
        h = CameraPublisher.header(stamp)
        side = int(self.rng.integers(1, 4))
        rgb = self.rng.integers(0, 256, (side, side + 1, 3), dtype=np.uint8)
        depth = self.rng.uniform(0.3, 1.0, (side, side + 1)).astype(np.float32)
        info = CameraInfo(header=h, width=side + 1, height=side)
        info.k = [500.0, 0.0, side / 2, 0.0, 500.0, side / 2, 0.0, 0.0, 1.0]
        return [conv.rgb_to_image(rgb, h), conv.depth_to_image(depth, h), info]

    # -- camera_info ------------------------------------------------------------------
    def case_camera_info(self, stamp):
        f = self.good(stamp)
        info = f[2]
        kind = self.rng.choice(['zero', 'nan', 'negative', 'size', 'inf'])
        k = list(info.k)
        if kind == 'zero':
            k = [0.0] * 9
        elif kind == 'nan':
            k[0] = float('nan')
        elif kind == 'negative':
            k[0] = -k[0]
        elif kind == 'inf':
            k[2] = float('inf')
        else:
            info.width = int(self.rng.integers(0, 5000))
        info.k = k
        return f

    # -- bytes that are not a message, and stamps -------------------------------------
    def case_garbage_cdr(self, stamp):
        f = self.good(stamp)
        i = int(self.rng.integers(3))
        n = int(self.rng.integers(0, 64))
        f[i] = bytes([0, 1, 0, 0]) + self.rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        return f

    def case_cut_cdr(self, stamp):
        f = self.good(stamp)
        i = int(self.rng.integers(3))
        raw = serialize_message(f[i])
        f[i] = raw[:int(self.rng.integers(12, len(raw)))]
        return f

    def case_bad_nanosec(self, stamp):
        f = self.good(stamp)
        i = int(self.rng.integers(2))
        raw = bytearray(serialize_message(f[i]))
        struct.pack_into('<I', raw, 8, int(self.rng.integers(1_000_000_000, 2 ** 32)))
        f[i] = bytes(raw)
        return f

    def case_stamp_mismatch(self, stamp):
        f = self.good(stamp)
        f[1].header = CameraPublisher.header(stamp + int(self.rng.integers(1, 10 ** 9)))
        return f

    def case_one_stream_only(self, stamp):
        f = self.good(stamp)
        f[int(self.rng.integers(2))] = None
        return f


def generate_small(rng):
    """Return a 160x120 scene, so that odd depth values are cheap to segment."""
    scene = generate_scene(rng=int(rng.integers(1000)), difficulty='easy', n_objects=3,
                           camera_height=0.8, camera_jitter=False, noise=False)
    import dataclasses
    k = scene.intrinsics
    small = dataclasses.replace(
        k, fx=k.fx / 4, fy=k.fy / 4, cx=k.cx / 4, cy=k.cy / 4, width=k.width // 4,
        height=k.height // 4)
    return dataclasses.replace(scene, rgb=np.ascontiguousarray(scene.rgb[::4, ::4]),
                               depth=np.ascontiguousarray(scene.depth[::4, ::4]),
                               intrinsics=small)


@pytest.fixture(scope='module')
def scene():
    return generate_scene(rng=105, difficulty='easy', n_objects=4, camera_height=0.8,
                          camera_jitter=False, noise=False)


def test_fuzz_storm_leaves_the_node_healthy(tmp_path, scene):
    client = Client('fuzz_client', domain_id=DOMAIN)
    client.subscribe(POSE, PoseStamped)
    client.subscribe('/diagnostics', DiagnosticArray)
    node = Proc(node_command('-p', 'node.diagnostics_period_s:=0.05',
                             '-p', 'node.log_throttle_s:=600.0', namespace='/fuzz'),
                domain_id=DOMAIN, log_path=tmp_path / 'node.log')
    cam = CameraPublisher(client, '/fuzz')
    rng = np.random.default_rng(SEED)
    cases = Cases(scene, rng)
    stamps = (1_000_000_000 + 50_000_000 * i for i in itertools.count())

    def pose_for(stamp, timeout=10.0):
        def find():
            for msg in client.messages(POSE):
                if msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec == stamp:
                    return msg
            return None
        msg = wait_until(find, timeout=timeout, what=f'the pose of {stamp}', procs=[node])
        p, q = msg.pose.position, msg.pose.orientation
        return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w])

    def handled(before):
        d = node_diagnostics(client, NAME)
        moved = any(int(d[k]) > int(before[k]) for k in (
            'frames_received', 'bad_messages', 'sync_unpaired'))
        return moved and sum(int(d[k]) for k in FRAME_FATES) == int(d['frames_received'])

    try:
        cam.wait_for_node([node])
        # The first frames can be lost while discovery completes: resend until one lands.
        deadline = time.monotonic() + 60
        reference = None
        while reference is None:
            stamp = next(stamps)
            cam.send(*cases.good(stamp))
            try:
                reference = pose_for(stamp, timeout=2.0)
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise
        kinds = []
        for i in range(CASES):
            stamp = next(stamps)
            if i % 10 == 9:
                kind, frame = 'good', cases.good(stamp)
            else:
                kind, frame = cases.make(stamp)
            kinds.append(kind)
            before = node_diagnostics(client, NAME)
            cam.send(*frame)
            # Let the node meet each case (not only the newest of a burst) where it can.
            try:
                wait_until(lambda: handled(before), timeout=2.0, what=kind, procs=[node])
            except TimeoutError:
                pass  # a message that makes no frame, or one lost in transport
        # A 200 Hz flood of good frames: the newest wins, the rest are dropped.
        for _ in range(40):
            cam.send(*cases.good(next(stamps)))
            time.sleep(0.005)

        def accounted():
            d = node_diagnostics(client, NAME)
            fates = sum(int(d[k]) for k in FRAME_FATES) if d else -1
            return d if d and fates == int(d['frames_received']) else None
        time.sleep(1.0)
        diag = wait_until(accounted, timeout=120, what='every frame accounted for',
                          procs=[node])
        for _ in range(3):
            stamp = next(stamps)
            cam.send(*cases.good(stamp))
            np.testing.assert_allclose(pose_for(stamp), reference, atol=1e-9)
        diag = wait_until(accounted, timeout=30, what='the last frames', procs=[node])
    finally:
        node.stop()
        client.close()
    out = node.output()
    assert node.popen.returncode == 0, out[-3000:]
    assert diag['internal_errors'] == '0', diag['last_internal_error']
    assert 'Traceback' not in out and 'internal error' not in out
    assert int(diag['bad_frames']) + int(diag['bad_messages']) >= CASES // 3, diag
    assert int(diag['frames_processed']) >= kinds.count('good') // 2, diag
    assert len(set(kinds)) >= min(CASES, 15)
    # Throttled by kind, clipped: the log grows with the kinds of problem, not the cases.
    lines = out.splitlines()
    assert len(lines) < 120 and max(map(len, lines)) < 1000, (len(lines), lines[:20])
