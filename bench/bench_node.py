"""
Benchmark of grasp_perception_node fed a synthetic bag at 30 Hz over real DDS.

Runs the node as its own process and, in this process, replays a synthetic bag in a
loop at 30 Hz (header stamps rewritten to the publish time) and listens to
``~/grasp_pose`` and ``/diagnostics``. Reports: processed rate, end-to-end latency
(image stamp = publish time -> grasp pose received) median and p95, dropped frames,
the node's overhead beyond the pipeline (decoding, pairing, publishing, as the node
measures it), the same overhead measured here in isolation against the pipeline
alone on the same frames (the baseline), and the node's peak memory with its trend
(first vs last fifth of the run). Prints numbers only; nothing is asserted.

    .venv/bin/python bench/bench_node.py --seconds 300
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import tempfile
import threading
import time

import numpy as np


def make_bag(path: Path, scenes: int, seed: int, rate_hz: float) -> list:
    """Write ``scenes`` default-cell synthetic frames, 1/rate_hz apart; return the scenes."""
    from grasp_perception.bag import BagFrame, write_rgbd_bag
    from grasp_perception.sim.scene import generate_scene

    out = [generate_scene(rng=seed + i, difficulty='easy', camera_height=0.8,
                          camera_jitter=False) for i in range(scenes)]
    period = int(1e9 / rate_hz)
    write_rgbd_bag(path, [BagFrame(stamp_ns=1_000_000_000_000 + i * period, rgb=s.rgb,
                                   depth=s.depth, intrinsics=s.intrinsics)
                          for i, s in enumerate(out)])
    return out


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MiB)."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return float('nan')


def isolated_overhead(scenes: list, repeats: int = 20) -> dict:
    """
    Time the node's per-frame work beyond the pipeline, and the pipeline, in this process.

    ``decode``: deserialise both images and convert them to numpy; ``publish``: build
    and serialise the pose and the pose array (what publishing costs in Python);
    ``markers``: the marker array, built only while someone subscribes. Per 640x480
    frame, with no other load.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header

    from grasp_perception.pipeline import GraspPipeline
    from grasp_perception.ros import conversions as conv

    pipeline = GraspPipeline()
    times: dict[str, list] = {'decode': [], 'publish': [], 'markers': [], 'pipeline': []}
    for scene in scenes:
        header = Header(frame_id='camera_color_optical_frame')
        raw_c = serialize_message(conv.rgb_to_image(scene.rgb, header))
        raw_d = serialize_message(conv.depth_to_image(scene.depth, header))
        t = time.perf_counter()
        result = pipeline.process(scene.rgb, scene.depth, scene.intrinsics)
        times['pipeline'].append(time.perf_counter() - t)
        out = Header(frame_id='base_link')
        for _ in range(repeats):
            t0 = time.perf_counter()
            rgb = conv.image_to_rgb(deserialize_message(raw_c, Image))
            conv.image_to_depth(deserialize_message(raw_d, Image))
            t1 = time.perf_counter()
            if result.accepted:
                serialize_message(conv.pose_stamped(result.accepted[0], out, target='base'))
            serialize_message(conv.pose_array(result.accepted, out, target='base'))
            t2 = time.perf_counter()
            serialize_message(conv.markers(result.accepted, out, target='base'))
            t3 = time.perf_counter()
            times['decode'].append(t1 - t0)
            times['publish'].append(t2 - t1)
            times['markers'].append(t3 - t2)
        assert rgb.shape == scene.rgb.shape
    stats = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    total = np.add(times['decode'], times['publish'])
    stats['overhead_p95'] = 1e3 * float(np.percentile(total, 95))
    return stats


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=300.0, help='duration of the run')
    parser.add_argument('--rate', type=float, default=30.0, help='camera rate (Hz)')
    parser.add_argument('--scenes', type=int, default=10, help='distinct frames in the bag')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--domain', type=int, default=None, help='ROS_DOMAIN_ID')
    args = parser.parse_args()

    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped

    from grasp_perception.ros.replay import BagPlayer
    from grasp_perception.ros.testing import (Client, node_command, node_diagnostics,
                                              private_domain_id, Proc)

    work = Path(tempfile.mkdtemp(prefix='bench_node_'))
    scenes = make_bag(work / 'bag', args.scenes, args.seed, args.rate)
    baseline = isolated_overhead(scenes)
    domain = args.domain if args.domain is not None else private_domain_id(4)
    client = Client('bench_client', domain_id=domain)
    topic = '/camera/grasp_perception_node/grasp_pose'
    latencies: list[float] = []
    client.subscribe('/diagnostics', DiagnosticArray)

    def on_pose(msg: PoseStamped) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        latencies.append((time.time_ns() - stamp) * 1e-6)

    from rclpy.qos import QoSProfile, ReliabilityPolicy
    client.node.create_subscription(PoseStamped, topic, on_pose,
                                    QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    node = Proc(node_command(namespace='/camera'), domain_id=domain,
                log_path=work / 'node.log')
    stop = threading.Event()
    rss: list[tuple[float, float]] = []
    try:
        player = BagPlayer(client.node, work / 'bag', restamp=True)
        if not player.wait_for_subscribers(1, timeout_s=60):
            print('node did not subscribe:\n' + node.output(), file=sys.stderr)
            return 1
        thread = threading.Thread(target=player.play, kwargs={'loop': True, 'stop': stop},
                                  daemon=True)
        t0 = time.monotonic()
        thread.start()
        while time.monotonic() - t0 < args.seconds and node.popen.poll() is None:
            rss.append((time.monotonic() - t0, rss_mb(node.popen.pid)))
            time.sleep(1.0)
        elapsed = time.monotonic() - t0
        stop.set()
        thread.join(timeout=5)
        time.sleep(1.5)  # the last diagnostics
        diag = node_diagnostics(client)
        frames_sent = player.published // 3
        player.close()
    finally:
        stop.set()
        node.stop()
        client.close()

    lat = np.array(latencies[5:] or [np.nan])  # skip the warm-up frames
    mem = np.array([m for _, m in rss])
    fifth = max(len(mem) // 5, 1)
    print(f'grasp_perception_node at {args.rate:.0f} Hz for {elapsed:.0f} s, {os.cpu_count()} '
          f'CPUs, {args.scenes} distinct 640x480 frames')
    print(f'  frames sent          {frames_sent} ({frames_sent / elapsed:.1f} Hz)')
    print(f'  frames processed     {diag.get("frames_processed")} '
          f'({len(latencies) / elapsed:.2f} Hz of grasp poses received)')
    print(f'  frames dropped       {diag.get("frames_dropped")} by the node (newest wins), '
          f'{diag.get("sync_unpaired")} unpaired images, '
          f'{frames_sent - int(diag.get("frames_received", 0))} frames lost in transport')
    print(f'  latency stamp->pose  median {np.median(lat):.1f} ms, p95 '
          f'{np.percentile(lat, 95):.1f} ms')
    print(f'  pipeline in node     median {diag.get("pipeline_ms_median")} ms')
    print(f'  node overhead        median {diag.get("overhead_ms_median")} ms, p95 '
          f'{diag.get("overhead_ms_p95")} ms per frame (decode, pair, publish; under load)')
    over = baseline['decode'] + baseline['publish']
    print(f'  isolated overhead    median {over:.2f} ms (decode {baseline["decode"]:.2f}, '
          f'publish {baseline["publish"]:.2f}), p95 {baseline["overhead_p95"]:.2f} ms; '
          f'+{baseline["markers"]:.2f} ms with a markers subscriber; pipeline alone '
          f'{baseline["pipeline"]:.1f} ms (overhead/pipeline {over / baseline["pipeline"]:.3f})')
    print(f'  node memory          peak {mem.max():.0f} MiB; first fifth mean '
          f'{mem[:fifth].mean():.0f} MiB, last fifth mean {mem[-fifth:].mean():.0f} MiB')
    marks = np.arange(0.0, rss[-1][0] + 1e-9, 60.0)
    times = np.array([t for t, _ in rss])
    minutes = ', '.join(f'{mem[np.argmin(np.abs(times - m))]:.0f}' for m in marks)
    print(f'  node RSS per minute  {minutes} MiB')
    return 0


if __name__ == '__main__':
    sys.exit(main())
