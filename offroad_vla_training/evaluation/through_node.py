"""Predictions through ``planner_node`` over DDS (loopback only): the frames are replayed into
a node process in step mode and its Paths and descriptions recorded and matched to them."""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from offroad_vla_training.common.processes import Child, loopback_env
from offroad_vla_training.common.progress import progress_bar
from offroad_vla_training.data.frames import Frame
from offroad_vla_training.evaluation.prediction import Prediction, read_rgb

PATH_TOPIC = '/planner/path'
REASONING_TOPIC = '/planner/reasoning'
NODE_INPUT_TOPIC = '/camera/image_raw'


def write_frames_bag(frames: Sequence[Frame], path: Path, topic: str = NODE_INPUT_TOPIC) -> Path:
    """A bag of the frames' images (rgb8 Image at their own stamps), to replay into the node."""
    from offroad_vla_training.data.bag_writer import BagWriter, Messages

    with BagWriter(path) as bag:
        msgs = Messages(bag.store)
        for frame in frames:
            ns = int(frame.timestamp) * 1_000_000
            bag.write(topic, 'sensor_msgs/msg/Image', ns,
                      msgs.image(ns, read_rgb(frame.image_path)))
    return path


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
    stamp (the image's), texts by the frame sent last.
    """
    env = loopback_env(dict(os.environ))
    env['PYTHONUNBUFFERED'] = '1'
    work = Path(tempfile.mkdtemp(prefix='through_node_', dir=out))
    if source.get('kind') == 'bag':
        bag = Path(source['bag'])
        image_topic, image_type = source['image_topic'], source['image_type']
    else:
        bag = write_frames_bag(frames, work / 'input_bag')
        image_topic, image_type = NODE_INPUT_TOPIC, 'sensor_msgs/msg/Image'
    settings = node_topic_settings(image_topic, image_type)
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
    replay_cmd = [sys.executable, '-m', 'offroad_vla_training.replay', str(bag),
                  '--topics', image_topic, '--record', str(record), '--record-topics',
                  f'{PATH_TOPIC}:nav_msgs/msg/Path', f'{REASONING_TOPIC}:std_msgs/msg/String',
                  '--wait-for', image_topic, PATH_TOPIC, '--wait-timeout', str(args.node_timeout),
                  '--step-topic', REASONING_TOPIC, '--step-on', image_topic,
                  '--step-timeout', str(args.step_timeout), '--stamps', str(stamps),
                  '--rate', str(args.rate), '--linger', '1.0', '--progress', '--clock',
                  '--stats', str(work / 'replay_stats.json')]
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
            'answered': len(predictions)}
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
