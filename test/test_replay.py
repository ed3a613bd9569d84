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
    error -= np.median(error)  # the first message may have been a little late
    assert np.percentile(np.abs(error), 90) < 0.03, error
    assert np.abs(error).max() < 0.25, error
    span = got_sorted[-1] - got_sorted[0]
    assert abs(span - expected[-1]) < 0.1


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
