"""
The node, the replayer and a test client as separate processes over real DDS.

A synthetic bag (ground truth inside) is replayed into ``grasp_perception_node``;
its grasp poses must carry the input stamps, be in ``target_frame``, lie on the
true surface of the highest unoccluded object and follow its true normal, and
equal what ``grasp-perception process`` computes offline from the same bag and
params file. The camera is 0.7 m high, not the default 0.8 m, so poses in the base
frame are only right when the params file is honoured.
"""
import json
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
from grasp_perception.bag import BagFrame, CODEC, typestore, write_rgbd_bag
from grasp_perception.camera import RigidTransform
from grasp_perception.config import leaf_specs, params_yaml, PipelineConfig
from grasp_perception.ros.testing import Client, node_command, private_domain_id, Proc
from grasp_perception.ros.testing import node_diagnostics, replay_command, wait_frames_handled
from grasp_perception.ros.testing import parameter_msg, wait_until
from grasp_perception.sim.scene import generate_scene
import numpy as np
import pytest
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters
from rcl_interfaces.srv import SetParameters
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

DOMAIN = private_domain_id(1)
SEEDS = (102, 103, 104, 106)
T0_NS = 1_700_000_000_000_000_000
CAMERA_TOPICS = ('/camera/color/image_raw', '/camera/aligned_depth_to_color/image_raw',
                 '/camera/color/camera_info')


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    """Write a 4-frame synthetic bag (1 s apart) with ground truth and its params file."""
    out = tmp_path_factory.mktemp('ros_node')
    scenes = [generate_scene(rng=seed, difficulty='easy', n_objects=4, camera_height=0.7,
                             camera_jitter=False, noise=False) for seed in SEEDS]
    frames = [BagFrame(stamp_ns=T0_NS + i * 1_000_000_000, rgb=s.rgb, depth=s.depth,
                       intrinsics=s.intrinsics, ground_truth=s.ground_truth(),
                       gt_instances=s.instance_ids, gt_depth=s.depth_clean,
                       gt_normals=s.normals)
              for i, s in enumerate(scenes)]
    write_rgbd_bag(out / 'bag', frames)
    # The service is asked after the (short) bag has ended: any frame age will do.
    config = PipelineConfig().replace({**scenes[0].config_overrides(),
                                       'node.service_max_age_s': 0.0})
    # params_yaml() writes '/**/grasp_perception_node:', which rcl applies to the node
    # in /camera too (a bare 'grasp_perception_node:' only matches the root namespace).
    (out / 'params.yaml').write_text(params_yaml(config))
    return {'dir': out, 'bag': out / 'bag', 'params': out / 'params.yaml', 'config': config,
            'frames': {f.stamp_ns: (f, s) for f, s in zip(frames, scenes)}}


@pytest.fixture(scope='module')
def offline(data):
    """``grasp-perception process`` over the same bag: JSON lines by stamp."""
    out = data['dir'] / 'processed'
    subprocess.run([sys.executable, '-m', 'grasp_perception.cli', 'process', str(data['bag']),
                    '-o', str(out), '--params-file', str(data['params']), '--no-progress'],
                   check=True, capture_output=True, timeout=300)
    lines = [json.loads(line) for line in (out / 'grasps.jsonl').read_text().splitlines()]
    return {line['stamp_ns']: line for line in lines}


def test_process_writes_json_lines_and_a_playable_bag(data, offline):
    """``process``: one JSON line per frame with the documented keys; mcap for ros2 bag."""
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader

    assert sorted(offline) == sorted(data['frames'])
    for line in offline.values():
        assert {'stamp', 'frame_id', 'target_frame', 'grasps', 'rejected', 'timing_ms'} <= \
            set(line)
        assert line['frame_id'] == 'camera_color_optical_frame'
        assert line['target_frame'] == 'base_link' and line['grasps']
        assert set(line['grasps'][0]) == {'position', 'quaternion', 'rank_height_m',
                                          'position_camera', 'normal_camera', 'pixel'}
        heights = [g['rank_height_m'] for g in line['grasps']]
        assert heights == sorted(heights, reverse=True)
        assert all({'pixel', 'reason'} <= set(r) for r in line['rejected'])
        assert line['truth']['unoccluded'] and line['truth']['highest']
    with AnyReader([data['dir'] / 'processed' / 'bag']) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert all(counts[t] == 4 for t in CAMERA_TOPICS)
        ns = '/camera/grasp_perception_node'
        assert counts[f'{ns}/grasp_pose'] == counts[f'{ns}/markers'] == 4
        conns = [c for c in reader.connections if c.topic == f'{ns}/markers']
        _, _, raw = next(reader.messages(connections=conns))
    markers = deserialize_message(bytes(raw), MarkerArray)  # readable by ROS itself
    assert markers.markers[0].action == 3 and markers.markers[2].text == '1'


@pytest.fixture(scope='module')
def client():
    c = Client('node_test_client', domain_id=DOMAIN)
    yield c
    c.close()


def stamp_ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def pose_arrays(msg):
    p, q = msg.pose.position, msg.pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])


def replay(data, tmp_name, *options, profile=True):
    proc = Proc(replay_command(data['bag'], '--wait-subscribers', '1', *options),
                domain_id=DOMAIN, log_path=data['dir'] / f'{tmp_name}.log', profile=profile)
    try:
        assert proc.wait(timeout=90) == 0, proc.output()
    finally:
        proc.stop()


def check_against_truth(frame, scene, pose_base: RigidTransform, camera_to_base):
    """Surface within 5 mm, normal within 5 deg, on the highest unoccluded object."""
    pose_cam = camera_to_base.inverse() @ pose_base
    position = pose_cam.translation
    u, v = np.round(scene.intrinsics.project(position[None])[0]).astype(int)
    surface = scene.intrinsics.backproject(u, v, frame.gt_depth[v, u])
    # Distance to the true surface point seen through the same pixel (pixel rounding
    # costs < 1 mm at 0.5 m).
    assert np.linalg.norm(position - surface) < 0.005
    normal = frame.gt_normals[v, u]
    angle = np.degrees(np.arccos(np.clip(-pose_cam.rotation[:, 2] @ normal, -1.0, 1.0)))
    assert angle < 5.0
    objects = {o['id']: o for o in frame.ground_truth['objects']}
    obj = objects[int(frame.gt_instances[v, u])]
    tops = [o['top_z'] for o in objects.values() if o['pixel_count'] > 0]
    assert not obj['occluded'] and obj['top_z'] >= max(tops) - 0.005


def test_replayed_bag_gives_true_grasps_and_the_service_agrees(data, offline, client):
    """Node in /camera: no remapping needed; params file honoured; service == topic."""
    topic = '/camera/grasp_perception_node/grasp_pose'
    client.subscribe(topic, PoseStamped)
    client.subscribe('/diagnostics', DiagnosticArray)
    client.subscribe('/camera/grasp_perception_node/debug_image', Image)
    client.subscribe('/camera/grasp_perception_node/markers', MarkerArray)
    node = Proc(node_command('--params-file', str(data['params']), namespace='/camera'),
                domain_id=DOMAIN, log_path=data['dir'] / 'node_camera.log')
    try:
        wait_until(lambda: node_diagnostics(client), timeout=30, what='the node', procs=[node])
        replay(data, 'replay_camera', '--topics', *CAMERA_TOPICS)
        n = len(data['frames'])
        diag = wait_frames_handled(client, n, timeout=30, procs=[node])
        assert diag['bad_frames'] == '0', diag['last_error']
        poses = client.messages(topic)
        stamps = [stamp_ns(m) for m in poses]
        assert len(poses) == int(diag['frames_processed']) >= n - 2
        assert len(set(stamps)) == len(stamps) and set(stamps) <= set(data['frames'])
        camera_to_base = RigidTransform.from_xyz_quat(
            data['config'].frames.camera_to_base_xyz, data['config'].frames.camera_to_base_quat)
        for msg in poses:
            assert msg.header.frame_id == 'base_link'
            frame, scene = data['frames'][stamp_ns(msg)]
            position, quat = pose_arrays(msg)
            check_against_truth(frame, scene, RigidTransform.from_xyz_quat(position, quat),
                                camera_to_base)
            best = offline[stamp_ns(msg)]['grasps'][0]
            np.testing.assert_allclose(position, best['position'], atol=1e-9)
            np.testing.assert_allclose(quat, best['quaternion'], atol=1e-9)
        # Subscribed, so the overlay and the markers were built, with the input stamps.
        debug = client.messages('/camera/grasp_perception_node/debug_image')
        assert debug and all(stamp_ns(m) in data['frames'] for m in debug)
        assert (debug[0].encoding, debug[0].width, debug[0].height) == ('rgb8', 640, 480)
        assert debug[0].header.frame_id == 'camera_color_optical_frame'
        for markers in client.messages('/camera/grasp_perception_node/markers'):
            arrows = [m for m in markers.markers[1:] if m.type == m.ARROW]
            assert markers.markers[0].action == markers.markers[0].DELETEALL
            assert len(arrows) == len(offline[stamp_ns(markers.markers[0])]['grasps'])

        # The service answers on the newest frame (the bag's last), whose result the
        # worker has published already: it is shared, not computed again.
        service = client.node.create_client(Trigger, '/camera/grasp_perception_node/'
                                            'compute_grasp')
        assert service.wait_for_service(timeout_sec=10)
        processed = node_diagnostics(client)['frames_processed']
        answer = client.call(service, Trigger.Request())
        assert answer.success, answer.message
        result = json.loads(answer.message)
        last = result['stamp_ns']  # the newest frame: the bag's last, unless it was lost
        assert last in data['frames'] and last >= max(stamps) and result['frame'] == 'base_link'
        ranked = offline[last]['grasps']
        assert len(result['grasps']) == len(ranked)
        for got, want in zip(result['grasps'], ranked):  # one grasp JSON for both
            assert got.keys() == want.keys()
            np.testing.assert_allclose(got['position'], want['position'], atol=1e-6)
            np.testing.assert_allclose(got['quaternion'], want['quaternion'], atol=1e-6)
        time.sleep(2.5)  # two diagnostics periods
        assert node_diagnostics(client)['frames_processed'] == processed
        published = client.messages(topic)[-1]
        assert stamp_ns(published) == last
        np.testing.assert_allclose(pose_arrays(published)[0], result['grasps'][0]['position'],
                                   atol=1e-6)
    finally:
        node.stop()
    assert 'Traceback' not in node.output()


def test_remaps_on_demand_mode_and_parameters(data, offline, client):
    """Remapped inputs, on-demand mode, camera-frame output, parameter validation."""
    ns = '/grasp_perception_node'
    topic = f'{ns}/grasp_pose'
    client.subscribe(topic, PoseStamped)
    node = Proc(node_command('--params-file', str(data['params']),
                             '-r', 'color/image_raw:=/cam2/rgb',
                             '-r', 'aligned_depth_to_color/image_raw:=/cam2/depth',
                             '-r', 'color/camera_info:=/cam2/info',
                             '-p', 'node.mode:=on_demand', '-p', 'node.service_timeout_s:=0.5',
                             '-p', "frames.target_frame:=''"),
                domain_id=DOMAIN, log_path=data['dir'] / 'node_remap.log')
    try:
        service = client.node.create_client(Trigger, f'{ns}/compute_grasp')
        assert service.wait_for_service(timeout_sec=30)
        answer = client.call(service, Trigger.Request())
        assert not answer.success and 'no frame received within 0.5 s on /cam2/rgb' in \
            answer.message

        remaps = [f'{old}:={new}' for old, new in zip(CAMERA_TOPICS, (
            '/cam2/rgb', '/cam2/depth', '/cam2/info'))]
        replay(data, 'replay_remap', '--topics', *CAMERA_TOPICS, '--rate', '4',
               *[arg for r in remaps for arg in ('--remap', r)])
        wait_until(lambda: int(node_diagnostics(client).get('frames_received', 0)) >= 1,
                   timeout=30, what='frames on the remapped topics', procs=[node])
        assert client.messages(topic) == []  # on demand: nothing without a request
        answer = client.call(service, Trigger.Request())
        assert answer.success, answer.message
        result = json.loads(answer.message)
        assert result['frame'] == 'camera_color_optical_frame'
        want = offline[result['stamp_ns']]['grasps'][0]
        np.testing.assert_allclose(result['grasps'][0]['position'], want['position_camera'],
                                   atol=1e-6)
        msg = wait_until(lambda: client.messages(topic), timeout=10, what='the pose',
                         procs=[node])[-1]
        assert msg.header.frame_id == 'camera_color_optical_frame'
        assert stamp_ns(msg) == result['stamp_ns']

        # Parameters: every config leaf declared, with its description and range.
        names = [name for name, _, _ in leaf_specs()]
        listed = client.call(client.node.create_client(
            ListParameters, f'{ns}/list_parameters'), ListParameters.Request())
        assert set(names) <= set(listed.result.names)
        described = client.call(client.node.create_client(
            DescribeParameters, f'{ns}/describe_parameters'),
            DescribeParameters.Request(names=['grasp.knn_k', 'suction.max_tilt_deg']))
        knn, tilt = described.descriptors
        assert knn.description and knn.integer_range[0].from_value == 3 \
            and knn.integer_range[0].to_value == 5000
        assert tilt.floating_point_range[0].to_value == 180.0

        set_client = client.node.create_client(SetParameters, f'{ns}/set_parameters')
        get_client = client.node.create_client(GetParameters, f'{ns}/get_parameters')

        def set_one(name, value):
            return client.call(set_client, SetParameters.Request(
                parameters=[parameter_msg(name, value)])).results[0]

        def get(name):
            value = client.call(get_client, GetParameters.Request(names=[name])).values[0]
            return {ParameterType.PARAMETER_INTEGER: value.integer_value,
                    ParameterType.PARAMETER_STRING: value.string_value,
                    ParameterType.PARAMETER_DOUBLE_ARRAY: list(value.double_array_value)
                    }[value.type]

        for name, value, reason in (
                ('grasp.knn_k', 2, 'out of range'),
                ('grasp.normal_method', 'ransac', "grasp.normal_method='ransac' is not one of"),
                ('workspace.min_xyz', [0.0, 0.0, 1.0], 'below workspace.max_xyz'),
                ('frames.camera_to_base_quat', [0.0, 0.0, 0.0, 0.0], 'is zero'),
                ('node.mode', 'sometimes', 'is not one of')):
            old = get(name)
            res = set_one(name, value)
            assert not res.successful and reason in res.reason, res.reason
            assert get(name) == old
        assert set_one('grasp.knn_k', 30).successful and get('grasp.knn_k') == 30
        # The pipeline was rebuilt with the new value and still answers.
        assert client.call(service, Trigger.Request()).success
    finally:
        node.stop()
    assert 'Traceback' not in node.output()


def test_invalid_start_parameters_stop_the_node(data):
    node = Proc(node_command('-p', 'grasp.normal_method:=ransac'), domain_id=DOMAIN,
                log_path=data['dir'] / 'node_invalid.log')
    try:
        assert node.wait(timeout=60) == 1
    finally:
        node.stop()
    assert "grasp.normal_method='ransac' is not one of" in node.output()


def test_replay_loops_at_rate_with_new_stamps(data, client):
    """The replayer in this process: --loop, --rate, --restamp, --qos sensor."""
    import threading
    import time

    from grasp_perception.ros.replay import BagPlayer
    from rclpy.qos import qos_profile_sensor_data

    color, depth = CAMERA_TOPICS[0], CAMERA_TOPICS[1]
    client.clear()
    stop = threading.Event()
    sent = []

    def on_publish(topic, raw, stamp):
        sent.append((topic, stamp))
        if len(sent) >= 2 * 3 * len(data['frames']):  # two passes of three topics
            stop.set()

    player = BagPlayer(client.node, data['bag'], rate=4.0, topics=CAMERA_TOPICS,
                       qos='sensor', restamp=True, on_publish=on_publish)
    try:
        for topic in (color, depth):
            client.subscribe(topic, Image, qos=qos_profile_sensor_data)
        client.subscribe(CAMERA_TOPICS[2], CameraInfo, qos=qos_profile_sensor_data)
        assert player.wait_for_subscribers(1, timeout_s=30)
        t0 = time.time_ns()
        player.play(loop=True, stop=stop)
    finally:
        player.close()
    assert len(sent) == 24
    stamps = [s for t, s in sent if t == color]
    # Frames 1 s apart in the bag, played at 4x: frame i of a pass is due i * 0.25 s after
    # the pass starts (load can only delay it); the first pass starts after t0, the second
    # one frame period after the first pass's last frame.
    steps = np.arange(4) * 250_000_000 - 1_000_000
    first, second = np.array(stamps[:4]), np.array(stamps[4:])
    assert np.all(first - t0 >= steps)
    assert np.all(second - first[-1] >= steps + 250_000_000)
    assert stamps == sorted(stamps) and len(set(stamps)) == 8 and stamps[0] >= t0
    assert [s for t, s in sent if t == depth] == stamps  # a frame keeps a common stamp
    wait_until(lambda: client.messages(color), timeout=10, what='restamped images')
    assert stamp_ns(client.messages(color)[0]) in stamps


def test_node_and_process_pair_and_grasp_alike_on_jittered_stamps(data, offline, client):
    """
    Depth stamped a few ms off its colour image: the node and ``process`` pair alike.

    One depth image is 30 ms off, beyond ``node.sync_slop_s`` (20 ms): neither pairs
    it. Another is 15 ms early and followed by a decoy (another scene's depth) 2 ms
    after the colour image: the first within the slop pairs at once, on the node as in
    ``process`` (:class:`grasp_perception.sync.ApproximateTimeSync`, in bag order).
    """
    from rosbags.rosbag2 import Writer

    ns = '/jitter'
    topics = {name: f'{ns}/{topic}' for name, topic in (
        ('color', 'color/image_raw'), ('depth', 'aligned_depth_to_color/image_raw'),
        ('info', 'color/camera_info'))}
    jitter_ms = (5, -5, -15, 30, -4)
    decoy_ms = {2: 2}
    scenes = [scene for _, scene in data['frames'].values()]
    bag = data['dir'] / 'jitter_bag'
    store = typestore()
    with Writer(bag, version=Writer.VERSION_LATEST) as writer:
        conns = {name: writer.add_connection(topic, 'sensor_msgs/msg/CameraInfo' if name ==
                                             'info' else 'sensor_msgs/msg/Image',
                                             typestore=store)
                 for name, topic in topics.items()}
        messages = []
        for i, jitter in enumerate(jitter_ms):
            scene = scenes[i % len(scenes)]
            stamp = T0_NS + i * 1_000_000_000
            depth_stamp = stamp + jitter * 1_000_000
            header = CODEC.header(stamp, 'camera_color_optical_frame')
            messages += [
                (stamp, 'info', CODEC.intrinsics_to_camera_info(scene.intrinsics, header)),
                (stamp, 'color', CODEC.rgb_to_image(scene.rgb, header)),
                (depth_stamp, 'depth', CODEC.depth_to_image(scene.depth, CODEC.header(
                    depth_stamp, 'camera_color_optical_frame')))]
            if i in decoy_ms:
                decoy_stamp = stamp + decoy_ms[i] * 1_000_000
                messages.append((decoy_stamp, 'depth', CODEC.depth_to_image(
                    scenes[(i + 1) % len(scenes)].depth, CODEC.header(
                        decoy_stamp, 'camera_color_optical_frame'))))
        for stamp, name, msg in sorted(messages, key=lambda m: m[0]):
            writer.write(conns[name], stamp, store.serialize_cdr(msg, msg.__msgtype__))
    unpaired = T0_NS + jitter_ms.index(30) * 1_000_000_000
    paired = {T0_NS + i * 1_000_000_000 for i in range(len(jitter_ms))} - {unpaired}

    out = data['dir'] / 'jitter_processed'
    run = subprocess.run([sys.executable, '-m', 'grasp_perception.cli', 'process', str(bag),
                          '-o', str(out), '--params-file', str(data['params']),
                          '--no-progress'], capture_output=True, text=True, timeout=300)
    assert run.returncode == 3, run.stderr  # a frame was skipped
    lines = [json.loads(line) for line in (out / 'grasps.jsonl').read_text().splitlines()]
    jittered = {line['stamp_ns']: line for line in lines if 'grasps' in line}
    assert set(jittered) == paired and all(jittered[s]['grasps'] for s in paired)
    assert [(line['stamp_ns'], line['reason']) for line in lines if 'error' in line] == [
        (unpaired, 'no depth image')]
    for stamp in paired & set(data['frames']):  # the same scenes as the unjittered bag
        np.testing.assert_allclose([g['position'] for g in offline[stamp]['grasps']],
                                   [g['position'] for g in jittered[stamp]['grasps']],
                                   atol=1e-9)

    poses_topic = f'{ns}/grasp_perception_node/grasp_poses'
    client.subscribe(poses_topic, PoseArray)
    client.subscribe('/diagnostics', DiagnosticArray)
    client.clear('/diagnostics')  # the nodes of the other tests are gone
    node = Proc(node_command('--params-file', str(data['params']), namespace=ns),
                domain_id=DOMAIN, log_path=data['dir'] / 'node_jitter.log')
    try:
        wait_until(lambda: node_diagnostics(client), timeout=30, what='the node', procs=[node])
        player = Proc(replay_command(bag, '--wait-subscribers', '1'), domain_id=DOMAIN,
                      log_path=data['dir'] / 'replay_jitter.log')
        try:
            assert player.wait(timeout=90) == 0, player.output()
        finally:
            player.stop()
        diag = wait_frames_handled(client, len(paired), timeout=60, procs=[node])
        assert diag['bad_frames'] == '0', diag['last_error']
        assert int(diag['frames_received']) <= len(paired)
        assert int(diag['sync_unpaired']) >= 3  # 30 ms apart (colour, depth), the decoy
        arrays = client.messages(poses_topic)
        assert len(arrays) == int(diag['frames_processed']) >= len(paired) - 1
        for msg in arrays:
            want = jittered[stamp_ns(msg)]['grasps']  # a stamp process paired too
            assert msg.header.frame_id == 'base_link' and len(msg.poses) == len(want)
            for pose, grasp in zip(msg.poses, want):
                p, q = pose.position, pose.orientation
                np.testing.assert_allclose([p.x, p.y, p.z], grasp['position'], atol=1e-6)
                np.testing.assert_allclose([q.x, q.y, q.z, q.w], grasp['quaternion'],
                                           atol=1e-6)
    finally:
        node.stop()
    assert 'Traceback' not in node.output()


def test_every_frame_arrives_without_a_profile_in_the_environment(data, client):
    """
    Node and replayer as a user starts them: no FASTRTPS_DEFAULT_PROFILES_FILE set.

    Each applies the shipped large-image profile itself; with Fast DDS's defaults, frames
    of this size were lost between the two processes (0 of 6 in one measurement).
    """
    client.subscribe('/diagnostics', DiagnosticArray)
    node = Proc(node_command('--params-file', str(data['params']), namespace='/plain'),
                domain_id=DOMAIN, log_path=data['dir'] / 'node_plain.log', profile=False)
    name = '/plain/grasp_perception_node'
    try:
        wait_until(lambda: node_diagnostics(client, name), timeout=30, what='the node',
                   procs=[node])
        remaps = [arg for topic in CAMERA_TOPICS
                  for arg in ('--remap', f'{topic}:={topic.replace("/camera/", "/plain/")}')]
        replay(data, 'replay_plain', '--topics', *CAMERA_TOPICS, '--rate', '2', *remaps,
               profile=False)
        n = len(data['frames'])
        diag = wait_until(lambda: int(node_diagnostics(client, name).get('frames_received', 0))
                          >= n and node_diagnostics(client, name), timeout=20,
                          what=f'all {n} frames', procs=[node])
        assert diag['frames_received'] == str(n) and diag['bad_frames'] == '0', diag
    finally:
        node.stop()
