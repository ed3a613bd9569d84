"""The planner as a managed (lifecycle) node: :class:`PlannerNode` with REP-2002 transitions."""
from __future__ import annotations

from typing import Optional

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.lifecycle import LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn

from offroad_vla_planner.node_run import NODE_NAME, PlannerLoadError
from offroad_vla_planner.plan import Planner
from offroad_vla_planner.planner_node import PlannerNode


class LifecyclePlannerNode(LifecycleNodeMixin, PlannerNode):
    """The planner as a managed node (REP-2002 lifecycle, the standard lifecycle services).

    ``configure`` loads the model and makes the publishers and subscriptions (run it from a
    multi-threaded executor, as ``run`` does, so parameter services and diagnostics keep
    answering during a long load), ``activate`` starts planning, ``deactivate`` stops it,
    ``cleanup`` frees the model. Load and wiring parameters can change while unconfigured.
    """

    def __init__(self, planner: Optional[Planner] = None, node_name: str = NODE_NAME, *,
                 planner_factory=None, **node_kwargs) -> None:
        PlannerNode.__init__(self, planner, node_name, planner_factory=planner_factory,
                             managed=True, **node_kwargs)
        # Own callback group: a long configure must not block the node's other callbacks.
        LifecycleNodeMixin.__init__(self, enable_communication_interface=True,
                                    callback_group=MutuallyExclusiveCallbackGroup())

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._set_phase('loading')
        try:
            params = self._read_parameters()
            self._check_combination(params)
            self._resolve_all_topics(params)
            self._params = params
            planner = self._given_planner or self._load_planner(params)
            if self._stop.is_set():
                return TransitionCallbackReturn.FAILURE
            self._planner_ready(planner)
        except (PlannerLoadError, ValueError) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            self._release_planner()
            self._set_phase('unconfigured')
            return TransitionCallbackReturn.FAILURE
        self._set_phase('inactive')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._set_phase('active')
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._set_phase('inactive')
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._set_phase('unconfigured')
        self._teardown_io()
        self._release_planner()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self.on_cleanup(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self.on_cleanup(state)
