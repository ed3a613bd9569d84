"""What the planner node reports on ``/diagnostics``: its counters and latencies, and the
health level they add up to (the rules: ``planner_node``'s module docstring).

:class:`NodeDiagnostics` is a part of :class:`~offroad_vla_planner.planner_node.PlannerNode`
(a mixin: it reads the node's counters, parameters and phase).
"""
from __future__ import annotations

import math
import time
from typing import Dict

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus

from offroad_vla_planner import messages
from offroad_vla_planner.node_state import LOG_THROTTLE_S, STATS_WINDOW_S


class NodeDiagnostics:
    """The diagnostics half of the planner node."""

    def diagnostic_values(self) -> Dict[str, object]:
        """The numbers the diagnostics report (also handy in tests and benchmarks)."""
        now = time.monotonic()
        s = self._stats
        with s.lock:
            recent = s.window(now)
            values = {
                'state': self._phase,
                'frames_received': s.received,
                'frames_planned': s.planned,
                'frames_dropped': self._slot.dropped + s.transport_dropped,
                # replaced by a newer frame while the planner was busy
                'frames_dropped_waiting': self._slot.dropped,
                # never reached the node (reader history overwritten or lost in transport)
                'frames_dropped_transport': s.transport_dropped,
                'frames_inactive': s.inactive,
                'inputs_rejected': sum(s.rejected.values()),
                **{f'rejected_{kind}': n for kind, n in s.rejected.items()},
                'planner_errors': s.errors,
                'invalid_trajectories': s.invalid,
                'plans_too_old': s.too_old,
                'plans_without_pose': s.no_pose,
                # not planned: an ego_speed planner and no speed from odometry
                'frames_without_speed': s.no_speed,
                'paths_published': s.published,
                'odometry_rejected': s.odom_rejected,
                'input_age_ms': 1e3 * s.last_frame_age_s,
                'since_valid_plan_s': (math.nan if s.last_valid_plan is None
                                       else now - s.last_valid_plan),
            }
            last = (s.last_rejection, s.last_error, s.last_invalid)
        since = self._active_since if self._active_since is not None else now
        span = min(STATS_WINDOW_S, max(now - since, 1e-3))
        values['plan_rate_hz'] = len(recent) / span
        # decode: the image message; vision / prefill / token_decode: the model's phases.
        for i, key in enumerate(('decode', 'preprocess', 'generate', 'total', 'node', 'vision',
                                 'prefill', 'token_decode'), 1):
            column = [r[i] for r in recent if not math.isnan(r[i])]
            values[f'latency_{key}_ms'] = 1e3 * float(np.mean(column)) if column else math.nan
        values['last_rejection'], values['last_error'], values['last_invalid'] = last
        io = self._io
        values['input_topic'] = self._topic
        values['input_publishers'] = io.image.get_publisher_count() if io is not None else 0
        values['odometry_publishers'] = (io.odom.get_publisher_count()
                                         if io is not None and io.odom is not None else 0)
        values['output_frame'] = self._out_frame()
        values['planner'] = type(self._planner).__name__ if self._planner is not None else ''
        values['model'] = (self._params['model'] if self._planner is not None
                           and self._planner is not self._given_planner else '')
        return values

    def health(self, values: Dict[str, object]) -> tuple:
        """(level, message) for the diagnostics values (see the module docstring)."""
        now = time.monotonic()
        p = self._params
        s = self._stats
        with s.lock:
            last_received = s.last_received
            last_valid = s.last_valid_plan
            received, failures = s.received, s.failures()
            s.history.append((now, received, failures))
            while len(s.history) > 2 and now - s.history[1][0] >= STATS_WINDOW_S:
                s.history.popleft()
            t_old, received_old, failures_old = s.history[0]
        phase = self._phase
        if phase == 'failed':
            return DiagnosticStatus.ERROR, f'model load failed: {self.fatal}'
        if phase == 'loading':
            return (DiagnosticStatus.WARN, f'loading the planner ({now - self._phase_since:.0f} s)'
                    f'; not planning yet')
        if phase != 'active':
            return DiagnosticStatus.OK, f'{phase} (lifecycle): not planning'
        arriving = last_received is not None and now - last_received <= STATS_WINDOW_S
        since_valid = now - (last_valid if last_valid is not None else self._active_since)
        limit = float(p['no_plan_error_s'])
        if arriving and limit > 0 and since_valid > limit:
            reason = values['last_invalid'] or values['last_error'] or values['last_rejection']
            return (DiagnosticStatus.ERROR,
                    f'no valid plan for {since_valid:.1f} s while images arrive'
                    + (f' (last problem: {reason})' if reason else ''))
        if not arriving:
            return DiagnosticStatus.WARN, f'no images on {self._topic}'
        warnings = []
        min_rate = float(p['min_plan_rate_hz'])
        if min_rate > 0 and now - self._active_since >= STATS_WINDOW_S \
                and values['plan_rate_hz'] < min_rate:
            warnings.append(f'plan rate {values["plan_rate_hz"]:.2f} Hz < {min_rate:g} Hz')
        max_age = float(p['max_frame_age_s'])
        age_s = values['input_age_ms'] / 1e3
        if max_age > 0 and math.isfinite(age_s) and age_s > max_age:
            warnings.append(f'input images are {age_s:.2f} s old on arrival '
                            f'(max_frame_age_s {max_age:g})')
        inputs = received - received_old
        ratio = (failures - failures_old) / inputs if inputs > 0 else 0.0
        values['error_ratio'] = ratio
        if inputs > 0 and ratio > float(p['max_error_ratio']):
            last = values['last_invalid'] or values['last_rejection'] or values['last_error']
            warnings.append(f'{ratio:.0%} of the last {inputs} inputs failed (last: {last})')
        if warnings:
            return DiagnosticStatus.WARN, '; '.join(warnings)
        return DiagnosticStatus.OK, 'planning'

    def _publish_diagnostics(self) -> None:
        try:
            values = self.diagnostic_values()
            level, message = self.health(values)
            name = f'{self.get_fully_qualified_name().lstrip("/")}: planner'
            self._diag_pub.publish(messages.diagnostics(
                self.get_clock().now().to_msg(), name, level, message, values,
                hardware_id=self._topic or self.get_fully_qualified_name()))
        except Exception as exc:  # noqa: BLE001 - diagnostics must never stop the node
            self.get_logger().error(f'diagnostics failed: {type(exc).__name__}: {exc}',
                                    throttle_duration_sec=LOG_THROTTLE_S)
