"""
Damaged input for ``grasp-perception process`` and ``replay``: real rosbag2 files.

Bad frames are skipped and reported while the good ones are processed, a cut-off
mcap is read up to the damage, and neither command prints a traceback for a bag it
cannot read or for SIGTERM.
"""
import json
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

from grasp_perception import cli, offline
from grasp_perception.bag import BagCorruptError, BagFrame, CODEC, IMAGE_TYPE, INFO_TYPE
from grasp_perception.bag import read_rgbd_frames, typestore, write_rgbd_bag
from grasp_perception.config import PipelineConfig
from grasp_perception.ros.testing import private_domain_id, Proc, replay_command, ros_env
from grasp_perception.sim.scene import generate_scene
import numpy as np
import pytest

SEC = 1_000_000_000
COLOR = '/camera/color/image_raw'
DEPTH = '/camera/aligned_depth_to_color/image_raw'
INFO = '/camera/color/camera_info'
POSES = '/camera/grasp_perception_node/grasp_poses'


@pytest.fixture(scope='module')
def scene():
    return generate_scene(rng=105, difficulty='easy', n_objects=3, camera_height=0.8,
                          camera_jitter=False, noise=False)


def frame_messages(scene, stamp, *, color=None, depth=None, info=None):
    """``(topic, msgtype, stamp, message or raw bytes)`` of one frame; None = good."""
    header = CODEC.header(stamp, 'camera_color_optical_frame')
    good = {
        INFO: CODEC.intrinsics_to_camera_info(scene.intrinsics, header),
        COLOR: CODEC.rgb_to_image(scene.rgb, header),
        DEPTH: CODEC.depth_to_image(scene.depth, header)}
    for topic, change in ((INFO, info), (COLOR, color), (DEPTH, depth)):
        if change is not None:
            good[topic] = change(good[topic])
    return [(topic, INFO_TYPE if topic == INFO else IMAGE_TYPE, stamp, msg)
            for topic, msg in good.items()]


def write_bag(path, messages):
    from rosbags.rosbag2 import Writer
    store = typestore()
    with Writer(path, version=9) as writer:
        conns = {}
        for topic, msgtype, stamp, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            raw = msg if isinstance(msg, bytes) else store.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], stamp, raw)
    return path


def edit(**fields):
    def change(msg):
        for name, value in fields.items():
            setattr(msg, name, value(msg) if callable(value) else value)
        return msg
    return change


def grasp_stamps(bag):
    from rosbags.highlevel import AnyReader
    with AnyReader([bag], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == POSES]
        return [t for _, t, _ in reader.messages(connections=conns)]


def test_bad_frames_are_skipped_and_reported(tmp_path, scene, capsys):
    zeros = CODEC.image(np.zeros(scene.depth.shape, np.uint16), '16UC1', CODEC.header(5 * SEC, ''))
    bad = {  # stamp (s) -> (reason, changes); the frames between are good
        1: ('bad depth image', {'depth': edit(data=lambda m: m.data[:1000])}),
        3: ('bad colour image', {'color': edit(encoding='yuv422')}),
        5: ('no valid depth', {'depth': lambda m: zeros}),
        6: ('bad camera_info', {'info': edit(k=np.zeros(9))}),
        8: ('undecodable message', {'color': lambda m: b'\x00\x01\x00\x00garbage'}),
    }
    messages = []
    for s in range(1, 9):
        messages += frame_messages(scene, s * SEC, **(bad[s][1] if s in bad else {}))
    bag = write_bag(tmp_path / 'bag', messages)
    out = tmp_path / 'out'
    summary = offline.process_bag(bag, out, config=PipelineConfig(), progress=False)
    good = [2 * SEC, 4 * SEC, 7 * SEC]
    assert summary['frames'] == 3 and summary['frames_with_grasp'] == 3
    assert summary['skipped'] == {reason: 1 for reason, _ in bad.values()}
    assert summary['corrupt'] is None and summary['depth_topic'] == DEPTH
    lines = [json.loads(line) for line in (out / 'grasps.jsonl').read_text().splitlines()]
    assert sorted(line['stamp_ns'] for line in lines) == [s * SEC for s in range(1, 9)]
    for line in lines:
        stamp = line['stamp_ns'] // SEC
        if stamp in bad:
            assert line['reason'] == bad[stamp][0] and line['error'] and 'grasps' not in line
        else:
            assert line['grasps'] and 'error' not in line
    assert grasp_stamps(out / 'bag') == good
    # The command: a summary on stderr and exit status 3 (output written, frames skipped).
    assert cli.main(['process', str(bag), '-o', str(out), '--overwrite', '--no-progress']) == 3
    err = capsys.readouterr().err
    assert '3 frames processed' in err and '5 skipped' in err and '1 no valid depth' in err


def test_cut_off_mcap_gives_the_frames_before_the_damage(tmp_path, scene):
    frames = [BagFrame(stamp_ns=(i + 1) * SEC, rgb=scene.rgb, depth=scene.depth,
                       intrinsics=scene.intrinsics) for i in range(6)]
    good = write_rgbd_bag(tmp_path / 'good', frames)
    bag = shutil.copytree(good, tmp_path / 'cut')
    mcap = next(Path(bag).glob('*.mcap'))
    with open(mcap, 'r+b') as f:
        f.truncate(int(mcap.stat().st_size * 0.6))
    out = tmp_path / 'out'
    run = subprocess.run([sys.executable, '-m', 'grasp_perception.cli', 'process', str(bag),
                          '-o', str(out), '--no-progress'], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 3, run.stderr
    assert 'Traceback' not in run.stderr
    assert 'warning' in run.stderr and 'cut off' in run.stderr
    lines = [json.loads(line) for line in (out / 'grasps.jsonl').read_text().splitlines()]
    done = [line['stamp_ns'] for line in lines if 'grasps' in line]
    assert 1 <= len(done) < 6 and done == [(i + 1) * SEC for i in range(len(done))]
    # A colour image whose depth is past the cut is a skipped frame, the rest are lost.
    lost = 6 - len(lines)
    assert lost > 0 and f'{lost} frame(s) lost' in run.stderr
    assert grasp_stamps(out / 'bag') == done
    # The reader on its own: the same frames, then the error with the count lost.
    read = []
    with pytest.raises(BagCorruptError) as info:
        for frame in read_rgbd_frames(bag):
            read.append(frame.stamp_ns)
    assert read == done and info.value.lost == lost


def test_unreadable_bags_are_one_line_errors(tmp_path):
    noise = tmp_path / 'noise.mcap'
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    empty = tmp_path / 'empty'
    empty.mkdir()
    for bag in (noise, empty, tmp_path / 'missing'):
        run = subprocess.run([sys.executable, '-m', 'grasp_perception.cli', 'process',
                              str(bag), '-o', str(tmp_path / 'out'), '--no-progress'],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 1, run.stderr
        assert run.stderr.count('\n') == 1 and str(bag) in run.stderr, run.stderr


def test_replay_of_an_empty_or_missing_bag_is_a_one_line_error(tmp_path):
    empty = tmp_path / 'empty'
    empty.mkdir()
    for bag in (empty, tmp_path / 'missing'):
        run = subprocess.run(replay_command(bag), env=ros_env(private_domain_id(4)),
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 1, run.stderr
        assert 'Traceback' not in run.stderr
        assert run.stderr.count('\n') == 1 and str(bag) in run.stderr, run.stderr


def test_replay_stops_cleanly_on_sigterm(tmp_path, scene):
    frames = [BagFrame(stamp_ns=(i + 1) * SEC, rgb=scene.rgb, depth=scene.depth,
                       intrinsics=scene.intrinsics) for i in range(3)]
    bag = write_rgbd_bag(tmp_path / 'bag', frames)
    with Proc(replay_command(bag, '--rate', '0.05', '--progress', '1'),
              domain_id=private_domain_id(4), log_path=tmp_path / 'replay.log') as proc:
        deadline = time.monotonic() + 60
        while 'replay: ' not in proc.output():
            assert proc.popen.poll() is None and time.monotonic() < deadline, proc.output()
            time.sleep(0.1)
        proc.popen.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0, proc.output()
        assert 'Traceback' not in proc.output()
        assert 'messages, bag time' in proc.output()


def test_replay_options_show_their_defaults():
    import argparse
    from grasp_perception.ros import replay
    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    options = [a for a in parser._actions if a.option_strings and a.dest != 'help']
    assert options and all('default' in a.help for a in options)
