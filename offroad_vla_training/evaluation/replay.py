"""Play a bag over rclpy at its recorded timing, and record chosen topics into a new MCAP bag.

Like ``ros2 bag play`` (which has no wheels here): messages go out as the raw CDR bytes stored in
the bag (no deserialization), each at ``first_publish + (log_time - first_log_time) / rate``.
``--record`` writes what arrives on ``--record-topics`` (the planner's outputs, say) into a new
rosbag2 MCAP bag, with the receive time as log time. Without a bag it only records.

    python -m offroad_vla_training.replay drive/ --rate 2
    python -m offroad_vla_training.replay drive/ --topics /camera/image_raw \\
        --record out/ --record-topics /planner/path /planner/reasoning \\
        --wait-for /camera/image_raw /planner/path
    python -m offroad_vla_training.replay --record out/ --record-topics /odom --duration 10

``--clock`` also publishes ``rosgraph_msgs/Clock`` on ``/clock``: before each played message, its
log time, so nodes run with ``use_sim_time:=true`` see the bag's time (a replayed bag's old
stamps are then fresh to them; ``evaluate --through-node`` runs the planner node that way).

Step mode (``--step-topic T``): after each message on the gating topic (``--step-on``, default
the first image topic played) the player waits until one more message arrived on ``T``, or
``--step-timeout`` s; a marker (``std_msgs/Header`` with the gated message's stamp) goes to
``/replay/sent`` in the recording first, so outputs can be matched to inputs. Evaluation
through a node uses it so no frame is dropped however slow the planner is.

``--lead S``: the other topics are played up to S seconds of bag time ahead of the gating
topic: each gated message goes out only after everything logged up to S s after it. A node
that waits for data just after an image (the planner node waits for odometry
``SPEED_HALF_WINDOW_S`` after the image to measure the speed) then has it although step mode
holds the bag back while the node answers. ``/clock`` is not advanced by messages played ahead
(it never goes back), and the gated topic's lateness in the summary includes the lead.

DDS (DESIGN.md section 8): unless already set, discovery is limited to localhost, Fast DDS to
shared memory, and the domain is random, before rclpy is imported.
"""
from __future__ import annotations

import argparse
import collections
import importlib
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from offroad_vla_training.common.processes import loopback_env

SENT_TOPIC = '/replay/sent'
SENT_TYPE = 'std_msgs/msg/Header'
IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
# Sleep until this close to a deadline, then spin: time.sleep overshoots by ~0.1-1 ms.
SPIN_WAIT_S = 0.002


def message_class(msgtype: str):
    """``pkg/msg/Name`` -> the installed Python message class.

    Raises:
        ValueError: when the type name is malformed or its package is not installed.
    """
    parts = msgtype.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3:
        raise ValueError(f'message type must look like pkg/msg/Name, got {msgtype!r}')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'message type {msgtype!r} is not installed: {exc}') from None


def parse_topic_spec(spec: str):
    """``/topic`` or ``/topic:pkg/msg/Type`` -> (topic, type or None)."""
    topic, _, msgtype = spec.partition(':')
    return topic, (msgtype or None)


def load_stamps(path) -> set:
    """13-digit ms timestamps, one a line (a JSON list works too)."""
    text = Path(path).read_text().strip()
    if text.startswith('['):
        return {str(s) for s in json.loads(text)}
    return {line.strip() for line in text.splitlines() if line.strip()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='offroad_vla_replay', description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('bag', nargs='?', help='rosbag2 directory, .db3 or .mcap; omit to only record')
    p.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1)')
    p.add_argument('--topics', nargs='+', default=None, help='play only these topics')
    p.add_argument('--start-offset', type=float, default=0.0,
                   help='skip the first S seconds of the bag')
    p.add_argument('--duration', type=float, default=None,
                   help='play (or, without a bag, record) this many seconds of bag time')
    p.add_argument('--record', default=None, help='new MCAP bag directory (must not exist)')
    p.add_argument('--record-topics', nargs='+', default=[],
                   help='topics to record, each /name or /name:pkg/msg/Type')
    p.add_argument('--wait-for', nargs='+', default=[],
                   help='before playing, wait until these played topics have a subscriber and '
                        'these recorded topics a publisher')
    p.add_argument('--wait-timeout', type=float, default=30.0)
    p.add_argument('--delay', type=float, default=0.0, help='seconds to wait before playing')
    p.add_argument('--linger', type=float, default=0.5,
                   help='seconds to keep recording after the last message was played')
    p.add_argument('--step-topic', default=None,
                   help='step mode: after each gated message wait for one message here')
    p.add_argument('--step-on', default=None,
                   help='gating topic for step mode (default: the first image topic played)')
    p.add_argument('--step-timeout', type=float, default=30.0)
    p.add_argument('--lead', type=float, default=0.0,
                   help='play the other topics up to this many seconds of bag time ahead of '
                        'the gating topic (data a node waits for after each image)')
    p.add_argument('--stamps', default=None,
                   help='file of 13-digit ms stamps: gated messages with other stamps are not '
                        'played')
    p.add_argument('--clock', action='store_true',
                   help='publish /clock (rosgraph_msgs/Clock) with the played log times, for '
                        'nodes with use_sim_time')
    p.add_argument('--stats', default=None, help='write the run summary (JSON) here too')
    p.add_argument('--progress', action='store_true',
                   help='print a JSON line {"event": "step", "n": k} after each gated message')
    p.add_argument('--quiet', action='store_true')
    return p


class _Recorder:
    """Raw subscriptions written to a rosbags MCAP writer (thread-safe)."""

    def __init__(self, out: Optional[str]):
        self.lock = threading.Lock()
        self.counts: Dict[str, int] = {}
        self.cond = threading.Condition(self.lock)
        self.writer = None
        if out:
            from offroad_vla_training.data.bag_writer import BagWriter

            self.writer = BagWriter(out).__enter__()

    def callback(self, topic: str, msgtype: str):
        def on_message(data: bytes) -> None:
            now = time.time_ns()
            with self.cond:
                if self.writer is not None:
                    self.writer.write_raw(topic, msgtype, now, data)
                self.counts[topic] = self.counts.get(topic, 0) + 1
                self.cond.notify_all()
        return on_message

    def marker(self, stamp_ns: int, frame_id: str) -> None:
        if self.writer is None:
            return
        from offroad_vla_training.data.bag_writer import Messages

        msg = Messages(self.writer.store).header(stamp_ns, frame_id)
        with self.lock:
            self.writer.write(SENT_TOPIC, SENT_TYPE, time.time_ns(), msg)

    def wait_more(self, topic: str, than: int, timeout: float, stop: threading.Event) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while self.counts.get(topic, 0) <= than:
                left = deadline - time.monotonic()
                if left <= 0 or stop.is_set():
                    return False
                self.cond.wait(min(left, 0.1))
        return True

    def close(self) -> None:
        with self.lock:
            if self.writer is not None:
                self.writer.__exit__(None, None, None)
                self.writer = None


def _qos_for(node, topic: str, fallback_reliable: bool = True):
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

    reliable = fallback_reliable
    transient = False
    try:
        infos = node.get_publishers_info_by_topic(topic)
    except Exception:  # older rclpy: no graph QoS queries
        infos = []
    if infos:
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        transient = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                        for i in infos)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient
                      else DurabilityPolicy.VOLATILE)


def _publisher_qos(topic: str):
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

    static = topic == '/tf_static'
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if static
                      else DurabilityPolicy.VOLATILE)


def _say(opts, text: str) -> None:
    if not opts.quiet:
        print(text, flush=True)


def run(opts: argparse.Namespace) -> dict:
    """Play and/or record as ``opts`` says; returns the summary (also printed as JSON).

    Raises:
        ValueError: bad options (named), or a topic to wait for never appeared.
    """
    if opts.rate <= 0:
        raise ValueError(f'--rate must be > 0, got {opts.rate}')
    if not opts.lead >= 0:
        raise ValueError(f'--lead must be >= 0, got {opts.lead}')
    if opts.bag is None and not opts.record_topics:
        raise ValueError('give a bag to play, or --record-topics to record')
    if opts.record_topics and not opts.record and opts.bag is None:
        raise ValueError('recording without a bag needs --record OUT')
    loopback_env()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from offroad_vla_training.data.bags import header_stamp_ns, ms_timestamp, open_bag

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    source = open_bag(opts.bag) if opts.bag else None
    play_topics: Dict[str, str] = {}
    if source is not None:
        wanted = opts.topics or list(source.topics)
        missing = [t for t in wanted if t not in source.topics]
        if missing:
            raise ValueError(f'--topics {missing} not in {opts.bag}; it has '
                             f'{sorted(source.topics)}')
        play_topics = {t: source.topics[t] for t in wanted}
    stamps = load_stamps(opts.stamps) if opts.stamps else None
    gate = opts.step_on or next((t for t, m in play_topics.items() if m in IMAGE_TYPES), None)
    if (opts.step_topic or stamps is not None or opts.lead > 0) and source is not None \
            and gate is None:
        raise ValueError('step mode, --stamps and --lead need a gating topic (--step-on)')

    if opts.record and Path(opts.record).exists():
        raise ValueError(f'--record {opts.record} exists already; rosbag2 bags are never '
                         'overwritten')
    recorder = _Recorder(opts.record) if (opts.record or opts.step_topic) else None
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('offroad_vla_replay')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinning = threading.Event()
    spinning.set()

    def spin() -> None:
        while spinning.is_set():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin, name='replay_spin', daemon=True)
    spinner.start()
    summary: dict = {'bag': opts.bag, 'rate': opts.rate, 'published': {}, 'recorded': {},
                     'skipped_types': {}, 'step_timeouts': 0, 'late_ms': {}}
    try:
        publishers = {}
        for topic, msgtype in play_topics.items():
            try:
                publishers[topic] = node.create_publisher(message_class(msgtype), topic,
                                                          _publisher_qos(topic))
            except ValueError as exc:
                summary['skipped_types'][topic] = str(exc)
        clock = None
        if opts.clock and source is not None:
            from rosgraph_msgs.msg import Clock

            clock = (node.create_publisher(Clock, '/clock', 10), Clock())
        record_specs = [parse_topic_spec(s) for s in opts.record_topics]
        if opts.step_topic and opts.step_topic not in [t for t, _ in record_specs]:
            record_specs.append((opts.step_topic, None))
        subs = _subscribe(node, recorder, record_specs, opts, stop, summary['skipped_types'])
        _wait_for(node, publishers, subs, opts, stop)
        if opts.delay > 0:
            stop.wait(opts.delay)
        _say(opts, json.dumps({'event': 'playing' if source else 'recording'}))
        t_start = time.monotonic()
        if source is not None:
            _play(source, publishers, recorder, gate, stamps, opts, stop, summary,
                  header_stamp_ns, ms_timestamp, clock)
            if source.error:
                summary['bag_error'] = source.error
            end = time.monotonic() + opts.linger
            while time.monotonic() < end and not stop.is_set():
                time.sleep(0.02)
        else:
            end = float('inf') if opts.duration is None else t_start + opts.duration
            while time.monotonic() < end and not stop.is_set():
                time.sleep(0.02)
        summary['wall_s'] = time.monotonic() - t_start
    finally:
        spinning.clear()
        spinner.join(2.0)
        if recorder is not None:
            summary['recorded'] = dict(recorder.counts)
            recorder.close()
        if source is not None:
            source.close()
        node.destroy_node()
        rclpy.try_shutdown()
    summary['stopped_by_signal'] = stop.is_set()
    _say(opts, json.dumps(summary))
    if opts.stats:
        from offroad_vla_training.common.file_output import write_text_atomic  # numpy: late

        write_text_atomic(opts.stats, json.dumps(summary, indent=1))
    return summary


def _subscribe(node, recorder, specs, opts, stop, skipped) -> Dict[str, object]:
    """Raw subscriptions for the recorded topics; types from the spec or from discovery."""
    subs: Dict[str, object] = {}
    pending = dict(specs)
    deadline = time.monotonic() + opts.wait_timeout
    while pending and not stop.is_set():
        known = {name: types[0] for name, types in node.get_topic_names_and_types()}
        for topic, given in list(pending.items()):
            msgtype = given or known.get(topic)
            if msgtype is None:
                continue
            del pending[topic]
            try:
                cls = message_class(msgtype)
            except ValueError as exc:  # a type without Python bindings here: say, go on
                skipped[topic] = str(exc)
                continue
            subs[topic] = node.create_subscription(
                cls, topic, recorder.callback(topic, msgtype), _qos_for(node, topic), raw=True)
        if pending:
            if time.monotonic() > deadline:
                raise ValueError(f'recorded topics {sorted(pending)} never appeared '
                                 f'within {opts.wait_timeout:g} s; give their types as '
                                 '/name:pkg/msg/Type')
            time.sleep(0.05)
    return subs


def _wait_for(node, publishers, subs, opts, stop) -> None:
    deadline = time.monotonic() + opts.wait_timeout
    for topic in opts.wait_for:
        if topic not in publishers and topic not in subs:
            raise ValueError(f'--wait-for {topic}: neither played nor recorded (types '
                             'without Python bindings are skipped)')
    while not stop.is_set():
        waiting = [t for t in opts.wait_for
                   if (t in publishers and publishers[t].get_subscription_count() == 0)
                   or (t not in publishers and subs[t].get_publisher_count() == 0)]
        if not waiting:
            return
        if time.monotonic() > deadline:
            raise ValueError(f'--wait-for: no peer on {waiting} after {opts.wait_timeout:g} s')
        time.sleep(0.02)


def lead_order(messages, gate: Optional[str], lead_ns: int):
    """``(message, ahead, first log time)`` in play order: the messages (in log order) with
    each one on ``gate`` held back until every other message logged up to ``lead_ns`` after it
    has gone; ``ahead``: played before a gated message logged earlier."""
    held: collections.deque = collections.deque()
    first_log = None
    for msg in messages:
        if first_log is None:
            first_log = msg.log_ns
        if lead_ns <= 0 or msg.topic != gate:
            while held and msg.log_ns > held[0].log_ns + lead_ns:
                yield held.popleft(), False, first_log
            yield msg, bool(held), first_log
        else:
            held.append(msg)
    while held:
        yield held.popleft(), False, first_log


def _play(source, publishers, recorder, gate, stamps, opts, stop, summary, header_stamp_ns,
          ms_timestamp, clock=None) -> None:
    published = summary['published']
    lateness: Dict[str, List[float]] = {}
    t0 = None
    paused = 0.0
    horizon = -float('inf')  # the latest time a message played so far was due
    clock_ns = None
    start_ns = int(opts.start_offset * 1e9)
    stop_ns = None if opts.duration is None else start_ns + int(opts.duration * 1e9)
    lead_ns = int(round(getattr(opts, 'lead', 0.0) * 1e9))
    for msg, ahead, first_log in lead_order(source.messages(list(publishers)), gate, lead_ns):
        if stop.is_set():
            break
        rel = msg.log_ns - first_log
        if rel < start_ns:
            continue
        if stop_ns is not None and rel >= stop_ns:
            if ahead:  # gated messages before the end are still held
                continue
            break
        stamp = None
        if msg.topic == gate:
            stamp = header_stamp_ns(msg.data) or msg.log_ns
            if stamps is not None and ms_timestamp(stamp) not in stamps:
                continue
        if t0 is None:
            t0 = time.monotonic() - (rel - start_ns) / 1e9 / opts.rate
        target = t0 + (rel - start_ns) / 1e9 / opts.rate + paused
        while True:
            left = target - time.monotonic()
            if left <= 0 or stop.is_set():
                break
            time.sleep(left - SPIN_WAIT_S if left > SPIN_WAIT_S else 0)
        before = None
        if stamp is not None and opts.step_topic:
            before = recorder.counts.get(opts.step_topic, 0)
            recorder.marker(stamp, msg.topic)
        if clock is not None and not ahead and (clock_ns is None or msg.log_ns > clock_ns):
            # the bag's time, just before the message it belongs to (never going back)
            clock_ns = int(msg.log_ns)
            clock_pub, clock_msg = clock
            clock_msg.clock.sec, clock_msg.clock.nanosec = divmod(clock_ns, 1_000_000_000)
            clock_pub.publish(clock_msg)
        now = time.monotonic()
        publishers[msg.topic].publish(msg.data if isinstance(msg.data, bytes)
                                      else bytes(msg.data))
        lateness.setdefault(msg.topic, []).append(1e3 * (now - target))
        published[msg.topic] = published.get(msg.topic, 0) + 1
        horizon = max(horizon, target)
        if before is not None:
            if not recorder.wait_more(opts.step_topic, before, opts.step_timeout, stop):
                summary['step_timeouts'] += 1
            # Recorded timing resumes from here: the wait does not make later messages late
            # (counted from the latest message due, which is ahead of this one with --lead).
            paused += max(0.0, time.monotonic() - horizon)
        if stamp is not None and opts.progress:
            summary['gated'] = summary.get('gated', 0) + 1
            print(json.dumps({'event': 'step', 'n': summary['gated']}), flush=True)
    for topic, values in lateness.items():
        values.sort()
        summary['late_ms'][topic] = {'median': values[len(values) // 2],
                                     'max': values[-1]}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console script ``offroad_vla_replay``."""
    from offroad_vla_training.data.bags import BagReadError

    opts = build_parser().parse_args(argv)
    try:
        summary = run(opts)
    except (ValueError, FileNotFoundError, BagReadError) as exc:
        print(f'offroad_vla_replay: error: {exc}', file=sys.stderr)
        return 2
    return 1 if summary.get('bag_error') else 0
