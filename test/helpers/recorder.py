"""A subscriber process: records the planner node's outputs as JSON lines.

    python test/helpers/recorder.py --out rec.jsonl [--path-topic ...] [--debug-topic ...]

Lines: ``{"topic": "ready"}`` once the node's Path publisher is discovered, then
``{"topic": "path", "stamp", "frame_id", "poses": [[x, y, z, qx, qy, qz, qw], ...],
"pose_stamps": [...]}`` (``path_local`` likewise with ``--local-path-topic``),
``{"topic": "markers", "stamp", "frame_id", "markers": [{"ns", "type", "action", "text",
"points", "colors"}]}``,
``{"topic": "reasoning", "data"}``, ``{"topic": "diagnostics", "level", "message",
"values": {...}}`` and, with ``--debug-topic``, ``{"topic": "debug", "stamp", "width",
"height", "encoding", "changed_pixels"}``; each with ``t`` = wall-clock receive time.
"""
import argparse
import json
import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import Image
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray


def stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--out', required=True)
    parser.add_argument('--path-topic', default='/planner/path')
    parser.add_argument('--reasoning-topic', default='/planner/reasoning')
    parser.add_argument('--diagnostics-topic', default='/diagnostics')
    parser.add_argument('--debug-topic', default='')
    parser.add_argument('--marker-topic', default='/planner/markers')
    parser.add_argument('--local-path-topic', default='')
    opts = parser.parse_args()
    rclpy.init()
    node = rclpy.create_node('planner_recorder')
    out = open(opts.out, 'w')

    def write(record: dict) -> None:
        record['t'] = time.time()
        out.write(json.dumps(record) + '\n')
        out.flush()

    def on_path(msg: Path, topic: str = 'path') -> None:
        poses = [[p.pose.position.x, p.pose.position.y, p.pose.position.z,
                  p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z,
                  p.pose.orientation.w] for p in msg.poses]
        write({'topic': topic, 'stamp': stamp_s(msg.header.stamp),
               'frame_id': msg.header.frame_id, 'poses': poses,
               'pose_stamps': [stamp_s(p.header.stamp) for p in msg.poses],
               'pose_frames': sorted({p.header.frame_id for p in msg.poses})})

    def on_markers(msg: MarkerArray) -> None:
        items = [{'ns': m.ns, 'type': m.type, 'action': m.action, 'text': m.text,
                  'stamp': stamp_s(m.header.stamp), 'frame_id': m.header.frame_id,
                  'points': [[p.x, p.y, p.z] for p in m.points],
                  'colors': [[c.r, c.g, c.b, c.a] for c in m.colors]} for m in msg.markers]
        write({'topic': 'markers', 'markers': items})

    def on_text(msg: String) -> None:
        write({'topic': 'reasoning', 'data': msg.data})

    def on_diag(msg: DiagnosticArray) -> None:
        for status in msg.status:
            write({'topic': 'diagnostics', 'level': status.level[0], 'name': status.name,
                   'message': status.message,
                   'values': {kv.key: kv.value for kv in status.values}})

    def on_debug(msg: Image) -> None:
        rgb = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3)
        # Frames from the scripted camera are one grey level: drawn pixels differ from it.
        changed = int(np.count_nonzero(np.any(rgb != rgb[0, 0], axis=2)))
        write({'topic': 'debug', 'stamp': stamp_s(msg.header.stamp), 'width': msg.width,
               'height': msg.height, 'encoding': msg.encoding, 'changed_pixels': changed})

    path_sub = node.create_subscription(Path, opts.path_topic, on_path, 100)
    node.create_subscription(String, opts.reasoning_topic, on_text, 100)
    node.create_subscription(DiagnosticArray, opts.diagnostics_topic, on_diag, 100)
    if opts.marker_topic:
        node.create_subscription(MarkerArray, opts.marker_topic, on_markers, 100)
    if opts.local_path_topic:
        node.create_subscription(Path, opts.local_path_topic,
                                 lambda m: on_path(m, 'path_local'), 100)
    if opts.debug_topic:
        node.create_subscription(Image, opts.debug_topic, on_debug, 10)
    ready = False
    try:
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.05)
            if not ready and path_sub.get_publisher_count() > 0:
                ready = True
                write({'topic': 'ready'})
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        out.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
