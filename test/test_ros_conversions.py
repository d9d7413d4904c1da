"""
The codec on rclpy messages: encodings, step, endianness, poses, markers; rclpy == rosbags.

The same codec builds rosbags messages for ``process``: both serialise to the same bytes.
"""
import struct

from geometry_msgs.msg import PoseArray, PoseStamped
from grasp_perception import bag, codec
from grasp_perception.camera import CameraIntrinsics, RigidTransform
from grasp_perception.ros import conversions as conv
from grasp_perception.types import GraspCandidate, PipelineResult, RejectReason, Segmentation
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

RNG = np.random.default_rng(7)
RGB = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)


def padded_image(pixels: np.ndarray, encoding: str, pad: int, *, big_endian: bool = False
                 ) -> Image:
    """Image whose rows carry ``pad`` junk bytes after the pixels."""
    h, w = pixels.shape[:2]
    dtype = pixels.dtype.newbyteorder('>' if big_endian else '<')
    rows = np.ascontiguousarray(pixels.astype(dtype)).view(np.uint8).reshape(h, -1)
    junk = np.full((h, pad), 0xAB, np.uint8)
    data = np.concatenate([rows, junk], axis=1)
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=int(big_endian),
                step=rows.shape[1] + pad)
    msg.data = data.tobytes()
    return msg


@pytest.mark.parametrize('pad', [0, 1, 13])
def test_colour_encodings_honour_step(pad):
    assert np.array_equal(conv.image_to_rgb(padded_image(RGB, 'rgb8', pad)), RGB)
    assert np.array_equal(conv.image_to_rgb(padded_image(RGB[:, :, ::-1], 'bgr8', pad)), RGB)
    rgba = np.concatenate([RGB, np.full((5, 7, 1), 9, np.uint8)], axis=2)
    assert np.array_equal(conv.image_to_rgb(padded_image(rgba, 'rgba8', pad)), RGB)
    grey = RGB[:, :, 0]
    out = conv.image_to_rgb(padded_image(grey, 'mono8', pad))
    assert out.shape == (5, 7, 3) and np.array_equal(out[:, :, 2], grey)


@pytest.mark.parametrize('pad', [0, 3])
@pytest.mark.parametrize('big_endian', [False, True])
def test_16uc1_millimetres_zero_invalid(pad, big_endian):
    mm = np.array([[0, 1, 800], [65535, 1234, 0]], np.uint16)
    depth = conv.image_to_depth(padded_image(mm, '16UC1', pad, big_endian=big_endian))
    assert depth.dtype == np.float32
    assert np.isnan(depth[0, 0]) and np.isnan(depth[1, 2])
    np.testing.assert_allclose(depth[0, 1:], [0.001, 0.8], rtol=1e-6)
    np.testing.assert_allclose(depth[1, :2], [65.535, 1.234], rtol=1e-6)


@pytest.mark.parametrize('pad', [0, 2])
@pytest.mark.parametrize('big_endian', [False, True])
def test_32fc1_metres_invalid_to_nan(pad, big_endian):
    m = np.array([[0.75, np.nan, 0.0], [-1.0, np.inf, 1.5]], np.float32)
    depth = conv.image_to_depth(padded_image(m, '32FC1', pad, big_endian=big_endian))
    assert depth[0, 0] == np.float32(0.75) and depth[1, 2] == np.float32(1.5)
    assert np.isnan(depth[[0, 0, 1, 1], [1, 2, 0, 1]]).all()


def test_last_row_without_padding_is_accepted():
    msg = padded_image(RGB, 'rgb8', 4)
    msg.data = bytes(msg.data)[:-4]
    assert np.array_equal(conv.image_to_rgb(msg), RGB)


@pytest.mark.parametrize('change, match', [
    ({'encoding': 'yuv422'}, "unsupported colour encoding 'yuv422'"),
    ({'step': 20}, 'step 20 < 21'),
    ({'height': 6}, 'needs'),
    ({'width': 0}, 'size 0x5'),
])
def test_bad_colour_images_are_named(change, match):
    msg = padded_image(RGB, 'rgb8', 0)
    for key, value in change.items():
        setattr(msg, key, value)
    with pytest.raises(ValueError, match=match):
        conv.image_to_rgb(msg)


def test_bad_depth_encoding_is_named():
    with pytest.raises(ValueError, match="unsupported depth encoding 'rgb8'"):
        conv.image_to_depth(padded_image(RGB, 'rgb8', 0))


def test_image_builders_round_trip_through_cdr():
    depth = RNG.uniform(0.3, 1.2, (4, 6)).astype(np.float32)
    depth[1, 2] = np.nan
    header = Header(frame_id='cam')
    header.stamp.sec, header.stamp.nanosec = 12, 345
    for encoding, tol in (('16UC1', 5e-4), ('32FC1', 0.0)):
        raw = serialize_message(conv.depth_to_image(depth, header, encoding=encoding))
        assert codec.header_stamp_ns(raw) == 12_000_000_345
        back = conv.image_to_depth(deserialize_message(raw, Image))
        np.testing.assert_allclose(back, depth, atol=tol)
        assert np.isnan(back[1, 2])
    bgr = conv.rgb_to_image(RGB, header, encoding='bgr8')
    assert np.array_equal(conv.image_to_rgb(bgr), RGB)
    restamped = codec.with_header_stamp(serialize_message(bgr), 7_000_000_001)
    msg = deserialize_message(restamped, Image)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (7, 1)
    assert np.array_equal(conv.image_to_rgb(msg), RGB)


def test_camera_info():
    k = CameraIntrinsics(615.0, 612.0, 320.5, 241.0, 640, 480)
    info = conv.intrinsics_to_camera_info(k)
    assert codec.camera_info_to_intrinsics(info) == k
    with pytest.raises(ValueError, match='K is invalid'):
        codec.camera_info_to_intrinsics(CameraInfo(width=640, height=480))
    info.width = 0
    with pytest.raises(ValueError, match='size is 0x480'):
        codec.camera_info_to_intrinsics(info)


def _candidate(instance, xyz, quat):
    pose = RigidTransform.from_xyz_quat(xyz, quat)
    cam = RigidTransform.from_xyz_quat([0.01, 0.02, 0.7], [1.0, 0.0, 0.0, 0.0])
    return GraspCandidate(instance=instance, pixel=np.array([30.0, 20.0]),
                          position_camera=cam.translation, normal_camera=np.array([0, 0, -1.0]),
                          pose_camera=cam, pose_base=pose, rank_height_m=float(xyz[2]))


def test_poses_and_markers():
    tilt = [np.sin(0.2), 0.0, 0.0, np.cos(0.2)]
    cands = [_candidate(0, [0.1, -0.05, 0.12], [1.0, 0.0, 0.0, 0.0]),
             _candidate(1, [0.0, 0.03, 0.08], tilt)]
    header = Header(frame_id='base_link')
    header.stamp.sec = 5
    ps = conv.pose_stamped(cands[0], header, target='base')
    assert isinstance(ps, PoseStamped) and ps.header.stamp.sec == 5
    assert (ps.pose.position.x, ps.pose.position.y, ps.pose.position.z) == (0.1, -0.05, 0.12)
    assert (ps.pose.orientation.x, ps.pose.orientation.w) == (1.0, 0.0)
    cam = conv.pose_stamped(cands[0], header, target='camera')
    assert cam.pose.position.z == pytest.approx(0.7)
    pa = conv.pose_array(cands, header, target='base')
    assert isinstance(pa, PoseArray) and [p.position.z for p in pa.poses] == [0.12, 0.08]
    np.testing.assert_allclose(
        [pa.poses[1].orientation.x, pa.poses[1].orientation.w], [tilt[0], tilt[3]])
    ma = conv.markers(cands, header, target='base').markers
    assert ma[0].action == Marker.DELETEALL
    arrows = [m for m in ma[1:] if m.type == Marker.ARROW]
    labels = [m for m in ma if m.type == Marker.TEXT_VIEW_FACING]
    assert [m.text for m in labels] == ['1', '2'] and len(arrows) == 2
    tip, tail = arrows[0].points[1], arrows[0].points[0]
    # Straight-down approach: the arrow ends on the grasp point and starts above it.
    assert (tip.x, tip.y, tip.z) == (0.1, -0.05, 0.12)
    assert tail.z == pytest.approx(0.12 + 0.06) and tail.x == pytest.approx(0.1)
    with pytest.raises(ValueError, match="target must be 'base' or 'camera'"):
        conv.pose_stamped(cands[0], header, target='world')


def test_overlay_marks_grasps_and_masks():
    rgb = np.zeros((40, 60, 3), np.uint8)
    masks = np.zeros((1, 40, 60), bool)
    masks[0, 5:35, 10:50] = True
    cand = _candidate(0, [0, 0, 0.1], [1.0, 0.0, 0.0, 0.0])
    rejected = GraspCandidate(instance=0, pixel=np.array([12.0, 8.0]),
                              reason=RejectReason.ON_BIN)
    result = PipelineResult(Segmentation.from_masks(masks), [cand], [rejected], {})
    out = conv.overlay(rgb, result)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert out[30, 45].any() and not out[38, 2].any()  # mask tinted, background kept
    assert out[20, 30 - 6].tolist() == [0, 255, 0]  # the best grasp's green ring


def test_a_stamp_with_nanoseconds_past_a_second_is_refused():
    raw = bytearray(serialize_message(Header()))
    struct.pack_into('<iI', raw, 4, 5, 0xFFFFFFFF)
    with pytest.raises(ValueError, match='nanosec=4294967295 is not below 1e9'):
        codec.header_stamp_ns(bytes(raw))
    struct.pack_into('<iI', raw, 4, 5, 999_999_999)
    assert codec.header_stamp_ns(bytes(raw)) == 5_999_999_999


def test_encodings_in_errors_are_cut_short():
    msg = Image(height=2, width=2, step=6, encoding='x' * 5000, data=bytes(12))
    with pytest.raises(ValueError) as err:
        conv.image_to_rgb(msg)
    assert len(str(err.value)) < 200 and '(5000 chars)' in str(err.value)


def test_rclpy_and_rosbags_messages_are_the_same():
    """One codec: the node's messages and those ``process`` writes are the same messages."""
    store = bag.typestore()
    cands = [_candidate(0, [0.1, -0.05, 0.12], [1.0, 0.0, 0.0, 0.0]),
             _candidate(1, [0.0, 0.03, 0.08], [np.sin(0.2), 0.0, 0.0, np.cos(0.2)])]
    depth = RNG.uniform(0.3, 1.2, (4, 6)).astype(np.float32)
    k = CameraIntrinsics(615.0, 612.0, 320.5, 241.0, 640, 480)
    built = []
    for c in (conv.CODEC, bag.CODEC):
        header = c.header(12_000_000_345, 'base_link')
        built.append([
            ('sensor_msgs/msg/Image', c.rgb_to_image(RGB, header, encoding='bgr8')),
            ('sensor_msgs/msg/Image', c.depth_to_image(depth, header)),
            ('sensor_msgs/msg/Image', c.depth_to_image(depth, header, encoding='32FC1')),
            ('sensor_msgs/msg/CameraInfo', c.intrinsics_to_camera_info(k, header)),
            ('geometry_msgs/msg/PoseStamped', c.pose_stamped(cands[1], header, target='base')),
            ('geometry_msgs/msg/PoseArray', c.pose_array(cands, header, target='camera')),
            ('visualization_msgs/msg/MarkerArray', c.markers(cands, header, target='base'))])
    for (msgtype, ours), (_, theirs) in zip(*built):
        # CDR padding bytes are undefined (and float32 fields rounded): compare what ROS
        # reads back.
        back = deserialize_message(bytes(store.serialize_cdr(theirs, msgtype)), type(ours))
        assert back == deserialize_message(serialize_message(ours), type(ours)), msgtype
        assert type(ours).__name__ == msgtype.rsplit('/', 1)[1]
    # Decoding reads fields only: rosbags' numpy data and rclpy's array.array alike.
    msg = bag.CODEC.rgb_to_image(RGB, encoding='bgr8')
    assert isinstance(msg.data, np.ndarray) and np.array_equal(conv.image_to_rgb(msg), RGB)
