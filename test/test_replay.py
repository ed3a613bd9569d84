"""replay: a bag played over DDS reaches a subscriber in another process, every message, at the
recorded timing (rate-scaled); the subscriber is replay's own recorder, so recording is tested
too."""
import json
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bag_drives import write_arc_bag  # noqa: E402
from helpers.procs import Processes  # noqa: E402

from offroad_vla_training.data.bags import open_bag  # noqa: E402
from offroad_vla_training.evaluation.replay import build_parser, load_stamps, run  # noqa: E402

PY = sys.executable
TOPICS = {'/odom': 'nav_msgs/msg/Odometry', '/camera/image_raw': 'sensor_msgs/msg/Image'}


def _messages(path):
    with open_bag(path) as source:
        return [(m.topic, m.log_ns, bytes(m.data)) for m in source.messages(list(TOPICS))]


@pytest.mark.slow
@pytest.mark.ros
def test_replay_delivers_every_message_at_recorded_timing(tmp_path, ros_env):
    bag = tmp_path / 'drive'
    write_arc_bag(bag, duration=2.0)
    rate = 2.0
    with Processes(tmp_path, ros_env) as procs:
        procs.start('recorder', [PY, '-m', 'offroad_vla_training.replay', '--record',
                                 str(tmp_path / 'rec'), '--record-topics',
                                 *[f'{t}:{m}' for t, m in TOPICS.items()]])
        procs.wait_until(lambda: '"recording"' in procs.output('recorder'), 60,
                         'the recorder to subscribe')
        player = procs.start('player', [PY, '-m', 'offroad_vla_training.replay', str(bag),
                                        '--rate', str(rate), '--topics', *TOPICS,
                                        '--wait-for', *TOPICS, '--linger', '0.5',
                                        '--stats', str(tmp_path / 'stats.json')])
        assert player.wait(90) == 0, procs.output('player')
        code, _ = procs.stop('recorder', signal.SIGINT, timeout=20)
        assert code == 0, procs.output('recorder')
    stats = json.loads((tmp_path / 'stats.json').read_text())
    sent = _messages(bag)
    got = _messages(tmp_path / 'rec')
    assert stats['published'] == {'/odom': 101, '/camera/image_raw': 20}
    for topic in TOPICS:
        ours = [m for m in got if m[0] == topic]
        theirs = [m for m in sent if m[0] == topic]
        assert len(ours) == len(theirs), topic
        assert [m[2] for m in ours] == [m[2] for m in theirs], topic  # bytes unchanged, in order
    # Receive times against the recorded timing divided by the rate.
    recv = np.array([m[1] for m in got], dtype=np.float64) / 1e9
    sent_t = np.array([m[1] for m in sorted(sent, key=lambda m: m[1])], dtype=np.float64) / 1e9
    got_sorted = np.sort(recv)
    expected = (sent_t - sent_t[0]) / rate
    error = (got_sorted - got_sorted[0]) - expected
    error -= np.median(error)  # the first message may have been late
    # Most messages on time; none early (the pacing never runs ahead). A late minority is
    # allowed: a 2-core machine running the suite stalls a process for a few hundred ms at
    # times (CI once delivered the first message 0.32 s late), and the replay then catches up
    # instead of shifting every later message. Playing at 1x or as fast as possible puts the
    # median error near 0.25 s, and as fast as possible makes most messages early.
    assert np.median(np.abs(error)) < 0.03, error
    assert error.min() > -0.03, error
    assert np.abs(error).max() < 0.75, error


def test_options_are_checked(tmp_path):
    parser = build_parser()
    with pytest.raises(ValueError, match='rate'):
        run(parser.parse_args(['x', '--rate', '0']))
    with pytest.raises(ValueError, match='record'):
        run(parser.parse_args([]))
    (tmp_path / 's.txt').write_text('1700000000013\n1700000000113\n')
    assert load_stamps(tmp_path / 's.txt') == {'1700000000013', '1700000000113'}
    (tmp_path / 's.json').write_text('["1700000000013"]')
    assert load_stamps(tmp_path / 's.json') == {'1700000000013'}
    with pytest.raises(ValueError, match='--lead must be >= 0'):
        run(parser.parse_args(['x', '--lead', '-1']))


def test_lead_plays_the_other_topics_ahead_of_the_gated_images():
    """--lead: each image goes out only after the odometry logged up to the lead after it (a
    node waiting for odometry after the image has it while step mode holds the bag back);
    /clock follows the bag without those messages played ahead and never goes back."""
    from types import SimpleNamespace

    from offroad_vla_training.evaluation.replay import _play, lead_order

    def msg(topic, ms):
        return SimpleNamespace(topic=topic, log_ns=ms * 1_000_000, data=b'%d' % ms)

    # Images every 100 ms, odometry every 20 ms, from 0 to 300 ms (the bag's log order).
    bag = sorted([msg('/cam', ms) for ms in range(0, 301, 100)]
                 + [msg('/odom', ms) for ms in range(10, 301, 20)], key=lambda m: m.log_ns)
    played = list(lead_order(bag, '/cam', 150_000_000))
    assert sorted(m.log_ns for m, _, _ in played) == [m.log_ns for m in bag]
    assert {first for _, _, first in played} == {0}
    for i, (m, ahead, _) in enumerate(played):
        before = [p for p, _, _ in played[:i]]
        if m.topic == '/cam':  # everything up to 150 ms after it went first, nothing else
            assert {p.log_ns for p in before if p.topic == '/odom'} == {
                o.log_ns for o in bag if o.topic == '/odom' and o.log_ns <= m.log_ns + 150e6}
        else:
            assert ahead == any(c.log_ns < m.log_ns for c in bag if c.topic == '/cam'
                                and c not in before)
    assert list(lead_order(bag, '/cam', 0)) == [(m, False, 0) for m in bag]

    class Source:
        error = None

        def messages(self, topics):
            return iter(bag)

    out = []
    publishers = {t: SimpleNamespace(publish=lambda data, t=t: out.append(('pub', t, data)))
                  for t in ('/cam', '/odom')}
    clock_msg = SimpleNamespace(clock=SimpleNamespace(sec=0, nanosec=0))
    clock_pub = SimpleNamespace(publish=lambda m: out.append(
        ('clock', m.clock.sec * 1_000_000_000 + m.clock.nanosec)))
    opts = SimpleNamespace(start_offset=0.0, duration=None, lead=0.15, rate=50.0,
                           step_topic=None, progress=False)
    summary = {'published': {}, 'step_timeouts': 0, 'late_ms': {}}
    _play(Source(), publishers, None, '/cam', None, opts, SimpleNamespace(is_set=lambda: False),
          summary, lambda data: None, str, (clock_pub, clock_msg))
    assert [(t, d) for kind, t, d in (o for o in out if o[0] == 'pub')] == [
        (m.topic, m.data) for m, _, _ in played]
    clocks = [o[1] for o in out if o[0] == 'clock']
    assert clocks == sorted(clocks) and clocks[0] == 0
    # The clock before each image is the image's own time (the odometry ahead left it alone).
    for i, o in enumerate(out):
        if o[0] == 'pub' and o[1] == '/cam':
            assert out[i - 1] == ('clock', int(o[2]) * 1_000_000)
    assert summary['published'] == {'/cam': 4, '/odom': 15}
