"""Hostile camera messages interleaved with good frames: the fuzzer of the planner node.

    python test/helpers/fuzz.py --raw-topic /fuzz/raw/image \
        --compressed-topic /fuzz/jpeg/image/compressed --count 400 --rate 50 --log sent.jsonl

Every other message is a good frame (a grey level the scripted planner plans normally, in
rgb8 / bgr8 / rgba8 / mono16, or JPEG / PNG); the others cycle through ``RAW_KINDS`` or
``COMPRESSED_KINDS``: truncated and oversized JPEG/PNG headers, decompression bombs, wrong
step / encoding / size, huge claimed dimensions, random bytes, zero stamps. Each message is
logged as a JSON line ``{"stream", "i", "kind", "expect", "stamp"}`` where ``expect`` is the
node's rejection kind (``offroad_vla_planner.pixels.REJECT_KINDS`` + ``zero_stamp``) or
``planned``. Used by test_planner_node.py (a few hundred messages) and
benchmarks/bench_fuzz.py (tens of thousands, RSS before and after).
"""
import argparse
import array
import json
import os
import struct
import sys
import time
import zlib

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(1, os.path.dirname(os.path.dirname(HERE)))

import numpy as np  # noqa: E402

from scripted_planner import GOOD_MARKERS  # noqa: E402

# kind -> what the node must do with it
RAW_KINDS = {
    'bad_encoding': 'encoding', 'empty_encoding': 'encoding', 'bad_step': 'step',
    'short_data': 'data_size', 'long_data': 'data_size', 'huge_dims': 'size',
    'zero_dims': 'size', 'odd_yuv': 'size', 'zero_stamp': 'zero_stamp',
    'random_bytes': 'data_size',
}
COMPRESSED_KINDS = {
    'jpeg_huge_header': 'size', 'png_huge_header': 'size', 'png_bomb': 'size',
    'jpeg_truncated': 'truncated', 'jpeg_header_only': 'header',
    'png_truncated_header': 'header', 'random_bytes': 'container', 'gif': 'container',
    'empty': 'empty', 'zero_stamp': 'zero_stamp', 'png_corrupt_data': 'decode',
}
GOOD_RAW = ('rgb8', 'bgr8', 'rgba8', 'mono16')
GOOD_COMPRESSED = ('jpeg', 'png')


def _frame(width, height, level):
    return np.full((height, width, 3), level, dtype=np.uint8)


def good_raw(width, height, level, encoding):
    from sensor_msgs.msg import Image

    rgb = _frame(width, height, level)
    if encoding == 'rgb8':
        pixels = rgb
    elif encoding == 'bgr8':
        pixels = rgb[:, :, ::-1]
    elif encoding == 'rgba8':
        pixels = np.concatenate([rgb, np.full((height, width, 1), 255, np.uint8)], axis=2)
    else:  # mono16: level * 257 scales back to exactly level
        pixels = np.full((height, width), level * 257, '<u2').view(np.uint8)
    data = np.ascontiguousarray(pixels).tobytes()
    return Image(height=height, width=width, encoding=encoding, is_bigendian=0,
                 step=len(data) // height, data=array.array('B', data))


def good_compressed(width, height, level, fmt):
    from offroad_vla_planner.messages import rgb_to_compressed

    return rgb_to_compressed(_frame(width, height, level), fmt=fmt)


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return (struct.pack('>I', len(body)) + kind + body
            + struct.pack('>I', zlib.crc32(kind + body) & 0xFFFFFFFF))


def png_header(width, height, idat=b'') -> bytes:
    """A PNG whose IHDR claims ``width`` x ``height`` (8-bit RGB), with ``idat`` as data."""
    ihdr = struct.pack('>IIBBBBB', width, height, 8, 2, 0, 0, 0)
    return (b'\x89PNG\r\n\x1a\n' + _png_chunk(b'IHDR', ihdr) + _png_chunk(b'IDAT', idat)
            + _png_chunk(b'IEND', b''))


def jpeg_header(width, height, size=600) -> bytes:
    """A baseline JPEG header (SOI, APP0, DQT, SOF0 claiming width x height, DHT, SOS),
    padded with scan bytes to ``size`` and closed with EOI."""
    app0 = b'\xff\xe0' + struct.pack('>H', 16) + b'JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00'
    dqt = b'\xff\xdb' + struct.pack('>H', 67) + b'\x00' + bytes([1] * 64)
    sof = b'\xff\xc0' + struct.pack('>HBHHB', 11, 8, height, width, 1) + b'\x01\x11\x00'
    # One DC and one AC table with a single 1-bit code each (enough to parse).
    dht = (b'\xff\xc4' + struct.pack('>H', 2 + 17 + 1) + b'\x00' + bytes([1] + [0] * 15)
           + b'\x00')
    dht += b'\xff\xc4' + struct.pack('>H', 2 + 17 + 1) + b'\x10' + bytes([1] + [0] * 15) + b'\x00'
    sos = b'\xff\xda' + struct.pack('>HB', 8, 1) + b'\x01\x00\x00\x3f\x00'
    head = b'\xff\xd8' + app0 + dqt + sof + dht + sos
    return head + b'\x00' * max(0, size - len(head) - 2) + b'\xff\xd9'


def hostile_raw(kind, width, height, rng):
    from sensor_msgs.msg import Image

    msg = good_raw(width, height, GOOD_MARKERS[0], 'rgb8')
    if kind == 'bad_encoding':
        msg.encoding = str(rng.choice(['32FC1', 'yuv420', 'RGB9', 'jpeg', '16SC3']))
    elif kind == 'empty_encoding':
        msg.encoding = ''
    elif kind == 'bad_step':
        msg.step = msg.step - 1 - int(rng.integers(0, 3))
    elif kind == 'short_data':
        msg.data = msg.data[:-int(rng.integers(1, 64))]
    elif kind == 'long_data':
        msg.data = msg.data + array.array('B', bytes(int(rng.integers(1, 64))))
    elif kind == 'huge_dims':
        msg.width = msg.height = 60000
        msg.step = 3 * 60000
    elif kind == 'zero_dims':
        msg = Image(encoding='rgb8')
    elif kind == 'odd_yuv':
        msg = Image(height=height, width=width + 1, encoding='yuv422', step=2 * (width + 1),
                    data=array.array('B', bytes(2 * (width + 1) * height)))
    elif kind == 'random_bytes':  # random header numbers, random data that never fits them
        w, h = int(rng.integers(1, 200)), int(rng.integers(1, 200))
        step = 3 * w + int(rng.integers(0, 8))
        n = step * h + int(rng.integers(1, 100))
        msg = Image(height=h, width=w, encoding='rgb8', step=step,
                    data=array.array('B', rng.integers(0, 256, n, dtype=np.uint8).tobytes()))
    elif kind != 'zero_stamp':
        raise ValueError(f'unknown raw kind {kind!r}')
    return msg


def hostile_compressed(kind, width, height, rng):
    from sensor_msgs.msg import CompressedImage

    jpeg = bytes(good_compressed(width, height, GOOD_MARKERS[0], 'jpeg').data)
    png = bytes(good_compressed(width, height, GOOD_MARKERS[0], 'png').data)
    if kind == 'jpeg_huge_header':
        data = jpeg_header(60000, 60000, 600)
    elif kind == 'png_huge_header':
        data = png_header(30000, 30000)
    elif kind == 'png_bomb':  # plausible sides, far more pixels than 70 bytes hold
        data = png_header(4000, 4000)
    elif kind == 'jpeg_truncated':
        data = jpeg[:len(jpeg) // 2]
    elif kind == 'jpeg_header_only':
        data = jpeg[:30] + b'\xff\xd9'
    elif kind == 'png_truncated_header':
        data = png[:20]
    elif kind == 'random_bytes':
        data = bytes([int(rng.integers(0, 0x80))]) + rng.integers(
            0, 256, int(rng.integers(1, 4000)), dtype=np.uint8).tobytes()
    elif kind == 'gif':
        data = b'GIF89a' + bytes(200)
    elif kind == 'empty':
        data = b''
    elif kind == 'png_corrupt_data':  # a sound header and chunk CRCs, undecodable pixels
        data = png_header(width, height, b'\x78\x9c' + rng.integers(
            0, 256, 64, dtype=np.uint8).tobytes())
    elif kind == 'zero_stamp':
        data = jpeg
    else:
        raise ValueError(f'unknown compressed kind {kind!r}')
    return CompressedImage(format='jpeg' if data[:2] == b'\xff\xd8' else 'png',
                           data=array.array('B', data))


def schedule(stream: str, count: int, seed: int, width: int, height: int):
    """(kind, expect, message) for ``count`` messages of one stream: good frames and hostile
    ones alternating, hostile kinds in a shuffled cycle."""
    rng = np.random.default_rng(seed)
    kinds = RAW_KINDS if stream == 'raw' else COMPRESSED_KINDS
    order = list(kinds)
    out = []
    hostile = 0
    for i in range(count):
        if i % 2 == 0:
            level = GOOD_MARKERS[(i // 2) % len(GOOD_MARKERS)]
            if stream == 'raw':
                encoding = GOOD_RAW[(i // 2) % len(GOOD_RAW)]
                out.append((f'good_{encoding}', 'planned', good_raw(width, height, level,
                                                                    encoding)))
            else:
                fmt = GOOD_COMPRESSED[(i // 2) % len(GOOD_COMPRESSED)]
                out.append((f'good_{fmt}', 'planned',
                            good_compressed(width, height, level, fmt)))
            continue
        if hostile % len(order) == 0:
            rng.shuffle(order)
        kind = order[hostile % len(order)]
        hostile += 1
        build = hostile_raw if stream == 'raw' else hostile_compressed
        out.append((kind, kinds[kind], build(kind, width, height, rng)))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--raw-topic', default='')
    parser.add_argument('--compressed-topic', default='')
    parser.add_argument('--count', type=int, default=400, help='messages per stream')
    parser.add_argument('--rate', type=float, default=50.0, help='messages per second')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--width', type=int, default=64)
    parser.add_argument('--height', type=int, default=48)
    parser.add_argument('--log', required=True)
    parser.add_argument('--start-file', default='')
    parser.add_argument('--progress-file', default='',
                        help='write the number of messages sent here every 100 messages')
    opts = parser.parse_args()
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import CompressedImage, Image

    rclpy.init()
    node = rclpy.create_node('planner_fuzzer')
    streams = []
    for name, topic, msg_type in (('raw', opts.raw_topic, Image),
                                  ('compressed', opts.compressed_topic, CompressedImage)):
        if topic:
            # Built before publishing, so the rate does not wait on the builders; the
            # scheduled messages are reused cyclically beyond 2,000 per stream.
            plan = schedule(name, min(opts.count, 2000), opts.seed, opts.width, opts.height)
            streams.append((name, node.create_publisher(msg_type, topic, 10), plan))
    try:
        while any(pub.get_subscription_count() < 1 for _, pub, _ in streams):
            time.sleep(0.02)
        time.sleep(0.5)
        while opts.start_file and not os.path.exists(opts.start_file) and rclpy.ok():
            time.sleep(0.05)
        period = 1.0 / opts.rate
        t_begin = time.monotonic()
        with open(opts.log, 'w') as log:
            for i in range(opts.count):
                for name, pub, plan in streams:
                    kind, expect, msg = plan[i % len(plan)]
                    now = 0.0 if kind == 'zero_stamp' else time.time()
                    msg.header.stamp.sec = int(now)
                    msg.header.stamp.nanosec = int((now - int(now)) * 1e9)
                    msg.header.frame_id = 'camera'
                    pub.publish(msg)
                    log.write(json.dumps({'stream': name, 'i': i, 'kind': kind,
                                          'expect': expect, 'stamp': now}) + '\n')
                if opts.progress_file and (i + 1) % 100 == 0:
                    with open(opts.progress_file, 'w') as progress:
                        progress.write(str(i + 1))
                delay = t_begin + (i + 1) * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            log.flush()
        time.sleep(1.0)  # the last samples live in this participant's segment: keep it
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
