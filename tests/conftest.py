"""Test-session environment: no DDS traffic off this machine, scratch log dirs, headless GL.

Every test that may touch DDS inherits ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a
per-run ``ROS_DOMAIN_ID`` (docs/ros2.md §3.6); `.ci/run` additionally runs the suite inside a
private network namespace.
"""

from __future__ import annotations

import os
import random
import tempfile

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="acpo-test-roslog-"))
# grad_backend='auto' resolves to the eager closed-form backend in the suite: it builds
# hundreds of short-lived learners, each of which would otherwise run torch.compile. The
# compiled backend has its own tests (tests/learner/test_grad_backends.py).
os.environ.setdefault("ACPO_GRAD_BACKEND", "hand")


@pytest.fixture
def context():
    """A fresh rclpy context for one test (DDS stays on this host, see above)."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)
