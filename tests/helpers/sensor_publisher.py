"""Publish the contract's sensor topics at a rate, like a sim or a car (tests only).

Each tick k publishes six images whose pixel [0, 0] holds (k % 256, k // 256, camera),
their CameraInfo, detections (+ markers), odometry and the clock; the camera rig and the
route are latched once. It prints 'tick k' after each tick. `--camera-size back=32x16`
publishes one camera's images and CameraInfo at another resolution (a mixed rig);
`--info-size back=32x16` only its CameraInfo (a CameraInfo that contradicts the images).

    python sensor_publisher.py --namespace /gsdrive --rate 10 --ticks 0   # 0: forever
"""

from __future__ import annotations

import argparse
import faulthandler
import signal
import threading
import time

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

from gsdrive_msgs_py.core import (
    Camera,
    CameraRig,
    Detections,
    EgoState,
    Route,
    Topics,
    nuscenes_rig,
)
from gsdrive_msgs_py.ros import codecs
from gsdrive_msgs_py.ros.contract import publisher_qos
from gsdrive_msgs_py.ros.typesupport import import_message_type


def _sizes(entries: list[str]) -> dict[str, tuple[int, int]]:
    """['back=32x16', ...] -> {'back': (32, 16)}."""
    out = {}
    for entry in entries:
        cam, _, size = entry.partition('=')
        w, _, h = size.partition('x')
        out[cam] = (int(w), int(h))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument('--namespace', default='/gsdrive')
    parser.add_argument('--rate', type=float, default=10.0)
    parser.add_argument('--ticks', type=int, default=0)
    parser.add_argument('--width', type=int, default=64)
    parser.add_argument('--height', type=int, default=32)
    parser.add_argument(
        '--camera-size',
        action='append',
        default=[],
        metavar='CAM=WxH',
        help='this camera at another resolution (repeatable)',
    )
    parser.add_argument(
        '--info-size',
        action='append',
        default=[],
        metavar='CAM=WxH',
        help="this camera's CameraInfo at another resolution (repeatable)",
    )
    args, ros_args = parser.parse_known_args()
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # conftest's Proc.stop on a hang
    # The stop signal only ends the loop: rclpy's own handler shuts the context down from
    # the signal, which can land inside a publish and crash it in C (exit -11, seen once in
    # a full run); here the loop ends first and the node then shuts down in order.
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('sensor_publisher')
    t = Topics(args.namespace)
    sizes, info_sizes = _sizes(args.camera_size), _sizes(args.info_size)
    rig = CameraRig(
        tuple(
            Camera(c.name, c.frame_id, c.intrinsics.scaled(*sizes[c.name]), c.T_ego_camera)
            if c.name in sizes
            else c
            for c in nuscenes_rig(args.width, args.height).cameras
        )
    )
    pubs = {}

    def pub(topic: str, msg) -> None:
        if topic not in pubs:
            pubs[topic] = node.create_publisher(type(msg), topic, publisher_qos(t, topic))
        pubs[topic].publish(msg)

    pub(t.camera_rig, codecs.rig_to_msg(rig, 1_000_000_000))
    pub(t.route, codecs.route_to_path(Route(1_000_000_000, np.array([[0.0, 0], [100.0, 0]]))))
    for cam in rig.cameras:  # create the per-tick publishers before announcing readiness
        pubs[t.image(cam.name)] = node.create_publisher(
            import_message_type('sensor_msgs/msg/Image'),
            t.image(cam.name),
            publisher_qos(t, t.image(cam.name)),
        )
    print('publisher ready', flush=True)  # noqa: T201 (the test reads it)
    period = 1.0 / args.rate
    k = 0
    next_t = time.monotonic()
    try:
        while not stop.is_set() and rclpy.ok() and (args.ticks == 0 or k < args.ticks):
            stamp = 1_000_000_000 + k * int(period * 1e9)
            for i, cam in enumerate(rig.cameras):
                size = (cam.intrinsics.height, cam.intrinsics.width)
                img = np.full((*size, 3), 80, dtype=np.uint8)
                img[0, 0] = (k % 256, k // 256, i)
                pub(t.image(cam.name), codecs.image_to_msg(img, stamp, cam.frame_id))
                info = (
                    cam.intrinsics.scaled(*info_sizes[cam.name])
                    if cam.name in info_sizes
                    else cam.intrinsics
                )
                pub(t.camera_info(cam.name), codecs.camera_info_to_msg(info, stamp, cam.frame_id))
            dets = Detections(
                stamp,
                center_m=[[8.0, 2.0, 0.8]],
                size_m=[[4.5, 1.9, 1.6]],
                yaw_rad=[0.0],
                velocity_mps=[[1.0, 0, 0]],
                category=['car'],
                track_id=[1],
                score=[1.0],
            )
            pub(t.detections, codecs.detections_to_msg(dets))
            pub(t.detection_markers, codecs.detections_to_markers(dets))
            pub(t.odometry, codecs.ego_to_odometry(EgoState(stamp, 0.5 * k, 0, 0, 5.0, 0)))
            pub(t.clock, codecs.clock_msg(stamp))
            print(f'tick {k}', flush=True)  # noqa: T201 (the test reads it)
            k += 1
            next_t += period
            stop.wait(max(0.0, next_t - time.monotonic()))
        stop.wait(0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # The stop signal shut the context down in the middle of a tick: a publish then
        # fails on the invalid context (seen once in a full run); that is the stop.
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
