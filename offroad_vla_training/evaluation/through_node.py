"""Predictions through ``planner_node`` over DDS (loopback only): the frames are replayed into
a node process in step mode and its Paths and descriptions recorded and matched to them.

An adapter trained with the vehicle's speed in its prompt (``ego_speed``) gets it in the node
from odometry, as on the vehicle: the bag's ``nav_msgs/Odometry`` topic (or, for ORAD-3D
frames, their sequences' poses written as odometry) is replayed with the images into the
node's ``odom_topic``, ``ODOMETRY_LEAD_S`` ahead of them, so the node finds the odometry after
each image that it measures the speed with while step mode holds the rest of the bag back.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from offroad_vla_planner.poses import DEFAULT_MAX_GAP_S, SPEED_HALF_WINDOW_S
from offroad_vla_training.common.processes import Child, loopback_env
from offroad_vla_training.common.progress import progress_bar
from offroad_vla_training.data.frames import Frame
from offroad_vla_training.evaluation.prediction import Prediction, read_rgb

PATH_TOPIC = '/planner/path'
REASONING_TOPIC = '/planner/reasoning'
NODE_INPUT_TOPIC = '/camera/image_raw'
ODOMETRY_TOPIC = '/odom'  # the odometry of ORAD-3D frames (their poses) in the frames bag
ODOMETRY_TYPE = 'nav_msgs/msg/Odometry'
# Odometry goes this far (bag time) ahead of the images: the node waits for a sample
# SPEED_HALF_WINDOW_S after the image and interpolates across gaps up to DEFAULT_MAX_GAP_S.
ODOMETRY_LEAD_S = SPEED_HALF_WINDOW_S + DEFAULT_MAX_GAP_S
# ORAD-3D poses kept before the first and after the last frame of a sequence (more than the
# speed's window and the gaps around it need).
ODOMETRY_MARGIN_S = 2 * ODOMETRY_LEAD_S


def write_frames_bag(frames: Sequence[Frame], path: Path, topic: str = NODE_INPUT_TOPIC,
                     odometry: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None
                     ) -> Path:
    """A bag of the frames' images (rgb8 Image at their own stamps), to replay into the node;
    with ``odometry`` ``(stamps_ns (M,), xyz (M, 3), quaternions x, y, z, w (M, 4))`` also
    ``nav_msgs/Odometry`` of base_link in odom on ``ODOMETRY_TOPIC``. Written in log order."""
    from offroad_vla_training.data.bag_writer import BagWriter, Messages

    items = [(int(frame.timestamp) * 1_000_000, 1, i) for i, frame in enumerate(frames)]
    if odometry is not None:
        items += [(int(ns), 0, i) for i, ns in enumerate(odometry[0])]
    with BagWriter(path) as bag:
        msgs = Messages(bag.store)
        for ns, kind, i in sorted(items):
            if kind:
                bag.write(topic, 'sensor_msgs/msg/Image', ns,
                          msgs.image(ns, read_rgb(frames[i].image_path)))
            else:
                bag.write(ODOMETRY_TOPIC, ODOMETRY_TYPE, ns,
                          msgs.odometry(ns, odometry[1][i], odometry[2][i]))
    return path


def orad_odometry(root, split: str, frames: Sequence[Frame]
                  ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The poses of the frames' ORAD-3D sequences (``poses.txt``, what their speeds were
    measured from) as odometry samples ``(stamps_ns, xyz, quaternions x, y, z, w)``, those
    within ``ODOMETRY_MARGIN_S`` of the sequence's frames.

    Raises:
        ValueError: a sequence has no readable poses, or two sequences overlap in time (one
            odometry stream cannot carry both).
    """
    from offroad_vla_training.data.orad3d import read_poses, rotation_from_rpy

    parts = []
    for sequence in sorted({frame.sequence for frame in frames}):
        path = Path(root) / split / sequence / 'poses.txt'
        try:
            poses = read_poses(path)
        except (OSError, ValueError) as exc:
            raise ValueError(f'no odometry for the speed of {split}/{sequence}: {path}: '
                             f'{exc}') from exc
        ns = poses.ts_ms.astype(np.int64) * 1_000_000
        frame_ns = [int(f.timestamp) * 1_000_000 for f in frames if f.sequence == sequence]
        margin = int(ODOMETRY_MARGIN_S * 1e9)
        keep = (ns >= min(frame_ns) - margin) & (ns <= max(frame_ns) + margin)
        if not keep.any():
            raise ValueError(f'no odometry for the speed of {split}/{sequence}: {path} has no '
                             'pose near its frames')
        parts.append((sequence, ns[keep], poses.xyz[keep],
                      rotation_from_rpy(poses.rpy_deg[keep]).as_quat()))
    parts.sort(key=lambda part: part[1][0])
    for before, after in zip(parts, parts[1:]):
        if after[1][0] <= before[1][-1]:
            raise ValueError(f'sequences {before[0]} and {after[0]} overlap in time: one '
                             'odometry stream (the node\'s speed) cannot carry both; evaluate '
                             'them one at a time')
    return (np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]),
            np.concatenate([p[3] for p in parts]).reshape(-1, 4))


def bag_odometry(source: dict) -> Tuple[str, str]:
    """``(topic, child frame)`` of the bag's odometry, which the frames' poses (and speeds)
    came from, for the node's ``odom_topic`` and ``frame_id``.

    Raises:
        ValueError: the bag's poses are not ``nav_msgs/Odometry`` (the node measures the
            speed from nothing else).
    """
    from offroad_vla_training.data.bags import open_bag

    topic, msgtype = source.get('pose_topic'), source.get('pose_type')
    if msgtype != ODOMETRY_TYPE:
        raise ValueError(f'the adapter has the vehicle speed in its prompt (ego_speed) and '
                         f'planner_node measures it from {ODOMETRY_TYPE}, but the bag\'s poses '
                         f'({topic}) are {msgtype}: evaluate it in-process')
    with open_bag(source['bag']) as bag:
        for raw in bag.messages([topic]):
            return topic, str(bag.decode(raw).child_frame_id).lstrip('/')
    return topic, ''


def node_topic_settings(image_topic: str, image_type: str) -> Dict[str, str]:
    """planner_node parameters that make it subscribe to ``image_topic`` of ``image_type``.

    Raises:
        ValueError: for a CompressedImage topic not ending in ``/compressed`` (the node always
            appends it).
    """
    if image_type.endswith('CompressedImage'):
        if not image_topic.endswith('/compressed'):
            raise ValueError(f'planner_node reads CompressedImage from <image_topic>/compressed; '
                             f'the bag topic {image_topic!r} does not end that way')
        return {'image_topic': image_topic[:-len('/compressed')], 'compressed': 'true'}
    return {'image_topic': image_topic, 'compressed': 'false'}


def predict_through_node(args: argparse.Namespace, frames: Sequence[Frame], source: dict,
                         out: Path) -> tuple:
    """Replay the frames' images into a planner_node process; ({key: Prediction}, info).

    The node runs with ``--model``/``--adapter``; replay runs in step mode (one frame, then
    wait for the node's answer), records ``/planner/path`` and ``/planner/reasoning`` and
    marks each frame it sent, so every answer is matched to its frame: Paths by their header
    stamp (the image's), texts by the frame sent last. For an ``ego_speed`` adapter
    (``args.ego_speed``, from its contract) the odometry goes along (the module docstring).
    """
    env = loopback_env(dict(os.environ))
    env['PYTHONUNBUFFERED'] = '1'
    work = Path(tempfile.mkdtemp(prefix='through_node_', dir=out))
    ego_speed = bool(getattr(args, 'ego_speed', False))
    odom_topic, child_frame = None, ''
    if source.get('kind') == 'bag':
        bag = Path(source['bag'])
        image_topic, image_type = source['image_topic'], source['image_type']
        if ego_speed:
            odom_topic, child_frame = bag_odometry(source)
    else:
        odometry = (orad_odometry(source['root'], source['split'], frames) if ego_speed
                    else None)
        bag = write_frames_bag(frames, work / 'input_bag', odometry=odometry)
        image_topic, image_type = NODE_INPUT_TOPIC, 'sensor_msgs/msg/Image'
        odom_topic = ODOMETRY_TOPIC if ego_speed else None
    settings = node_topic_settings(image_topic, image_type)
    if odom_topic is not None:
        settings['odom_topic'] = odom_topic
        if child_frame:  # the node takes odometry of its frame_id only
            settings['frame_id'] = child_frame
    # use_sim_time: the node's clock is the bag's (replay --clock), so old stamps are fresh.
    params = {'model': str(args.model), 'device': args.device, 'dtype': args.dtype,
              'path_topic': PATH_TOPIC, 'reasoning_topic': REASONING_TOPIC,
              'use_sim_time': 'true', **settings}
    # Only what the user gave: the node reads the same contract for everything else.
    given = getattr(args, 'given_settings', {})
    for name in ('mode', 'num_waypoints', 'decimals', 'image_max_pixels'):
        if name in given:
            params[name] = str(given[name])
    if args.adapter:
        params['adapter'] = str(args.adapter)
    if args.max_new_tokens:
        params['max_new_tokens'] = str(args.max_new_tokens)
    node_cmd = [sys.executable, '-m', 'offroad_vla_planner.node_entry', '--ros-args']
    for key, value in params.items():
        node_cmd += ['-p', f'{key}:={value}']
    stamps = work / 'stamps.txt'
    stamps.write_text(''.join(f'{f.timestamp}\n' for f in frames))
    record = work / 'recording'
    played = [image_topic] + ([odom_topic] if odom_topic is not None else [])
    replay_cmd = [sys.executable, '-m', 'offroad_vla_training.replay', str(bag),
                  '--topics', *played, '--record', str(record), '--record-topics',
                  f'{PATH_TOPIC}:nav_msgs/msg/Path', f'{REASONING_TOPIC}:std_msgs/msg/String',
                  '--wait-for', *played, PATH_TOPIC, '--wait-timeout', str(args.node_timeout),
                  '--step-topic', REASONING_TOPIC, '--step-on', image_topic,
                  '--step-timeout', str(args.step_timeout), '--stamps', str(stamps),
                  '--rate', str(args.rate), '--linger', '1.0', '--progress', '--clock',
                  '--stats', str(work / 'replay_stats.json')]
    if odom_topic is not None:
        replay_cmd += ['--lead', str(ODOMETRY_LEAD_S)]
    node = Child('planner_node', node_cmd, work / 'planner_node.log', env)
    replay = None
    try:
        replay = Child('replay', replay_cmd, work / 'replay.log', env)
        _follow(replay, node, len(frames), args)
        code = replay.proc.returncode
        if code not in (0, 1):
            raise RuntimeError(f'replay failed (exit {code}):\n{replay.output()}\n'
                               f'--- planner_node:\n{node.output()}')
    finally:
        if replay is not None:
            replay.stop()
        node.stop()
    stats = json.loads((work / 'replay_stats.json').read_text())
    predictions = read_node_recording(record, {f.timestamp: f.key for f in frames})
    info = {'replay': stats, 'node_command': node_cmd, 'workdir': str(work),
            'answered': len(predictions), 'odometry_topic': odom_topic}
    return predictions, info


def _follow(replay: Child, node: Child, total: int, args) -> None:
    """Wait for the replay to end (progress from its step lines); fail fast if the node dies."""
    bar = None
    bar = progress_bar(total, not args.no_progress, 'planning via node')
    seen = 0
    try:
        while replay.proc.poll() is None:
            if node.proc.poll() is not None:
                raise RuntimeError(f'planner_node exited with {node.proc.returncode}:\n'
                                   f'{node.output()}')
            steps = replay.output(tail=10**9).count('"event": "step"')
            if bar is not None and steps > seen:
                bar.update(steps - seen)
            seen = steps
            time.sleep(0.1)
    finally:
        if bar is not None:
            bar.close()


def read_node_recording(record: Path, keys_by_timestamp: Dict[str, str]
                        ) -> Dict[str, Prediction]:
    """Predictions from a recording of the node's outputs (see ``predict_through_node``)."""
    from offroad_vla_planner.trajectory import ros_to_model
    from offroad_vla_training.data.bags import ms_timestamp, open_bag
    from offroad_vla_training.evaluation.replay import SENT_TOPIC

    predictions: Dict[str, Prediction] = {}
    sent_at: Dict[str, int] = {}
    current = None
    with open_bag(record) as source:
        for raw in source.messages():
            msg = source.decode(raw)
            if raw.topic == SENT_TOPIC:
                current = ms_timestamp(int(msg.stamp.sec) * 1_000_000_000
                                       + int(msg.stamp.nanosec))
                sent_at[current] = raw.log_ns
            elif raw.topic == PATH_TOPIC:
                ts = ms_timestamp(int(msg.header.stamp.sec) * 1_000_000_000
                                  + int(msg.header.stamp.nanosec))
                key = keys_by_timestamp.get(ts)
                if key is None:
                    continue
                ros = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                                for p in msg.poses], dtype=np.float64).reshape(-1, 3)
                pred = predictions.setdefault(key, Prediction(None))
                pred.waypoints = ros_to_model(ros) if len(ros) else None
            elif raw.topic == REASONING_TOPIC and current is not None:
                key = keys_by_timestamp.get(current)
                if key is None:
                    continue
                pred = predictions.setdefault(key, Prediction(None))
                pred.raw_text = str(msg.data)
                if pred.raw_text.startswith('[no valid trajectory'):
                    pred.error = pred.raw_text.split(']', 1)[0].lstrip('[')
                    pred.description = pred.raw_text.split(']', 1)[-1].strip()
                else:
                    pred.description = pred.raw_text
                if current in sent_at:
                    pred.timings['node_latency_s'] = (raw.log_ns - sent_at[current]) / 1e9
    for pred in predictions.values():
        if pred.waypoints is None and pred.error is None:
            pred.error = 'no Path received'
    return predictions
