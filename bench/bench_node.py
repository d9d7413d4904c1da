"""
Benchmark and soak test of grasp_perception_node fed a synthetic bag at 30 Hz over DDS.

Runs the node as its own process and, in this process, replays a synthetic bag in a
loop at 30 Hz (header stamps rewritten to the publish time) and listens to
``~/grasp_pose`` and ``/diagnostics``. Reports: processed rate, end-to-end latency
(image stamp = publish time -> grasp pose received) median and p95, dropped frames,
the node's overhead beyond the pipeline (decoding, pairing, publishing, as the node
measures it), the same overhead measured here in isolation against the pipeline
alone on the same frames (the baseline), and the node's peak memory with its trend
(first vs last fifth of the run).

Soak: ``--service-clients N`` adds N std_srvs/Trigger clients of the node's
``~/compute_grasp`` (``/camera/grasp_perception_node/compute_grasp``) calling in a loop,
``--service-period`` s apart (0: back to back), from the first grasp pose to the end;
each call's wall latency, success and failure ``reason`` are recorded. Every
``--interval`` s a row of a time series is printed: node RSS and thread count,
poses received and their rate, end-to-end and service latency percentiles in the
interval. The summary adds the RSS slope and growth after ``--warmup`` s (a
least-squares line), thread count range, internal errors, the diagnostics levels seen,
worker deaths (restarts the node reported, or the node process ending), whether the
frame counters add up, and one ``targets:`` line per target of the soak (0 worker
deaths, counters consistent, RSS growth <= 5% after warm-up over 30 minutes at 30 Hz,
service p95 < 0.5 s with 10 concurrent clients on 2 cores), each met or missed.
Prints numbers only; nothing is asserted.

    .venv/bin/python bench/bench_node.py --seconds 300

The 30-minute soak:

    .venv/bin/python bench/bench_node.py --seconds 1800 --service-clients 10 --interval 60
"""
from __future__ import annotations

import argparse
from collections import Counter
import json
import os
from pathlib import Path
import sys
import tempfile
import threading
import time
from typing import Any

import numpy as np

#: Targets of the soak (see the module docstring).
TARGET_RSS_GROWTH_PCT = 5.0
TARGET_SOAK_S = 1800.0
TARGET_SERVICE_P95_MS = 500.0
TARGET_SERVICE_CLIENTS = 10
#: How long one service call may take before it counts as failed ('timeout').
CALL_TIMEOUT_S = 10.0
#: What the node's /diagnostics says when its watchdog restarted a dead worker.
WORKER_RESTART_MESSAGE = 'the worker thread had ended'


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


def proc_status(pid: int) -> tuple[float, int]:
    """Resident memory (MiB) and thread count of a process, from /proc/PID/status."""
    rss, threads = float('nan'), 0
    try:
        lines = Path(f'/proc/{pid}/status').read_text().splitlines()
    except OSError:  # the process has ended
        return rss, threads
    for line in lines:
        if line.startswith('VmRSS:'):
            rss = int(line.split()[1]) / 1024.0
        elif line.startswith('Threads:'):
            threads = int(line.split()[1])
    return rss, threads


def pct(values: Any, q: float) -> float:
    """Percentile ``q`` of ``values``; nan when there are none."""
    return float(np.percentile(values, q)) if len(values) else float('nan')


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


def failure_reason(message: str) -> str:
    """Return the ``reason`` key of a failed ~/compute_grasp answer (one-line JSON)."""
    try:
        answer = json.loads(message)
    except ValueError:
        return 'not JSON'
    if not isinstance(answer, dict):
        return 'not a JSON object'
    return str(answer.get('reason', 'no reason'))


class ServiceLoad:
    """
    ``clients`` std_srvs/Trigger clients of ``service``, each calling in a loop in a thread.

    ``calls`` holds ``(end_monotonic_s, latency_ms, success, reason)`` per call: the
    wall time from the request to the answer, and the answer's ``reason`` ('' on
    success, 'timeout' without an answer within CALL_TIMEOUT_S).
    """

    def __init__(self, client: Any, service: str, clients: int, period_s: float) -> None:
        """Create the clients on ``client``'s node (nothing is called yet)."""
        from rclpy.callback_groups import ReentrantCallbackGroup
        from std_srvs.srv import Trigger

        group = ReentrantCallbackGroup()
        self._client = client
        self._period_s = period_s
        self._srvs = [client.node.create_client(Trigger, service, callback_group=group)
                      for _ in range(clients)]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.calls: list[tuple[float, float, bool, str]] = []
        self.started_at: float | None = None

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until every client sees the service."""
        return all(srv.wait_for_service(timeout_sec=timeout_s) for srv in self._srvs)

    def start(self) -> None:
        """Start calling, from one thread per client."""
        self.started_at = time.monotonic()
        for i, srv in enumerate(self._srvs):
            thread = threading.Thread(target=self._loop, args=(srv,), name=f'caller_{i}',
                                      daemon=True)
            thread.start()
            self._threads.append(thread)

    def _loop(self, srv: Any) -> None:
        from std_srvs.srv import Trigger

        while not self._stop.is_set():
            t = time.monotonic()
            try:
                response = self._client.call(srv, Trigger.Request(), timeout=CALL_TIMEOUT_S)
                ok = bool(response.success)
                reason = '' if ok else failure_reason(response.message)
            except TimeoutError:
                ok, reason = False, 'timeout'
            except Exception as exc:  # a caller must keep calling; the error is a reason
                ok, reason = False, f'{type(exc).__name__} in the client'
            end = time.monotonic()
            self.calls.append((end, 1e3 * (end - t), ok, reason))
            if self._period_s > 0:
                self._stop.wait(self._period_s)

    def stop(self) -> None:
        """Stop calling; the calls in flight are answered (or time out) first."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=CALL_TIMEOUT_S + 2.0)


def rss_trend(samples: list, warmup_s: float) -> dict | None:
    """
    Least-squares line through the RSS samples ``(t, MiB, threads)`` after the warm-up.

    Returns its slope (MiB per minute), its values at the first and last sample after
    the warm-up, the growth between them (%) and that span (s); None with too few samples.
    """
    pts = np.array([(t, m) for t, m, _ in samples if t >= warmup_s and np.isfinite(m)])
    if len(pts) < 2 or pts[-1, 0] <= pts[0, 0]:
        return None
    slope, icept = np.polyfit(pts[:, 0], pts[:, 1], 1)
    first, last = slope * pts[0, 0] + icept, slope * pts[-1, 0] + icept
    return {'slope': 60.0 * slope, 'first': first, 'last': last,
            'growth': 100.0 * (last - first) / first, 'span': pts[-1, 0] - pts[0, 0]}


def node_statuses(client: Any, name: str = 'grasp_perception_node') -> list:
    """Every /diagnostics status of the node received so far, oldest first."""
    out = []
    for msg in client.messages('/diagnostics'):
        for status in msg.status:
            fqn = status.name.split(':', 1)[0]
            if fqn == name or fqn.rsplit('/', 1)[-1] == name:
                out.append(status)
    return out


def met(ok: bool | None) -> str:
    """Verdict of a target: met, missed or not measured (None)."""
    return 'not measured' if ok is None else ('met' if ok else 'missed')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--seconds', type=float, default=300.0, help='duration of the run')
    parser.add_argument('--rate', type=float, default=30.0, help='camera rate (Hz)')
    parser.add_argument('--scenes', type=int, default=10, help='distinct frames in the bag')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--domain', type=int, default=None, help='ROS_DOMAIN_ID')
    parser.add_argument('--service-clients', type=int, default=0,
                        help='concurrent ~/compute_grasp callers (default 0)')
    parser.add_argument('--service-period', type=float, default=0.2,
                        help='pause between the calls of one caller, s (0: back to back)')
    parser.add_argument('--interval', type=float, default=60.0,
                        help='period of the time series rows (s)')
    parser.add_argument('--warmup', type=float, default=None,
                        help='RSS samples before this (s) are left out of the slope '
                             '(default: 60 s or 20%% of the run, whichever is smaller)')
    args = parser.parse_args()
    warmup = args.warmup if args.warmup is not None else min(60.0, 0.2 * args.seconds)
    cpus = len(os.sched_getaffinity(0))

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PoseStamped

    from grasp_perception.ros.replay import BagPlayer
    from grasp_perception.ros.testing import (Client, FRAME_FATES, node_command,
                                              node_diagnostics, private_domain_id, Proc)

    work = Path(tempfile.mkdtemp(prefix='bench_node_'))
    scenes = make_bag(work / 'bag', args.scenes, args.seed, args.rate)
    baseline = isolated_overhead(scenes)
    domain = args.domain if args.domain is not None else private_domain_id(4)
    client = Client('bench_client', domain_id=domain)
    topic = '/camera/grasp_perception_node/grasp_pose'
    service_name = '/camera/grasp_perception_node/compute_grasp'
    poses: list[tuple[float, float]] = []  # (receive monotonic s, latency ms)
    client.subscribe('/diagnostics', DiagnosticArray)

    def on_pose(msg: PoseStamped) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        poses.append((time.monotonic(), (time.time_ns() - stamp) * 1e-6))

    from rclpy.qos import QoSProfile, ReliabilityPolicy
    client.node.create_subscription(PoseStamped, topic, on_pose,
                                    QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    load = (ServiceLoad(client, service_name, args.service_clients, args.service_period)
            if args.service_clients > 0 else None)
    node = Proc(node_command(namespace='/camera'), domain_id=domain,
                log_path=work / 'node.log')
    stop = threading.Event()
    samples: list[tuple[float, float, int]] = []  # (s since start, RSS MiB, threads)
    t0 = time.monotonic()

    def row(start: float, end: float) -> None:
        """Print the time series row of (start, end] s since the start."""
        rss, threads = samples[-1][1:]
        lat = [ms for t, ms in poses if start < t - t0 <= end]
        line = (f'  {end:9.0f} {rss:9.1f} {threads:8d} {len(lat):7d} '
                f'{len(lat) / max(end - start, 1e-9):7.2f} {pct(lat, 50):8.1f} '
                f'{pct(lat, 95):8.1f}')
        if load is not None:
            calls = [c for c in load.calls if start < c[0] - t0 <= end]
            ms = [c[1] for c in calls]
            ok = 100.0 * sum(c[2] for c in calls) / len(calls) if calls else float('nan')
            line += f' {len(calls):7d} {ok:6.1f} {pct(ms, 50):8.1f} {pct(ms, 95):8.1f}'
        print(line, flush=True)

    try:
        player = BagPlayer(client.node, work / 'bag', restamp=True)
        if not player.wait_for_subscribers(1, timeout_s=60):
            print('node did not subscribe:\n' + node.output(), file=sys.stderr)
            return 1
        if load is not None and not load.wait_ready(30.0):
            print(f'{service_name} did not appear:\n' + node.output(), file=sys.stderr)
            return 1
        thread = threading.Thread(target=player.play, kwargs={'loop': True, 'stop': stop},
                                  daemon=True)
        header = (f'  {"elapsed_s":>9} {"RSS_MiB":>9} {"threads":>8} {"poses":>7} '
                  f'{"pose_Hz":>7} {"e2e_p50":>8} {"e2e_p95":>8}')
        if load is not None:
            header += f' {"calls":>7} {"ok_%":>6} {"srv_p50":>8} {"srv_p95":>8}'
        print(f'time series every {args.interval:g} s (latencies in ms, within the interval):')
        print(header, flush=True)
        t0 = time.monotonic()
        thread.start()
        row_start, next_row = 0.0, args.interval
        while time.monotonic() - t0 < args.seconds and node.popen.poll() is None:
            now = time.monotonic() - t0
            samples.append((now, *proc_status(node.popen.pid)))
            # Callers start with the camera (the first pose), at the latest after 10 s.
            if load is not None and load.started_at is None and (poses or now >= 10.0):
                load.start()
            if now >= next_row:
                row(row_start, now)
                row_start, next_row = now, next_row + args.interval
            time.sleep(1.0)
        elapsed = time.monotonic() - t0
        node_rc = node.popen.poll()  # not None: the node died during the run
        samples.append((elapsed, *proc_status(node.popen.pid)))
        if elapsed - row_start >= 1.0:
            row(row_start, elapsed)
        if load is not None:
            load.stop()
        stop.set()
        thread.join(timeout=5)
        time.sleep(1.5)  # the last diagnostics
        diag = node_diagnostics(client)
        statuses = node_statuses(client)
        frames_sent = player.published // 3
        player.close()
    finally:
        stop.set()
        if load is not None:
            load.stop()
        node.stop()
        client.close()

    lat = np.array([ms for _, ms in poses[5:]] or [np.nan])  # skip the warm-up frames
    rss = [(t, m) for t, m, _ in samples if np.isfinite(m)] or [(0.0, float('nan'))]
    mem = np.array([m for _, m in rss])
    fifth = max(len(mem) // 5, 1)
    print(f'grasp_perception_node at {args.rate:.0f} Hz for {elapsed:.0f} s, {cpus} '
          f'CPUs, {args.scenes} distinct 640x480 frames')
    print(f'  frames sent          {frames_sent} ({frames_sent / elapsed:.1f} Hz)')
    print(f'  frames processed     {diag.get("frames_processed")} '
          f'({len(poses) / elapsed:.2f} Hz of grasp poses received)')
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

    # -- soak -------------------------------------------------------------------------
    service_p95 = None
    if load is not None:
        calls = load.calls
        ms = [c[1] for c in calls]
        ok = sum(c[2] for c in calls)
        span = t0 + elapsed - (load.started_at or t0)
        failures = Counter(c[3] for c in calls if not c[2])
        why = ', '.join(f'{n} {reason}' for reason, n in failures.most_common()) or 'none'
        service_p95 = pct(ms, 95)
        print(f'  service calls        {args.service_clients} clients, '
              f'{args.service_period:g} s apart: {len(calls)} calls '
              f'({len(calls) / max(span, 1e-9):.1f}/s over {span:.0f} s), '
              f'{100.0 * ok / max(len(calls), 1):.1f}% succeeded')
        print(f'  service latency      p50 {pct(ms, 50):.1f} ms, p95 {service_p95:.1f} ms, '
              f'max {max(ms, default=float("nan")):.1f} ms')
        print(f'  service failures     {why}')
    trend = rss_trend(samples, warmup)
    if trend is not None:
        print(f'  RSS after warm-up    slope {trend["slope"]:+.3f} MiB/min over '
              f'{trend["span"]:.0f} s after a {warmup:g} s warm-up; growth '
              f'{trend["growth"]:+.2f}% (line {trend["first"]:.1f} -> {trend["last"]:.1f} MiB)')
    else:
        print(f'  RSS after warm-up    too few samples after a {warmup:g} s warm-up')
    threads = [n for _, _, n in samples if n > 0] or [0]
    print(f'  node threads         min {min(threads)}, max {max(threads)} '
          f'(last {threads[-1]})')
    print(f'  internal errors      {diag.get("internal_errors")}')
    names = {DiagnosticStatus.OK: 'OK', DiagnosticStatus.WARN: 'WARN',
             DiagnosticStatus.ERROR: 'ERROR', DiagnosticStatus.STALE: 'STALE'}
    levels = Counter(names.get(bytes(s.level), repr(s.level)) for s in statuses)
    print('  diagnostics levels   ' + ', '.join(
        f'{name} {levels[name]}' for name in ('OK', 'WARN', 'ERROR', 'STALE'))
        + f' ({len(statuses)} statuses)')
    others = Counter(f'{names.get(bytes(s.level), "?")}: {s.message[:70]}' for s in statuses
                     if bytes(s.level) != DiagnosticStatus.OK)
    for message, n in others.most_common(3):
        print(f'                       {n} x {message}')
    restarts = sum(s.message.startswith(WORKER_RESTART_MESSAGE) for s in statuses)
    deaths = restarts + (node_rc is not None)
    print(f'  worker deaths        {deaths} ({restarts} restarts reported in /diagnostics; '
          + ('node process running to the end)' if node_rc is None
             else f'the node process exited with {node_rc} during the run)'))
    received = int(diag.get('frames_received', -1))
    fates = sum(int(diag.get(k, 0)) for k in FRAME_FATES)
    consistent = bool(diag) and 0 <= received - fates <= 1
    print(f'  frame counters       {" + ".join(FRAME_FATES)} = {fates} of {received} '
          f'received ({received - fates} in flight)')

    print(f'  targets: worker deaths {deaths} (want 0): {met(deaths == 0)}')
    print(f'  targets: frame counters {"consistent" if consistent else "inconsistent"} '
          f'(want their sum = frames_received, <= 1 in flight): {met(consistent)}')
    if trend is not None:
        short = (f'; short run: {trend["span"] / 60:.1f} of {TARGET_SOAK_S / 60:.0f} min'
                 if trend['span'] < TARGET_SOAK_S - args.interval else '')
        print(f'  targets: RSS growth {trend["growth"]:+.2f}% over {trend["span"] / 60:.1f} min '
              f'after warm-up at {args.rate:g} Hz (want <= {TARGET_RSS_GROWTH_PCT:g}% over '
              f'{TARGET_SOAK_S / 60:.0f} min at 30 Hz): '
              f'{met(trend["growth"] <= TARGET_RSS_GROWTH_PCT)}{short}')
    else:
        print(f'  targets: RSS growth (want <= {TARGET_RSS_GROWTH_PCT:g}% after warm-up): '
              f'{met(None)}')
    want = (f'want < {TARGET_SERVICE_P95_MS:.0f} ms with {TARGET_SERVICE_CLIENTS} clients '
            f'on 2 cores')
    if service_p95 is None:
        print(f'  targets: service p95 ({want}): {met(None)} (no --service-clients)')
    else:
        setup = ('' if args.service_clients == TARGET_SERVICE_CLIENTS and cpus == 2
                 else '; not the set-up of the target')
        print(f'  targets: service p95 {service_p95:.1f} ms with {args.service_clients} '
              f'clients on {cpus} CPUs ({want}): '
              f'{met(bool(service_p95 < TARGET_SERVICE_P95_MS))}{setup}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
