"""Benchmark: six 448x256 rgb8 cameras + CameraInfo over ROS 2 between two processes.

A sender process publishes the contract's camera topics (publisher QoS of the sim) at
`--rate-hz` for `--duration-s`; this process receives them with the policy's subscriber
QoS and measures, per message, latency = receive time - header stamp, where the sender
stamps each message with the system clock right before publishing it. The `record`
executable records the same stream meanwhile; its CPU time over the stream is
`record_cpu_fraction` (1.0 = one core).

    source scripts/env.sh
    python bench/ros_transport.py --out artifacts/bench/ros_transport.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _cpu_seconds(pid: int) -> float:
    """utime + stime of a process (and its reaped children) [s], from /proc."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    ticks = sum(int(v) for v in fields[11:15])
    return ticks / os.sysconf('SC_CLK_TCK')


def run_sender(args: argparse.Namespace) -> None:
    import rclpy
    from sensor_msgs.msg import CameraInfo, Image

    from gsdrive_msgs_py.core import Topics, nuscenes_rig
    from gsdrive_msgs_py.ros import codecs
    from gsdrive_msgs_py.ros.contract import CAMERA_PUB_QOS

    rclpy.init()
    node = rclpy.create_node('bench_sender')
    t = Topics(args.namespace)
    rig = nuscenes_rig(args.width, args.height)
    img_pubs = {
        c.name: node.create_publisher(Image, t.image(c.name), CAMERA_PUB_QOS) for c in rig.cameras
    }
    info_pubs = {
        c.name: node.create_publisher(CameraInfo, t.camera_info(c.name), CAMERA_PUB_QOS)
        for c in rig.cameras
    }
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(
        p.get_subscription_count() < args.subscribers
        for p in (*img_pubs.values(), *info_pubs.values())
    ):
        time.sleep(0.05)
    time.sleep(1.0)  # let the other side finish matching in both directions
    rng = np.random.default_rng(0)
    images = {
        c.name: rng.integers(0, 256, (args.height, args.width, 3), dtype=np.uint8)
        for c in rig.cameras
    }
    period = 1.0 / args.rate_hz
    n_ticks = int(round(args.duration_s * args.rate_hz))
    print(f'sending {n_ticks}', flush=True)
    next_t = time.monotonic()
    for tick in range(n_ticks):
        for cam in rig.cameras:
            img = images[cam.name]
            img.reshape(-1)[:4] = np.frombuffer(np.uint32(tick).tobytes(), np.uint8)
            msg = codecs.image_to_msg(img, 0, cam.frame_id)
            info = codecs.camera_info_to_msg(cam.intrinsics, 0, cam.frame_id)
            # Stamp right before publishing: latency is the transport's, per message.
            msg.header.stamp = codecs.ns_to_stamp(time.time_ns())
            img_pubs[cam.name].publish(msg)
            info.header.stamp = codecs.ns_to_stamp(time.time_ns())
            info_pubs[cam.name].publish(info)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    print(f'sent {n_ticks}', flush=True)
    time.sleep(2.0)
    node.destroy_node()
    rclpy.try_shutdown()


def run_receiver(args: argparse.Namespace) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import CameraInfo, Image

    from gsdrive_msgs_py.core import CAMERA_NAMES, Topics
    from gsdrive_msgs_py.ros.codecs import stamp_to_ns
    from gsdrive_msgs_py.ros.contract import CAMERA_SUB_QOS

    rclpy.init()
    node = rclpy.create_node('bench_receiver')
    t = Topics(args.namespace)
    latencies_ms: list[float] = []
    frames: dict[int, int] = {}
    first_last = [None, None]
    lock = threading.Lock()

    def on_msg(msg) -> None:
        now = time.time_ns()
        stamp = stamp_to_ns(msg.header.stamp)
        with lock:
            latencies_ms.append((now - stamp) / 1e6)
            if isinstance(msg, Image):
                tick = int(np.frombuffer(memoryview(msg.data)[:4], np.uint32)[0])
                frames[tick] = frames.get(tick, 0) + 1
                if frames[tick] == len(CAMERA_NAMES):
                    first_last[0] = first_last[0] or now
                    first_last[1] = now

    for cam in CAMERA_NAMES:
        node.create_subscription(Image, t.image(cam), on_msg, CAMERA_SUB_QOS)
        node.create_subscription(CameraInfo, t.camera_info(cam), on_msg, CAMERA_SUB_QOS)
    executor = EventsExecutor() if args.executor == 'events' else SingleThreadedExecutor()
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()

    env = os.environ.copy()
    tmp = Path(tempfile.mkdtemp(prefix='gsdrive_bench_'))
    record_out = tmp / 'bench.mcap'
    recorder = None
    if not args.no_record:
        recorder = subprocess.Popen(
            [
                str(ROOT / 'ros_ws/install/gsdrive_msgs_py/lib/gsdrive_msgs_py/record'),
                '--ros-args',
                '-p',
                f'output:={record_out}',
                '-r',
                f'__ns:={args.namespace}',
                '-p',
                'source:=bench',
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    sender = subprocess.Popen(
        [
            sys.executable,
            __file__,
            '--role',
            'send',
            '--namespace',
            args.namespace,
            '--width',
            str(args.width),
            '--height',
            str(args.height),
            '--rate-hz',
            str(args.rate_hz),
            '--duration-s',
            str(args.duration_s),
            '--subscribers',
            str(1 if args.no_record else 2),
        ],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    line = sender.stdout.readline()
    n_ticks = int(line.split()[1])
    rec_cpu0 = _cpu_seconds(recorder.pid) if recorder else 0.0
    own_cpu0 = time.process_time()
    wall0 = time.monotonic()
    sender.stdout.readline()  # 'sent N'
    wall = time.monotonic() - wall0
    rec_cpu = (_cpu_seconds(recorder.pid) - rec_cpu0) if recorder else float('nan')
    own_cpu = time.process_time() - own_cpu0
    sender.wait(timeout=30)
    time.sleep(0.5)
    executor.shutdown()
    spin.join(timeout=5)
    node.destroy_node()
    rclpy.try_shutdown()
    record_messages = None
    if recorder is not None:
        recorder.send_signal(2)
        recorder.wait(timeout=30)
        from gsdrive_msgs_py.core.episode import iter_messages

        record_messages = sum(1 for _ in iter_messages(record_out, decode=False))
        record_out.unlink()

    sent = n_ticks * len(CAMERA_NAMES) * 2
    lat = np.asarray(latencies_ms)
    complete = sum(1 for v in frames.values() if v == len(CAMERA_NAMES))
    order = sorted(frames)
    incomplete_at = [i for i, s in enumerate(order) if frames[s] < len(CAMERA_NAMES)]
    span_s = ((first_last[1] - first_last[0]) / 1e9) if complete > 1 else float('nan')
    return {
        'benchmark': 'ros_transport',
        'width': args.width,
        'height': args.height,
        'cameras': len(CAMERA_NAMES),
        'rate_hz_target': args.rate_hz,
        'duration_s': round(wall, 3),
        'messages_sent': sent,
        'messages_received': int(lat.size),
        'delivered_fraction': round(lat.size / sent, 6),
        'frames_complete': complete,
        'frames_incomplete_at': incomplete_at[:20],
        'frames_missing': n_ticks - len(frames),
        'rate_hz': round((complete - 1) / span_s, 3) if complete > 1 else 0.0,
        'latency_ms_p50': round(float(np.percentile(lat, 50)), 3) if lat.size else None,
        'latency_ms_p95': round(float(np.percentile(lat, 95)), 3) if lat.size else None,
        'latency_ms_p99': round(float(np.percentile(lat, 99)), 3) if lat.size else None,
        'latency_ms_max': round(float(lat.max()), 3) if lat.size else None,
        'receiver_cpu_fraction': round(own_cpu / wall, 4),
        'record_cpu_fraction': round(rec_cpu / wall, 4) if recorder else None,
        'record_messages': record_messages,
        'record_delivered_fraction': (
            round(record_messages / sent, 6) if record_messages is not None else None
        ),
        'executor': args.executor,
        'qos': 'publisher RELIABLE keep_last(2); subscriber BEST_EFFORT keep_last(2)',
        'rmw': os.environ.get('RMW_IMPLEMENTATION', ''),
        'fastdds_profile': os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', ''),
        'machine': f'{platform.machine()} {os.cpu_count()} cpus',
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', type=Path, help='JSON output file')
    parser.add_argument('--role', choices=('receive', 'send'), default='receive')
    parser.add_argument('--namespace', default='/bench')
    parser.add_argument('--width', type=int, default=448)
    parser.add_argument('--height', type=int, default=256)
    parser.add_argument('--rate-hz', type=float, default=10.0)
    parser.add_argument('--duration-s', type=float, default=30.0)
    parser.add_argument('--subscribers', type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument(
        '--executor',
        choices=('events', 'single'),
        default='single',
        help='receiver executor (EventsExecutor hung at shutdown here)',
    )
    parser.add_argument('--no-record', action='store_true', help='skip the recorder')
    args = parser.parse_args()
    if args.role == 'send':
        run_sender(args)
        return
    result = run_receiver(args)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + '\n')


if __name__ == '__main__':
    main()
