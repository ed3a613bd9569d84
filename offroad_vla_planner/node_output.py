"""What the planner node publishes for a frame: the Path (base_link and, with an output frame,
transformed), the reasoning text, the markers, the debug image, or the documented "no plan".

:class:`NodeOutputs` is a part of :class:`~offroad_vla_planner.planner_node.PlannerNode`
(a mixin: it publishes through the node's :class:`NodeIo` under its lock).
"""
from __future__ import annotations

import time
from typing import Optional

import numpy as np
from std_msgs.msg import Header

from offroad_vla_planner import messages
from offroad_vla_planner.node_state import LOG_THROTTLE_S, CameraFrame
from offroad_vla_planner.plan import Plan
from offroad_vla_planner.trajectory import model_to_ros


class NodeIo:
    """The planning publishers and subscriptions (made once a planner is loaded)."""

    def __init__(self) -> None:
        self.path = self.local_path = self.text = self.markers = self.debug = None
        self.image = self.odom = self.camera_info = None


class NodeOutputs:
    """The publishing half of the planner node."""

    def _out_frame(self) -> str:
        return self._output_frame or str(self._params['frame_id'])

    def _publish_plan(self, frame: CameraFrame, plan: Plan, transform) -> None:
        frame_id = str(self._params['frame_id'])
        local = messages.waypoints_to_path(plan.waypoints, frame.stamp, frame_id, self._dt)
        path = local
        origin = np.zeros(3)
        if transform is not None:
            path = messages.waypoints_to_path(plan.waypoints, frame.stamp, self._output_frame,
                                              self._dt, transform)
            origin = transform.translation
        text = messages.plan_text(plan)
        markers = messages.plan_markers(path, origin, text.data)
        with self._io_lock:
            io = self._io
            if io is None or self._phase != 'active':
                return
            io.path.publish(path)
            if io.local_path is not None:
                io.local_path.publish(local)
            io.text.publish(text)
            io.markers.publish(markers)
        with self._stats.lock:
            self._stats.published += 1
            self._stats.last_valid_plan = time.monotonic()

    def _publish_no_plan(self, frame: CameraFrame, plan: Optional[Plan], reason: str) -> None:
        text = messages.plan_text(plan or Plan('', None), reason)
        empty = messages.empty_path(frame.stamp, self._out_frame())
        markers = messages.plan_markers(empty, np.zeros(3), text.data, ok=False)
        with self._io_lock:
            io = self._io
            if io is None or self._phase != 'active':
                return
            io.path.publish(empty)
            if io.local_path is not None:
                io.local_path.publish(messages.empty_path(frame.stamp,
                                                          str(self._params['frame_id'])))
            io.text.publish(text)
            io.markers.publish(markers)

    def _publish_debug(self, frame: CameraFrame, rgb: np.ndarray, plan: Optional[Plan]) -> None:
        info = self._camera_info
        if plan is not None and info is not None:
            try:
                k = messages.camera_matrix(info, (rgb.shape[1], rgb.shape[0]))
                points = model_to_ros(plan.waypoints)
                uv, visible = messages.project_points(points, k, self._params['camera_xyz'],
                                                      self._params['camera_rpy'])
                rgb = messages.draw_path(rgb, uv, visible)
            except ValueError as exc:
                self.get_logger().warning(f'debug view not drawn: {exc}',
                                          throttle_duration_sec=LOG_THROTTLE_S)
        elif info is None:
            self.get_logger().warning('debug view: no CameraInfo received yet, path not drawn',
                                      throttle_duration_sec=LOG_THROTTLE_S)
        camera_frame = info.header.frame_id if info is not None else ''
        header = Header(stamp=frame.stamp, frame_id=camera_frame)
        msg = messages.rgb_to_image(rgb, header)
        with self._io_lock:
            if self._io is not None and self._io.debug is not None:
                self._io.debug.publish(msg)
