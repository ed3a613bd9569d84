"""What the node's threads share: the frame waiting for the worker, and the counters and
recent timings the diagnostics report (plain Python, no rclpy)."""
from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import List, Optional

from builtin_interfaces.msg import Time

from offroad_vla_planner import pixels

STATS_WINDOW_S = 5.0
# The node logs a recurring problem at most once per this many seconds.
LOG_THROTTLE_S = 5.0
# Why inputs were refused (pixels.REJECT_KINDS plus the node's own).
REJECT_KINDS = pixels.REJECT_KINDS + ('zero_stamp', 'exception')


@dataclass
class CameraFrame:
    """A camera message that passed the cheap checks, waiting for the worker."""

    msg: object          # the Image / CompressedImage message
    check: object        # pixels.RawLayout, or (data, pixels.CompressedHeader)
    stamp: Time
    received: float      # time.monotonic() when the message arrived
    check_s: float


class LatestSlot:
    """One-slot buffer: ``put`` replaces what the consumer has not taken yet (a drop)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item = None
        self._closed = False
        self.dropped = 0

    def put(self, item) -> bool:
        """Store ``item``; True when it replaced one that was never taken."""
        with self._cond:
            replaced = self._item is not None
            if replaced:
                self.dropped += 1
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float):
        """The newest item (removing it), or None after ``timeout`` s or once closed."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def clear(self) -> None:
        with self._cond:
            self._item = None

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class NodeStats:
    """Counters and recent timings, shared by the callbacks, the worker and the timer."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.received = 0
        self.inactive = 0
        self.rejected = dict.fromkeys(REJECT_KINDS, 0)
        self.planned = 0
        self.published = 0
        self.invalid = 0
        self.errors = 0
        self.too_old = 0
        self.no_pose = 0
        # Frames not planned: the planner needs the vehicle's speed and odometry gave none.
        self.no_speed = 0
        self.odom_rejected = 0
        self.last_rejection = ''
        self.last_error = ''
        self.last_invalid = ''
        self.last_received: Optional[float] = None
        self.last_frame_age_s = math.nan  # node clock - image stamp, at arrival
        self.last_valid_plan: Optional[float] = None
        # Frames that never reached the callback: gaps in the publisher's sequence numbers
        # (the depth-1 reader history was overwritten first, or the transport lost them).
        self.transport_dropped = 0
        self.last_sequence: Optional[int] = None
        # (done monotonic, image decode, preprocess, generate, planner total, node latency,
        # vision, prefill, token decode) seconds
        self.recent: deque = deque(maxlen=256)
        # (monotonic, received, failures) at each diagnostics report, for the error ratio
        self.history: deque = deque(maxlen=4096)

    def failures(self) -> int:
        return (sum(self.rejected.values()) + self.errors + self.invalid + self.too_old
                + self.no_pose + self.no_speed)

    def window(self, now: float) -> List[tuple]:
        return [r for r in self.recent if now - r[0] <= STATS_WINDOW_S]
