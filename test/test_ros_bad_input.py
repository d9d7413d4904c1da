"""
Bad frames sent to a real node process: each is logged (throttled), diagnosed, skipped.

The test process publishes crafted frames over DDS (a client standing in for a
camera driver); the node is the real ``grasp_perception_node`` in its own process.
After every bad frame the node must still process the next good frame.
"""
import itertools

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from grasp_perception.ros import conversions as conv
from grasp_perception.ros.testing import CameraPublisher, Client, node_command, Proc
from grasp_perception.ros.testing import node_diagnostics, private_domain_id, wait_until
from grasp_perception.sim.scene import generate_scene
import numpy as np
import pytest
from sensor_msgs.msg import CameraInfo

DOMAIN = private_domain_id(2)
POSE = '/grasp_perception_node/grasp_pose'
_stamps = itertools.count(1000)


@pytest.fixture(scope='module')
def scene():
    # The default cell: camera 0.8 m above the bin, as the node's default parameters.
    return generate_scene(rng=105, difficulty='easy', n_objects=4, camera_height=0.8,
                          camera_jitter=False, noise=False)


@pytest.fixture(scope='module')
def rig(tmp_path_factory):
    client = Client('bad_input_client', domain_id=DOMAIN)
    log = tmp_path_factory.mktemp('bad_input') / 'node.log'
    node = Proc(node_command('-p', 'node.diagnostics_period_s:=0.2',
                             '-p', 'node.log_throttle_s:=60.0'),
                domain_id=DOMAIN, log_path=log)
    try:
        client.subscribe(POSE, PoseStamped)
        client.subscribe('/diagnostics', DiagnosticArray)
        cam = CameraPublisher(client)
        cam.wait_for_node([node])
        yield client, node, cam
    finally:
        node.stop()
        client.close()


def header(stamp_s):
    return CameraPublisher.header(round(stamp_s * 1e9))


def good_frame(scene, stamp_s, *, color_encoding='rgb8', depth_encoding='16UC1'):
    return CameraPublisher.frame(scene, round(stamp_s * 1e9), color_encoding=color_encoding,
                                 depth_encoding=depth_encoding)


def pose_for(client, stamp_s):
    """Return the grasp pose received for ``stamp_s``, or None."""
    h = header(stamp_s)
    for msg in client.messages(POSE):
        if (msg.header.stamp.sec, msg.header.stamp.nanosec) == (h.stamp.sec, h.stamp.nanosec):
            return msg
    return None


def resend_until(rig, make, condition, what, timeout=30.0):
    """
    Publish frames made by ``make(stamp_s)`` until ``condition(stamp_s)`` holds.

    Sensor-data QoS is best effort, so a single frame may be lost; each retry has a
    new stamp. Returns the stamp that met the condition.
    """
    client, node, cam = rig
    tried = []

    def attempt():
        stamp = next(_stamps) * 0.1
        tried.append(stamp)
        cam.send(*make(stamp))
        try:
            return wait_until(lambda: any(condition(s) for s in tried) and tried,
                              timeout=1.5, what=what, procs=[node])
        except TimeoutError:
            return None

    found = wait_until(attempt, timeout=timeout, what=what, procs=[node], interval=0.0)
    return next(s for s in found if condition(s))


def expect_error(rig, make, text):
    client, _, _ = rig
    before = int(node_diagnostics(client).get('bad_frames', 0))
    resend_until(rig, make, lambda s: text in node_diagnostics(client).get('last_error', '')
                 and int(node_diagnostics(client).get('bad_frames', 0)) > before,
                 what=f'/diagnostics to report {text!r}')


def expect_grasp(rig, scene, **encodings):
    client, _, _ = rig
    stamp = resend_until(rig, lambda s: good_frame(scene, s, **encodings),
                         lambda s: pose_for(client, s) is not None, what='a grasp pose')
    msg = pose_for(client, stamp)
    assert msg.header.frame_id == 'base_link'
    p = msg.pose.position
    return np.array([p.x, p.y, p.z, msg.pose.orientation.x, msg.pose.orientation.y,
                     msg.pose.orientation.z, msg.pose.orientation.w])


def test_bad_frames_are_diagnosed_and_skipped(rig, scene):
    client, node, _ = rig
    h, w = scene.depth.shape
    # 1. No camera_info yet.
    expect_error(rig, lambda s: good_frame(scene, s)[:2] + (None,),
                 'no camera_info received on /color/camera_info')
    reference = expect_grasp(rig, scene)
    assert np.all(np.isfinite(reference)) and 0.0 < reference[2] < 0.3

    # 2. Unknown colour encoding, several times: logged once (throttled), counted each time.
    def yuv(s):
        color, depth, info = good_frame(scene, s)
        color.encoding = 'yuv422'
        return color, depth, info
    for _ in range(3):
        expect_error(rig, yuv, "unsupported colour encoding 'yuv422'")
    np.testing.assert_allclose(expect_grasp(rig, scene), reference, atol=1e-9)
    assert node.output().count("unsupported colour encoding 'yuv422'") == 1

    # 3. A colour image sent on the depth topic.
    expect_error(rig, lambda s: (good_frame(scene, s)[0],) * 2 + (good_frame(scene, s)[2],),
                 "unsupported depth encoding 'rgb8'")
    # 4. Colour and depth of different sizes.
    expect_error(rig, lambda s: (good_frame(scene, s)[0],
                                 conv.depth_to_image(scene.depth[::2, ::2], header(s)),
                                 good_frame(scene, s)[2]),
                 f'colour image is {w}x{h} but depth is {w // 2}x{h // 2}')
    np.testing.assert_allclose(expect_grasp(rig, scene), reference, atol=1e-9)

    # 5. All-NaN 32FC1 and all-zero 16UC1 depth.
    nan = np.full((h, w), np.nan, np.float32)
    expect_error(rig, lambda s: (good_frame(scene, s)[0],
                                 conv.depth_to_image(nan, header(s), encoding='32FC1'),
                                 good_frame(scene, s)[2]), 'no valid pixel')
    expect_error(rig, lambda s: (good_frame(scene, s)[0],
                                 conv.depth_to_image(nan, header(s), encoding='16UC1'),
                                 good_frame(scene, s)[2]), '(16UC1) has no valid pixel')
    np.testing.assert_allclose(expect_grasp(rig, scene), reference, atol=1e-9)

    # 6. Zero intrinsics, then a good camera_info again.
    expect_error(rig, lambda s: good_frame(scene, s)[:2] + (CameraInfo(
        header=header(s), width=w, height=h),), 'K is invalid')
    np.testing.assert_allclose(expect_grasp(rig, scene), reference, atol=1e-9)

    # 7. Padded rows must work, and give the same grasp; so must bgr8 and 32FC1.
    def padded(s):
        color, depth, info = good_frame(scene, s)
        for msg, pad in ((color, 64), (depth, 6)):
            rows = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)
            junk = np.full((msg.height, pad), 0x5A, np.uint8)
            msg.data = np.concatenate([rows, junk], axis=1).tobytes()
            msg.step += pad
        return color, depth, info
    stamp = resend_until(rig, padded, lambda s: pose_for(client, s) is not None,
                         what='a grasp from padded images')
    p = pose_for(client, stamp).pose
    np.testing.assert_allclose([p.position.x, p.position.y, p.position.z], reference[:3],
                               atol=1e-9)
    np.testing.assert_allclose(
        expect_grasp(rig, scene, color_encoding='bgr8', depth_encoding='32FC1')[:3],
        reference[:3], atol=2e-3)

    diag = node_diagnostics(client)
    assert int(diag['bad_frames']) >= 8
    assert node.popen.poll() is None, node.output()
    assert 'Traceback' not in node.output()
