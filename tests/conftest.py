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

from acpo_msgs_py.middleware import use_stack_profile

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="acpo-test-roslog-"))
# grad_backend='auto' resolves to the eager closed-form backend in the suite: it builds
# hundreds of short-lived learners, each of which would otherwise run torch.compile. The
# compiled backend has its own tests (tests/learner/test_grad_backends.py).
os.environ.setdefault("ACPO_GRAD_BACKEND", "hand")
# The stack's Fast DDS profile, as every process of the stack uses it (acpo_msgs_py/middleware.py),
# before the session's first participant; tests/ros/test_fastdds_profile.py runs without it too.
use_stack_profile()


@pytest.fixture
def context():
    """A fresh rclpy context for one test (DDS stays on this host, see above)."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


# --- rclpy nodes must be destroyed by the tests that made them -----------------------------
#
# A node a test forgets is finalised later by the garbage collector, at whatever point of
# another test the collector happens to run. Its finaliser destroys the DDS participant with
# the GIL held, and Fast DDS may wait there for a listener thread that itself waits for the
# GIL: the whole suite hangs, where pytest-timeout cannot fire. So every test module must
# destroy the nodes it created (module-scoped fixtures and their threads included); this
# fixture destroys any it left, deterministically, and fails the module's last test.

_created_nodes: list | None = None


def _track_rclpy_nodes() -> None:
    """Wrap ``Node.__init__``/``destroy_node`` so the fixture below holds every node made
    (strongly: the collector cannot finalise one at a random point) and sees which were
    destroyed. A node counts from the moment rclpy has made it, so one whose subclass
    constructor raised afterwards (a refused parameter, say) is a leak too."""
    from rclpy.node import Node

    if getattr(Node, "_acpo_tracked", False):
        return
    original_init, original_destroy = Node.__init__, Node.destroy_node

    def __init__(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        if _created_nodes is not None:
            _created_nodes.append(self)

    def destroy_node(self):
        self._acpo_destroyed = True
        return original_destroy(self)

    Node.__init__, Node.destroy_node, Node._acpo_tracked = __init__, destroy_node, True


@pytest.fixture(autouse=True, scope="module")
def no_leaked_rclpy_nodes(request):
    global _created_nodes
    try:
        _track_rclpy_nodes()
    except ImportError:  # the pure-python layers are tested without rclpy too
        yield
        return
    _created_nodes = created = []
    yield
    _created_nodes = None
    leaked = [n for n in created if not getattr(n, "_acpo_destroyed", False)]
    created.clear()
    names = []
    for node in leaked:
        names.append(node.get_name())
        try:
            node.destroy_node()
        except Exception:  # its context may be gone; the node is destroyed all the same
            pass
    if names:
        pytest.fail(f"{request.node.nodeid} left rclpy nodes alive: {names}", pytrace=False)
