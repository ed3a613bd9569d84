"""The planner node's odometry: the vehicle's pose for ``output_frame`` and its speed for a
planner with the speed in its prompt, both from ``odom_topic`` (``poses.OdometryBuffer``).

:class:`NodeOdometry` is a part of :class:`~offroad_vla_planner.planner_node.PlannerNode`
(a mixin: it fills the node's ``_pose_source`` and counts in its ``_stats``).
"""
from __future__ import annotations

from nav_msgs.msg import Odometry

from offroad_vla_planner import messages
from offroad_vla_planner.node_state import LOG_THROTTLE_S, CameraFrame
from offroad_vla_planner.poses import PoseUnavailable

# Decimals the training records keep of a frame's speed (``round(speed, 3)`` in the ORAD-3D
# and bag readers): the prompt is formatted from that value, so the node rounds alike.
SPEED_DECIMALS = 3


class NodeOdometry:
    """The odometry half of the planner node."""

    def _on_odometry(self, msg: Odometry) -> None:
        try:
            source = self._pose_source
            if source is None:
                return
            problem = None
            # Without output_frame (odometry only for the speed) any fixed frame will do.
            if self._output_frame and \
                    msg.header.frame_id.lstrip('/') != self._output_frame.lstrip('/'):
                problem = (f'odometry is in {msg.header.frame_id!r}, output_frame is '
                           f'{self._output_frame!r}')
            elif msg.child_frame_id and msg.child_frame_id.lstrip('/') != str(
                    self._params['frame_id']).lstrip('/'):
                problem = (f'odometry is of {msg.child_frame_id!r}, frame_id is '
                           f'{self._params["frame_id"]!r}')
            elif msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
                problem = 'odometry stamp is zero'
            if problem is None:
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                source.add(messages.stamp_ns(msg.header.stamp), (p.x, p.y, p.z),
                           (q.x, q.y, q.z, q.w))
                return
        except Exception as exc:  # noqa: BLE001
            problem = f'{type(exc).__name__}: {exc}'
        with self._stats.lock:
            self._stats.odom_rejected += 1
        self.get_logger().warning(f'ignoring odometry: {problem}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _speed_at(self, frame: CameraFrame) -> float:
        """The vehicle's speed (m/s) at the frame's stamp from the odometry positions, as the
        training records have it (``OdometryBuffer.speed_at``, rounded alike).

        Raises:
            PoseUnavailable: no speed can be measured (the message says why).
        """
        source = self._pose_source
        if source is None:
            raise PoseUnavailable('no odometry subscription')
        speed = source.speed_at(messages.stamp_ns(frame.stamp),
                                float(self._params['odom_timeout_s']))
        return round(speed, SPEED_DECIMALS)
