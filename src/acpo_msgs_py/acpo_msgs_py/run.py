"""The ``main()`` of every node of the stack: init, build, spin, shut down in try/finally.

Ctrl-C and SIGTERM are handled as a flag that the spin loop polls (:class:`StopOnSignal`), not
as an exception: rclpy's default handling raises ``KeyboardInterrupt`` wherever the main thread
happens to be, and inside rclpy's C++ calls (taking a message, for one) pybind11 turns it into
a ``RuntimeError`` ("Unable to convert call argument"), so the process died with a traceback
instead of closing its node (seen in ``tests/ros/test_processes.py``). A second signal during
the shutdown that follows gets the default behaviour again.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from acpo_msgs_py.executor import make_executor
from acpo_msgs_py.middleware import use_stack_profile


class StopOnSignal:
    """While entered, SIGINT and SIGTERM set :attr:`requested` (and wake ``executor``)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, executor: Executor | None = None) -> None:
        self.requested = False
        self.executor = executor
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopOnSignal:
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: object) -> None:
        self.requested = True
        if self.executor is not None:
            self.executor.wake()


def spin_until(
    executor: Executor,
    done: Future | None = None,
    stop: StopOnSignal | None = None,
    timeout_sec: float | None = None,
    poll_sec: float = 0.2,
) -> bool:
    """Spin until ``done`` completes (returns True), ``stop.requested`` is set or
    ``timeout_sec`` passes (returns False)."""
    deadline = None if timeout_sec is None else time.monotonic() + timeout_sec
    if done is not None:
        done.add_done_callback(lambda _: executor.wake())
    while not (stop is not None and stop.requested):
        if done is not None and done.done():
            return True
        wait = poll_sec
        if deadline is not None:
            wait = min(wait, deadline - time.monotonic())
            if wait <= 0:
                break
        executor.spin_once(timeout_sec=wait)
    return done is not None and done.done()


@contextmanager
def destroyed_on_error(node: Any) -> Iterator[None]:
    """For the rest of a node's constructor, once rclpy has made the node: on any error
    (a refused parameter, a bad policy file), destroy it before the error propagates. A
    half-built node nobody can reach would otherwise be finalised by the garbage collector,
    at a random later point, where destroying its DDS entities can block the process."""
    try:
        yield
    except BaseException:
        node.destroy_node()
        raise


def bring_up(node: Any) -> bool:
    """Configure, then activate a lifecycle node, as a lifecycle manager does at start-up
    (the nodes never drive their own transitions). False when a transition failed (the node
    logged why) and the node stays where it was."""
    from rclpy.lifecycle import TransitionCallbackReturn

    if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
        return False
    return node.trigger_activate() == TransitionCallbackReturn.SUCCESS


def run_node(make_node: Callable[[], Any], args: list[str] | None = None) -> int:
    """Build the node, bring a lifecycle node with ``autostart`` up (:func:`bring_up`: the
    process is its own lifecycle manager), spin it until Ctrl-C/SIGTERM (or until its
    ``done`` future completes, if it has one), then ``close()`` it (if it can) and shut down.
    Returns 1 without spinning when bringing it up failed (the log says why), 2 when building
    the node raises ``ValueError`` or rclpy's ``ParameterException`` (a bad parameter: one
    line on stderr)."""
    profile = use_stack_profile()  # before the participant exists (acpo_msgs_py/middleware.py)
    rclpy.init(
        args=args if args is not None else sys.argv,
        signal_handler_options=SignalHandlerOptions.NO,
    )
    try:
        node = make_node()
    except (ValueError, ParameterException) as err:  # a bad parameter: say which, in one line
        print(f"{os.path.basename(sys.argv[0])}: error: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    node.get_logger().debug(f"Fast DDS profile: {profile}")
    executor = make_executor()
    try:
        if getattr(getattr(node, "options", None), "autostart", False) and not bring_up(node):
            return 1
        executor.add_node(node)
        with StopOnSignal(executor) as stop:
            spin_until(executor, getattr(node, "done", None), stop)
    except ExternalShutdownException:
        pass
    finally:
        if hasattr(node, "close"):
            node.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
