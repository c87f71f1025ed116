"""LeanExecutor (acpo_msgs_py.executor) serves what rclpy's SingleThreadedExecutor serves.

Each test runs the same scenario on both executors where that makes sense: messages in order,
entities added and removed while spinning, timers, services and clients, coroutine callbacks,
``create_task``, errors raised from callbacks, and the wait's timeout.
"""

from __future__ import annotations

import threading
import time

import pytest
import rclpy
from rcl_interfaces.srv import GetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Int32

from acpo_msgs_py.executor import LeanExecutor

EXECUTORS = [LeanExecutor, SingleThreadedExecutor]
QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture
def ctx():
    context = Context()
    rclpy.init(context=context)
    nodes: list = []
    yield context, nodes
    for node in nodes:
        node.destroy_node()
    rclpy.shutdown(context=context)


def make_node(ctx, name: str, **kwargs):
    context, nodes = ctx
    node = rclpy.create_node(name, context=context, **kwargs)
    nodes.append(node)
    return node


def spin_until(executor, predicate, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "waited 20 s for the scenario"
        executor.spin_once(timeout_sec=0.1)


def matched(executor, pub) -> None:
    spin_until(executor, lambda: pub.get_subscription_count() > 0)


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_ping_pong_delivers_every_message_in_order(ctx, executor_class):
    a = make_node(ctx, "a", start_parameter_services=False)
    b = make_node(ctx, "b")  # with parameter services: more entities in the wait set
    ping = a.create_publisher(Int32, "ping", QOS)
    pong = b.create_publisher(Int32, "pong", QOS)
    got: list[int] = []
    b.create_subscription(Int32, "ping", lambda m: pong.publish(Int32(data=m.data * 2)), QOS)

    def on_pong(msg):
        got.append(msg.data)
        if msg.data < 2 * 300:
            ping.publish(Int32(data=msg.data // 2 + 1))

    a.create_subscription(Int32, "pong", on_pong, QOS)
    executor = executor_class(context=ctx[0])
    for node in (a, b):
        executor.add_node(node)
    matched(executor, ping)
    matched(executor, pong)
    ping.publish(Int32(data=1))
    spin_until(executor, lambda: len(got) == 300)
    assert got == [2 * i for i in range(1, 301)]
    executor.shutdown()


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_entities_added_and_removed_while_spinning(ctx, executor_class):
    node = make_node(ctx, "n", start_parameter_services=False)
    pub = node.create_publisher(Int32, "topic", QOS)
    first: list[int] = []
    second: list[int] = []
    sub = node.create_subscription(Int32, "topic", lambda m: first.append(m.data), QOS)
    executor = executor_class(context=ctx[0])
    executor.add_node(node)
    matched(executor, pub)
    pub.publish(Int32(data=1))
    spin_until(executor, lambda: first == [1])
    node.destroy_subscription(sub)  # while the executor holds its wait set
    node.create_subscription(Int32, "topic", lambda m: second.append(m.data), QOS)
    spin_until(executor, lambda: pub.get_subscription_count() == 1)
    pub.publish(Int32(data=2))
    spin_until(executor, lambda: second == [2])
    assert first == [1]
    executor.shutdown()


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_timers_services_clients_coroutines_and_tasks(ctx, executor_class):
    node = make_node(ctx, "server")  # parameter services, with a parameter to get
    node.declare_parameter("answer", 42)
    client_node = make_node(ctx, "client", start_parameter_services=False)
    ticks: list[int] = []
    timer = client_node.create_timer(0.01, lambda: ticks.append(1))
    cli = client_node.create_client(GetParameters, "/server/get_parameters")
    executor = executor_class(context=ctx[0])
    for n in (node, client_node):
        executor.add_node(n)
    spin_until(executor, lambda: cli.service_is_ready())
    # A coroutine callback (rclpy's handler path) awaiting a service response.
    answers: list[int] = []

    async def ask():
        response = await cli.call_async(GetParameters.Request(names=["answer"]))
        answers.append(response.values[0].integer_value)
        return "asked"

    task = executor.create_task(ask)
    pub = client_node.create_publisher(Int32, "coro", QOS)
    coro_got: list[int] = []

    async def on_coro(msg):
        coro_got.append(msg.data)

    client_node.create_subscription(Int32, "coro", on_coro, QOS)
    matched(executor, pub)
    pub.publish(Int32(data=7))
    spin_until(executor, lambda: task.done() and coro_got == [7] and len(ticks) >= 5)
    assert task.result() == "asked" and answers == [42]
    timer.cancel()
    executor.shutdown()


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_an_error_in_a_callback_reaches_the_spinner(ctx, executor_class):
    node = make_node(ctx, "n", start_parameter_services=False)
    pub = node.create_publisher(Int32, "topic", QOS)

    def fail(msg):
        raise ValueError(f"bad {msg.data}")

    node.create_subscription(Int32, "topic", fail, QOS)
    executor = executor_class(context=ctx[0])
    executor.add_node(node)
    matched(executor, pub)
    pub.publish(Int32(data=3))
    with pytest.raises(ValueError, match="bad 3"):
        spin_until(executor, lambda: False)
    executor.shutdown()


def test_spin_once_returns_when_nothing_is_ready(ctx):
    node = make_node(ctx, "idle", start_parameter_services=False)
    executor = LeanExecutor(context=ctx[0])
    executor.add_node(node)
    start = time.monotonic()
    executor.spin_once(timeout_sec=0.05)
    executor.spin_once(timeout_sec=0)
    assert time.monotonic() - start < 10.0  # it returned (a generous bound, not a timing)
    executor.shutdown()


def test_the_wait_set_is_kept_between_turns(ctx):
    """The point of the executor: one plan for as long as the entities stay the same."""
    node = make_node(ctx, "n", start_parameter_services=False)
    pub = node.create_publisher(Int32, "topic", QOS)
    got: list[int] = []
    node.create_subscription(Int32, "topic", lambda m: got.append(m.data), QOS)
    executor = LeanExecutor(context=ctx[0])
    executor.add_node(node)
    matched(executor, pub)
    pub.publish(Int32(data=0))
    spin_until(executor, lambda: got == [0])
    plan = executor._plan
    for i in range(1, 20):
        pub.publish(Int32(data=i))
        spin_until(executor, lambda i=i: got[-1] == i)
    assert executor._plan is plan
    node.create_subscription(Int32, "other", lambda m: None, QOS)
    executor.spin_once(timeout_sec=0)
    assert executor._plan is not plan
    executor.shutdown()


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_a_subscription_made_by_another_thread_during_a_wait_is_served(ctx, executor_class):
    """LeanExecutor re-reads the nodes' entities only after rclpy wakes it: a subscription
    created by another thread while a wait is in progress (the case the wake covers) gets its
    messages, and so does one created between two turns."""
    node = make_node(ctx, "n", start_parameter_services=False)
    pub = node.create_publisher(Int32, "late", QOS)
    executor = executor_class(context=ctx[0])
    executor.add_node(node)
    got: list[int] = []
    maker = threading.Timer(
        0.2, lambda: node.create_subscription(Int32, "late", lambda m: got.append(m.data), QOS)
    )
    maker.start()
    executor.spin_once(timeout_sec=5.0)  # woken by the creation, not timed out
    maker.join()
    matched(executor, pub)
    pub.publish(Int32(data=7))
    spin_until(executor, lambda: got == [7])
    also: list[int] = []
    node.create_subscription(Int32, "late", lambda m: also.append(m.data), QOS)
    spin_until(executor, lambda: pub.get_subscription_count() == 2)
    pub.publish(Int32(data=8))
    spin_until(executor, lambda: got == [7, 8] and also == [8])
    executor.shutdown()


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_qos_events_are_still_reported(ctx, executor_class):
    """The lean executor polls QoS-event handlers every EVENT_PERIOD, not every turn: an
    incompatible pair is still reported, on a node that is busy with messages meanwhile."""
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    node = make_node(ctx, "n", start_parameter_services=False)
    events: list[object] = []
    callbacks = SubscriptionEventCallbacks(incompatible_qos=events.append)
    node.create_subscription(Int32, "qos", lambda m: None, QOS, event_callbacks=callbacks)
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    node.create_publisher(Int32, "qos", best_effort)  # reliable reader, best-effort writer
    busy = node.create_publisher(Int32, "busy", QOS)
    node.create_subscription(Int32, "busy", lambda m: busy.publish(m), QOS)
    executor = executor_class(context=ctx[0])
    executor.add_node(node)
    matched(executor, busy)
    busy.publish(Int32(data=1))  # a message always in flight: every turn has work
    spin_until(executor, lambda: len(events) > 0)
    executor.shutdown()


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_services_are_served_on_a_busy_node(ctx, executor_class):
    """Services and clients are cold entities: the lean executor adds them to its wait set at
    most every EVENT_PERIOD, not on every turn. A request still gets its answer while every
    turn has a message to serve (the lock-step case)."""
    node = make_node(ctx, "server")
    node.declare_parameter("answer", 42)
    busy = node.create_publisher(Int32, "busy", QOS)
    node.create_subscription(Int32, "busy", lambda m: busy.publish(m), QOS)
    client_node = make_node(ctx, "client", start_parameter_services=False)
    cli = client_node.create_client(GetParameters, "/server/get_parameters")
    executor = executor_class(context=ctx[0])
    for n in (node, client_node):
        executor.add_node(n)
    matched(executor, busy)
    spin_until(executor, lambda: cli.service_is_ready())
    busy.publish(Int32(data=1))  # a message always in flight from here on
    future = cli.call_async(GetParameters.Request(names=["answer"]))
    spin_until(executor, future.done)
    assert future.result().values[0].integer_value == 42
    executor.shutdown()


@pytest.mark.parametrize("executor_class", EXECUTORS)
def test_a_long_spin_once_serves_a_request_that_comes_during_it(ctx, executor_class):
    """A wait without the cold entities is cut short at their due time and waits again with
    them: a request that arrives during a long ``spin_once`` is served in that call, and the
    call does not return empty-handed meanwhile."""
    node = make_node(ctx, "server")
    node.declare_parameter("answer", 42)
    client_node = make_node(ctx, "client", start_parameter_services=False)
    cli = client_node.create_client(GetParameters, "/server/get_parameters")
    executor = executor_class(context=ctx[0])
    executor.add_node(node)  # the client's node is not spun: only the request can wake it
    client_executor = SingleThreadedExecutor(context=ctx[0])
    client_executor.add_node(client_node)
    spin_until(client_executor, lambda: cli.service_is_ready())
    asker = threading.Timer(0.3, lambda: cli.call_async(GetParameters.Request(names=["answer"])))
    served: list[object] = []
    for srv in node.services:
        if srv.srv_name.endswith("/get_parameters"):
            callback = srv.callback
            srv.callback = lambda request, response, cb=callback: (
                served.append(request) or cb(request, response)
            )
    executor.spin_once(timeout_sec=0)  # the plan is made before the request exists
    asker.start()
    executor.spin_once(timeout_sec=20.0)  # woken by the request (not timed out)
    asker.join()
    assert len(served) == 1
    client_executor.shutdown()
    executor.shutdown()
