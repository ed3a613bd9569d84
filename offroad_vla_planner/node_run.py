"""The planner node as a process: rclpy up, the spin loop, and an exit that never hangs.

``node_entry`` (the console scripts) and the test and benchmark runners start the node through
:func:`run_and_exit`, so shutdown behaves the same everywhere.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Callable, Optional, Sequence

import rclpy
from rclpy.exceptions import InvalidHandle, NameValidationException
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.node import Node

NODE_NAME = 'planner_node'
# How long shutdown waits for the worker to leave plan(); SIGINT/SIGTERM must end the process
# well within 2 s, so the rest of the exit path skips anything that can wait (os._exit).
STOP_TIMEOUT_S = 0.25


class PlannerLoadError(RuntimeError):
    """The planner (model or adapter) could not be loaded; the message names the model."""


def run(make_node: Callable[[], Node], args: Optional[Sequence[str]] = None) -> int:
    """Init rclpy, build the node with ``make_node``, spin until SIGINT/SIGTERM; exit code.

    ``main`` and the test/benchmark runners share this, so shutdown behaves the same: rclpy's
    signal handlers end the spin at any moment (loading included), the worker gets
    ``STOP_TIMEOUT_S`` to leave ``plan()``, the node is destroyed and rclpy shut down. Returns
    0 after a signal, 1 when the node could not start (a bad parameter, an unloadable model:
    one message, no traceback). Call ``exit_now`` with the code: threads still inside native
    code (a model load, ``generate``) must not hold up the exit.
    """
    _install_exit_handlers()
    try:
        rclpy.init(args=args)
    except Exception as exc:  # noqa: BLE001 - bad --ros-args / params file: one message
        print(f'[{NODE_NAME}] cannot start: {exc}', file=sys.stderr)
        return 1
    _RCLPY_UP.set()
    node: Optional[Node] = None
    try:
        try:
            node = make_node()
        except (PlannerLoadError, ValueError, NameValidationException) as exc:
            rclpy.logging.get_logger(NODE_NAME).fatal(str(exc))
            return 1
        executor = (MultiThreadedExecutor(num_threads=2) if node.managed
                    else SingleThreadedExecutor())
        executor.add_node(node)
        try:
            while executor.context.ok() and node.fatal is None:
                try:
                    executor.spin_once(timeout_sec=0.5)
                except InvalidHandle:
                    # rclpy race (ros2/rclpy#1206): cleanup destroyed a subscription (or its
                    # QoS event) while another executor thread was adding it to a wait set.
                    # Nothing was taken; the next spin builds the wait set afresh.
                    continue
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except RuntimeError:  # RCLError: the signal shut the context down mid-call
            if executor.context.ok():
                raise
        return 1 if node.fatal is not None else 0
    finally:
        # Shutting down after a signal: nothing here may keep the process from ending.
        if node is not None:
            node.stop(STOP_TIMEOUT_S)
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        try:
            rclpy.try_shutdown()
        except Exception:  # noqa: BLE001
            pass
        _RCLPY_UP.clear()


# Set while rclpy's own signal handlers are in charge.
_RCLPY_UP = threading.Event()


def _leave_on_signal(signum, frame) -> None:
    if not _RCLPY_UP.is_set():
        exit_now(0)  # before rclpy took over, or after it let go: nothing to clean up
    # Otherwise rclpy (which chains to this handler) is already shutting the context down.


def _install_exit_handlers() -> None:
    """SIGINT/SIGTERM end the process with 0 at any moment: before ``rclpy.init`` and after
    shutdown this handler exits; in between rclpy's handlers (installed over it, chaining to
    it) shut the context down and the spin loop ends. Without it a signal arriving while
    rclpy restores the previous handlers (SIG_DFL for SIGTERM) could kill the process."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _leave_on_signal)


def exit_now(code: int) -> None:
    """End the process with ``code`` at once: flush, then ``os._exit`` (no interpreter
    teardown, which can take a second with torch loaded, nor joins of busy threads)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def run_and_exit(make_node: Callable[[], Node],
                 args: Optional[Sequence[str]] = None) -> None:
    """``run``, then ``exit_now`` with its code, whatever happens (an unexpected exception
    is printed and exits 1 rather than waiting for threads still loading or planning)."""
    try:
        code = run(make_node, args=args)
    except BaseException:  # noqa: BLE001 - the process must end now, with a trace
        import traceback

        traceback.print_exc()
        code = 1
    exit_now(code)
