"""
The node never stops silently: a real node process over DDS, driven by a test client.

Each test is one way the node used to fail without saying so: a worker thread killed
by its own logging, service calls queued behind each other or answered on a frame of
any age, plain-text failure answers, diagnostics two nodes could not be told apart by,
a log flooded by input that makes up new texts, and parameters accepted or rejected
without a usable reason.
"""
import dataclasses
import itertools
import json
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from grasp_perception.ros.testing import CameraPublisher, Client, FRAME_FATES, node_command
from grasp_perception.ros.testing import node_diagnostics, node_status, private_domain_id
from grasp_perception.ros.testing import parameter_msg, Proc, wait_until
from grasp_perception.sim.scene import generate_scene
import numpy as np
import pytest
from rcl_interfaces.srv import SetParameters
from std_srvs.srv import Trigger

DOMAIN = private_domain_id(1)
_stamps = itertools.count(1)


def next_stamp():
    return next(_stamps) * 100_000_000


@pytest.fixture(scope='module')
def scene():
    return generate_scene(rng=105, difficulty='easy', n_objects=4, camera_height=0.8,
                          camera_jitter=False, noise=False)


@pytest.fixture(scope='module')
def client():
    c = Client('robustness_client', domain_id=DOMAIN)
    c.subscribe('/diagnostics', DiagnosticArray)
    yield c
    c.close()


def start_node(tmp_path, name, *args, namespace=None):
    return Proc(node_command('-p', 'node.diagnostics_period_s:=0.2', *args, namespace=namespace),
                domain_id=DOMAIN, log_path=tmp_path / f'{name}.log')


def settled(client, name='grasp_perception_node'):
    """Diagnostics once every received frame is accounted for."""
    def done():
        d = node_diagnostics(client, name)
        if d and sum(int(d[k]) for k in FRAME_FATES) == int(d['frames_received']):
            return d
        return None
    return wait_until(done, timeout=30, what='the frames accounted for')


def send_and_settle(client, cam, frame, procs, name='grasp_perception_node'):
    """Publish one frame and wait until the node has received and accounted for it."""
    before = int(node_diagnostics(client, name).get('frames_received', 0))
    cam.send(*frame)
    wait_until(lambda: int(node_diagnostics(client, name).get('frames_received', 0)) > before,
               timeout=10, what='the frame', procs=procs)
    return settled(client, name)


def empty_bin(scene):
    """Return a flat, empty floor: it segments nothing, so it gives no grasp."""
    return dataclasses.replace(scene, depth=np.full_like(scene.depth, 0.8),
                               rgb=np.full_like(scene.rgb, 128))


def test_a_no_grasp_frame_then_a_bad_one_does_not_kill_the_worker(tmp_path, client, scene):
    """The logger's severity per call site once killed the worker: 0 of 10 good frames."""
    client.subscribe('/grasp_perception_node/grasp_pose', PoseStamped)
    node = start_node(tmp_path, 'worker')
    cam = CameraPublisher(client)
    try:
        cam.wait_for_node([node])
        wait_until(lambda: node_diagnostics(client), timeout=30, what='diagnostics',
                   procs=[node])
        yuv = CameraPublisher.frame(scene, next_stamp())
        yuv[0].encoding = 'yuv422'  # not a colour encoding the node reads
        for frame in (CameraPublisher.frame(empty_bin(scene), next_stamp()), yuv):
            send_and_settle(client, cam, frame, [node])
        stamps = []
        for _ in range(10):
            stamps.append(next_stamp())
            send_and_settle(client, cam, CameraPublisher.frame(scene, stamps[-1]), [node])
        poses = {p.header.stamp.sec * 10 ** 9 + p.header.stamp.nanosec
                 for p in client.messages('/grasp_perception_node/grasp_pose')}
        diag = settled(client)
        assert len(poses & set(stamps)) == int(diag['frames_processed']) - 1 >= 9, diag
        assert diag['frames_without_grasp'] == '1' and diag['bad_frames'] == '1', diag
        assert diag['internal_errors'] == '0', diag['last_internal_error']
        assert node_status(client).level == DiagnosticStatus.OK
    finally:
        node.stop()
    out = node.output()
    assert 'no valid grasp in the frame: no object segmented' in out
    assert "unsupported colour encoding 'yuv422'" in out
    assert 'Traceback' not in out and 'internal error' not in out


def call_all(client, services, calls_each):
    """Call every service ``calls_each`` times, all at once; the parsed answers."""
    answers, lock = [], threading.Lock()

    def caller(service):
        for _ in range(calls_each):
            answer = client.call(service, Trigger.Request(), timeout=60)
            with lock:
                answers.append((answer.success, json.loads(answer.message)))
    threads = [threading.Thread(target=caller, args=(s,)) for s in services]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    return answers


def test_concurrent_service_calls_share_one_computation(tmp_path, client, scene):
    ns = '/cell_a'
    node = start_node(tmp_path, 'service', '-p', 'node.mode:=on_demand',
                      '-p', 'node.service_max_age_s:=3.0', '-p', 'node.service_timeout_s:=0.5',
                      namespace=ns)
    cam = CameraPublisher(client, ns)
    name = f'{ns}/grasp_perception_node'
    try:
        services = [client.node.create_client(Trigger, f'{name}/compute_grasp')
                    for _ in range(10)]
        assert all(s.wait_for_service(timeout_sec=30) for s in services)
        # Before any frame: a JSON failure that names the topics, and a status that
        # names this node and its camera topic.
        ok, answer = call_all(client, services[:1], 1)[0]
        assert not ok and answer['reason'] == 'no_frame'
        assert f'{ns}/color/image_raw (0 msgs)' in answer['error']
        status = wait_until(lambda: node_status(client, name), timeout=10, what='status')
        assert status.name == f'{name}: grasp pipeline'
        assert status.hardware_id == f'{ns}/color/image_raw'

        cam.wait_for_node([node])
        stamp = next_stamp()
        cam.send(*CameraPublisher.frame(scene, stamp))
        wait_until(lambda: node_diagnostics(client, name).get('frames_received') == '1',
                   timeout=10, what='the frame', procs=[node])
        answers = call_all(client, services, 3)
        assert len(answers) == 30 and all(ok for ok, _ in answers), answers[:3]
        assert {a['stamp_ns'] for _, a in answers} == {stamp}
        assert len({json.dumps(a['grasps']) for _, a in answers}) == 1
        diag = settled(client, name)
        assert diag['frames_processed'] == '1', diag  # 30 answers, one computation

        # The frame grows old and no new one comes: the service says so, in JSON.
        wait_until(lambda: not call_all(client, services[:1], 1)[0][0], timeout=10,
                   what='the frame to grow too old', procs=[node])
        ok, answer = call_all(client, services[:1], 1)[0]
        assert not ok and answer['reason'] == 'stale_frame', answer
        assert 'node.service_max_age_s=3' in answer['error']
        # A bad frame: the answer gives the frame's own reason.
        bad = CameraPublisher.frame(scene, next_stamp(), color_encoding='bgr8')
        bad[0].encoding = 'yuv422'
        cam.send(*bad)
        wait_until(lambda: node_diagnostics(client, name).get('frames_received') == '2',
                   timeout=10, what='the bad frame', procs=[node])
        ok, answer = call_all(client, services[:1], 1)[0]
        assert not ok and answer['reason'] == 'bad_frame'
        assert "unsupported colour encoding 'yuv422'" in answer['error']
    finally:
        node.stop()
    assert 'Traceback' not in node.output()


def test_log_lines_stay_few_and_short_under_made_up_encodings(tmp_path, client, scene):
    node = start_node(tmp_path, 'flood', '-p', 'node.log_throttle_s:=60.0',
                      namespace='/flood')
    cam = CameraPublisher(client, '/flood')
    rng = np.random.default_rng(4)
    try:
        cam.wait_for_node([node])
        color, depth, info = CameraPublisher.frame(scene, next_stamp())
        for _ in range(60):
            color.header = depth.header = info.header = CameraPublisher.header(next_stamp())
            color.encoding = ''.join(rng.choice(list('abcdefghij'), 1000))
            try:
                send_and_settle(client, cam, (color, depth, info), [node],
                                '/flood/grasp_perception_node')
            except TimeoutError:
                pass  # lost in transport
        diag = settled(client, '/flood/grasp_perception_node')
        assert int(diag['bad_frames']) >= 40, diag
        assert len(diag['last_error']) < 400
    finally:
        node.stop()
    lines = [ln for ln in node.output().splitlines() if 'unsupported colour encoding' in ln]
    assert 1 <= len(lines) <= 2, lines[:5]
    assert all(len(ln) < 400 for ln in lines)


def test_parameter_mistakes_are_named(tmp_path, client):
    params = tmp_path / 'typo.yaml'
    params.write_text('/**:\n  ros__parameters:\n    grasp:\n      knn_kk: 30\n'
                      '    use_sim_time: false\n')
    node = start_node(tmp_path, 'typo', '--params-file', str(params), namespace='/typo')
    try:
        set_client = client.node.create_client(
            SetParameters, '/typo/grasp_perception_node/set_parameters')
        assert set_client.wait_for_service(timeout_sec=30)
        result = client.call(set_client, SetParameters.Request(
            parameters=[parameter_msg('grasp.knn_kk', 30)])).results[0]
        assert not result.successful
        assert result.reason == 'unknown parameter grasp.knn_kk (did you mean grasp.knn_k?)'
        result = client.call(set_client, SetParameters.Request(
            parameters=[parameter_msg('segmentation.segmenter', 'maskrcnn')])).results[0]
        assert not result.successful and 'set_parameters_atomically' in result.reason
    finally:
        node.stop()
    out = node.output()
    assert 'unknown parameter grasp.knn_kk (did you mean grasp.knn_k?): ignored' in out
    assert 'use_sim_time' not in out


@pytest.mark.parametrize('args, message', [
    (('-p', 'frames.target_frame:=world'), "frames.target_frame='world' cannot be resolved"),
    (('-p', 'frames.camera_to_base_quat:=[2.0, 0.0, 0.0, 0.0]'), 'not a unit quaternion'),
    (('-p', 'segmentation.sam.enabled:=true'), 'needs segmentation.segmenter: maskrcnn'),
    (('--params-file', '/no/such/params.yaml'),
     'cannot start: params file /no/such/params.yaml does not exist'),
])
def test_invalid_start_up_is_one_clear_line(tmp_path, args, message):
    node = Proc(node_command(*args), domain_id=DOMAIN, log_path=tmp_path / 'start.log')
    try:
        assert node.wait(timeout=60) == 1
    finally:
        node.stop()
    assert message in node.output() and 'Traceback' not in node.output()


def test_malformed_params_file_is_one_clear_line(tmp_path):
    params = tmp_path / 'bad.yaml'
    params.write_text('a: [\n')
    node = Proc(node_command('--params-file', str(params)), domain_id=DOMAIN,
                log_path=tmp_path / 'start.log')
    try:
        assert node.wait(timeout=60) == 1
    finally:
        node.stop()
    out = node.output()
    assert "cannot start: Couldn't parse params file" in out and 'Traceback' not in out


def test_stopping_mid_stream_is_quiet(tmp_path, client, scene):
    node = start_node(tmp_path, 'stop', namespace='/stop')
    cam = CameraPublisher(client, '/stop')
    stop = threading.Event()

    def stream():
        for stamp in itertools.count(10 ** 9, 33_000_000):
            if stop.is_set():
                return
            cam.send(*CameraPublisher.frame(scene, stamp))
            time.sleep(0.033)
    streamer = threading.Thread(target=stream)
    try:
        cam.wait_for_node([node])
        streamer.start()
        wait_until(lambda: int(node_diagnostics(client, '/stop/grasp_perception_node')
                               .get('frames_processed', 0)) >= 5,
                   timeout=30, what='frames processed', procs=[node])
        assert node.stop() == 0  # SIGINT while frames arrive and the worker is busy
    finally:
        stop.set()
        streamer.join(timeout=10)
        node.stop()
    out = node.output()
    assert 'internal error' not in out and 'Traceback' not in out, out[-2000:]
