"""The ``main()`` of every node of the stack: init, build, spin, shut down in try/finally."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor


def run_node(
    make_node: Callable[[], Any],
    configured: Callable[[Any], bool] = lambda node: True,
    args: list[str] | None = None,
) -> int:
    """Build the node, spin it until Ctrl-C (or until its ``done`` future completes, if it
    has one), then ``close()`` it (if it can) and shut down. Returns 1 without spinning when
    ``configured(node)`` is False (an autostart whose configure failed: the log says why)."""
    rclpy.init(args=args if args is not None else sys.argv)
    node = make_node()
    executor = SingleThreadedExecutor()
    try:
        if not configured(node):
            return 1
        executor.add_node(node)
        done = getattr(node, "done", None)
        if done is None:
            executor.spin()
        else:
            executor.spin_until_future_complete(done)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if hasattr(node, "close"):
            node.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
