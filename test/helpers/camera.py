"""A scripted camera process: publishes Image or CompressedImage frames, good and malformed.

    python test/helpers/camera.py --topic /cam --rate 30 --duration 10 --log sent.jsonl \
        --sequence good,bad_step,raise

Each frame is one grey level (see ``scripted_planner`` for what the levels make the planner
do) or a malformed message of a named kind; the sequence repeats until ``--count`` frames or
``--duration`` seconds. Every frame is stamped with the wall clock at publish time and logged
as a JSON line ``{"i", "kind", "stamp"}``; with ``--camera-info`` a CameraInfo goes out before
each frame. Publishing starts once the node's subscription
is seen (``--wait-subscribers``), ``--settle`` seconds passed and, with ``--start-file``,
that file exists, so no frame is lost to discovery.
"""
import argparse
import array
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(1, os.path.dirname(os.path.dirname(HERE)))

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import ExternalShutdownException  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image  # noqa: E402

from offroad_vla_planner.messages import rgb_to_compressed, rgb_to_image  # noqa: E402
from scripted_planner import (GOOD_MARKERS, MARKER_INVALID, MARKER_RAISE,  # noqa: E402
                              MARKER_STALL, MARKER_WRONG_COUNT)

# Kinds the node must plan (the planner double decides the outcome) ...
PLANNED_KINDS = {'good': GOOD_MARKERS[0], 'good2': GOOD_MARKERS[1], 'good3': GOOD_MARKERS[2],
                 'raise': MARKER_RAISE, 'invalid': MARKER_INVALID,
                 'wrong_count': MARKER_WRONG_COUNT, 'stall': MARKER_STALL}
# ... and kinds it must reject before planning (zero_stamp: a good frame stamped 0).
BAD_RAW = ('bad_encoding', 'bad_step', 'short_data', 'long_data', 'empty', 'zero_stamp')
BAD_COMPRESSED = ('not_image', 'truncated_jpeg', 'corrupt_jpeg', 'empty', 'zero_stamp')


def frame(width: int, height: int, level: int) -> np.ndarray:
    return np.full((height, width, 3), level, dtype=np.uint8)


def build_message(kind: str, compressed: bool, width: int, height: int, fmt: str):
    """One message of ``kind`` (header left to the caller)."""
    if kind in PLANNED_KINDS or kind == 'zero_stamp':
        rgb = frame(width, height, PLANNED_KINDS.get(kind, GOOD_MARKERS[0]))
        if compressed:
            # good2 always goes as PNG, so one compressed stream carries both containers.
            return rgb_to_compressed(rgb, fmt='png' if kind == 'good2' else fmt)
        return rgb_to_image(rgb, encoding='bgr8' if kind == 'good2' else 'rgb8')
    if compressed:
        msg = CompressedImage(format='jpeg')
        good = bytes(rgb_to_compressed(frame(width, height, 40), fmt='jpeg').data)
        data = {'not_image': b'GIF89a' + bytes(200),
                'truncated_jpeg': good[:len(good) // 2],
                'corrupt_jpeg': good[:4] + bytes(range(256)) * 4 + b'\xff\xd9',
                'empty': b''}[kind]
        msg.data = array.array('B', data)
        return msg
    msg = rgb_to_image(frame(width, height, 40))
    if kind == 'bad_encoding':
        msg.encoding = '32FC1'
    elif kind == 'bad_step':
        msg.step = msg.step - 3
    elif kind == 'short_data':
        msg.data = msg.data[:-10]
    elif kind == 'long_data':
        msg.data = msg.data + array.array('B', bytes(10))
    elif kind == 'empty':
        msg = Image(encoding='rgb8')
    else:
        raise ValueError(f'unknown frame kind {kind!r}')
    return msg


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--topic', default='/camera/image_raw')
    parser.add_argument('--compressed', action='store_true')
    parser.add_argument('--format', default='jpeg', choices=('jpeg', 'png'))
    parser.add_argument('--rate', type=float, default=10.0)
    parser.add_argument('--count', type=int, default=0, help='frames; 0 = until --duration')
    parser.add_argument('--duration', type=float, default=0.0)
    parser.add_argument('--width', type=int, default=64)
    parser.add_argument('--height', type=int, default=48)
    parser.add_argument('--sequence', default='good')
    parser.add_argument('--log', required=True)
    parser.add_argument('--wait-subscribers', type=int, default=1)
    parser.add_argument('--settle', type=float, default=0.5)
    parser.add_argument('--start-file', default='',
                        help='wait for this file to exist before publishing (the test creates '
                             'it once the node reports this publisher as matched)')
    parser.add_argument('--camera-info', default='',
                        help='also publish CameraInfo (fx = fy = width, centred) on this topic')
    opts = parser.parse_args()
    kinds = opts.sequence.split(',')
    rclpy.init()
    node = rclpy.create_node('scripted_camera')
    msg_type = CompressedImage if opts.compressed else Image
    pub = node.create_publisher(msg_type, opts.topic, 10)
    info_pub = info = None
    if opts.camera_info:
        info_pub = node.create_publisher(CameraInfo, opts.camera_info, 10)
        f = float(opts.width)
        info = CameraInfo(width=opts.width, height=opts.height,
                          k=[f, 0.0, opts.width / 2, 0.0, f, opts.height / 2, 0.0, 0.0, 1.0])
        info.header.frame_id = 'camera'
    messages = {kind: build_message(kind, opts.compressed, opts.width, opts.height, opts.format)
                for kind in set(kinds)}
    try:
        while pub.get_subscription_count() < opts.wait_subscribers:
            time.sleep(0.02)
        time.sleep(opts.settle)
        while opts.start_file and not os.path.exists(opts.start_file) and rclpy.ok():
            if info_pub is not None:
                info_pub.publish(info)  # so the node has intrinsics before the first frame
            time.sleep(0.05)
        period = 1.0 / opts.rate
        t_begin = time.monotonic()
        i = 0
        with open(opts.log, 'w') as log:
            while rclpy.ok():
                if opts.count and i >= opts.count:
                    break
                if opts.duration and time.monotonic() - t_begin >= opts.duration:
                    break
                kind = kinds[i % len(kinds)]
                msg = messages[kind]
                now = 0.0 if kind == 'zero_stamp' else time.time()
                msg.header.stamp.sec = int(now)
                msg.header.stamp.nanosec = int((now - int(now)) * 1e9)
                msg.header.frame_id = 'camera'
                if info_pub is not None:
                    info.header.stamp = msg.header.stamp
                    info_pub.publish(info)
                pub.publish(msg)
                log.write(json.dumps({'i': i, 'kind': kind, 'stamp': now}) + '\n')
                log.flush()
                i += 1
                # Absolute deadlines, so the rate does not drift with publish time.
                delay = t_begin + i * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        time.sleep(1.0)  # the last samples live in this participant's segment: keep it
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
