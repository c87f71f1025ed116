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
from rclpy.lifecycle import LifecycleNode
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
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


# ------------------------------------------------------------------ in-process delivery
def _int_bytes(value: int) -> bytes:
    return serialize_message(Int32(data=value))


def _value(data: bytes) -> int:
    return deserialize_message(data, Int32).data


def _linked_pair(ctx, executor, limit: int | None):
    """Nodes a and b with a ping/pong pair linked both ways: b answers ping n with pong 2n, a
    answers pong 2n with ping n + 1 (up to ``limit``; None: without end)."""
    a = make_node(ctx, "a", start_parameter_services=False)
    b = make_node(ctx, "b", start_parameter_services=False)
    ping = a.create_publisher(Int32, "ping", QOS)
    pong = b.create_publisher(Int32, "pong", QOS)
    got: dict[str, list[int]] = {"ping": [], "pong": []}

    def on_ping(data: bytes) -> None:
        got["ping"].append(_value(data))
        pong.publish(_int_bytes(2 * _value(data)))

    def on_pong(data: bytes) -> None:
        got["pong"].append(n := _value(data))
        if limit is None or n < 2 * limit:
            ping.publish(_int_bytes(n // 2 + 1))

    ping_sub = b.create_subscription(Int32, "ping", on_ping, QOS, raw=True)
    pong_sub = a.create_subscription(Int32, "pong", on_pong, QOS, raw=True)
    for node in (a, b):
        executor.add_node(node)
    executor.deliver_in_process(ping, ping_sub)
    executor.deliver_in_process(pong, pong_sub)
    return ping, pong, ping_sub, got


def test_in_process_delivery_serves_a_linked_pair_without_dds(ctx, monkeypatch):
    sent: list[str] = []
    real = Publisher.publish
    monkeypatch.setattr(
        Publisher, "publish", lambda self, msg: sent.append(self.topic_name) or real(self, msg)
    )
    executor = LeanExecutor(context=ctx[0])
    ping, pong, _, got = _linked_pair(ctx, executor, 300)
    matched(executor, ping)
    matched(executor, pong)
    ping.publish(_int_bytes(1))
    spin_until(executor, lambda: len(got["pong"]) == 300)
    assert got["ping"] == list(range(1, 301))
    assert got["pong"] == [2 * i for i in range(1, 301)]
    # Only the linked readers are matched: nothing of the pair went through DDS.
    assert [t for t in sent if t in ("/ping", "/pong")] == []
    executor.shutdown()
    assert "publish" not in vars(ping)  # shut down: the publishers are plain again


def test_a_reader_outside_the_link_gets_every_message_and_the_linked_one_each_once(ctx):
    executor = LeanExecutor(context=ctx[0])
    ping, _, _, got = _linked_pair(ctx, executor, 300)
    echo = make_node(ctx, "echo", start_parameter_services=False)
    seen: list[int] = []
    echo.create_subscription(Int32, "ping", lambda m: seen.append(m.data), QOS)
    executor.add_node(echo)
    spin_until(executor, lambda: ping.get_subscription_count() == 2)
    ping.publish(_int_bytes(1))
    spin_until(executor, lambda: len(got["pong"]) == 300 and len(seen) == 300)
    for _ in range(30):  # the cold turns take DDS's copies of the linked messages: dropped
        executor.spin_once(timeout_sec=0.01)
    assert seen == list(range(1, 301))
    assert got["ping"] == list(range(1, 301))
    assert got["pong"] == [2 * i for i in range(1, 301)]
    executor.shutdown()


def test_other_publishers_still_reach_a_linked_subscription(ctx):
    executor = LeanExecutor(context=ctx[0])
    ping, _, _, got = _linked_pair(ctx, executor, 1)
    rogue = make_node(ctx, "rogue", start_parameter_services=False)
    rogue_pub = rogue.create_publisher(Int32, "ping", QOS)
    spin_until(executor, lambda: rogue_pub.get_subscription_count() == 1)
    rogue_pub.publish(Int32(data=7))
    spin_until(executor, lambda: got["ping"] == [7])  # through DDS, at the next cold turn
    ping.publish(_int_bytes(1))
    spin_until(executor, lambda: got["ping"] == [7, 1] and got["pong"][-1:] == [2])
    executor.shutdown()


def test_timers_and_other_topics_are_served_while_deliveries_keep_coming(ctx):
    executor = LeanExecutor(context=ctx[0])
    ping, _, _, got = _linked_pair(ctx, executor, None)  # answers without end
    other = make_node(ctx, "other", start_parameter_services=False)
    ticks: list[int] = []
    other.create_timer(0.01, lambda: ticks.append(1))
    news: list[int] = []
    news_pub = other.create_publisher(Int32, "news", QOS)
    other.create_subscription(Int32, "news", lambda m: news.append(m.data), QOS)
    executor.add_node(other)
    matched(executor, news_pub)
    ping.publish(_int_bytes(1))
    news_pub.publish(Int32(data=5))
    spin_until(executor, lambda: len(ticks) >= 5 and news == [5])
    assert len(got["pong"]) > 100  # the pair ran on meanwhile
    executor.shutdown()


def test_a_destroyed_subscription_unlinks_its_publisher(ctx):
    executor = LeanExecutor(context=ctx[0])
    ping, _, ping_sub, got = _linked_pair(ctx, executor, 1)
    b = next(n for n in executor.get_nodes() if n.get_name() == "b")
    assert "publish" in vars(ping)
    b.destroy_subscription(ping_sub)
    later: list[int] = []
    b.create_subscription(Int32, "ping", lambda m: later.append(m.data), QOS)
    spin_until(executor, lambda: ping.get_subscription_count() == 1)
    ping.publish(_int_bytes(4))  # the link is gone: through DDS to the new subscription
    spin_until(executor, lambda: later == [4])
    assert "publish" not in vars(ping) and got["ping"] == []
    executor.shutdown()


def test_an_inactive_lifecycle_publisher_delivers_nothing(ctx):
    context, nodes = ctx
    managed = LifecycleNode("managed", context=context, start_parameter_services=False)
    nodes.append(managed)
    pub = managed.create_lifecycle_publisher(Int32, "state", QOS)
    reader = make_node(ctx, "reader", start_parameter_services=False)
    got: list[int] = []
    sub = reader.create_subscription(
        Int32, "state", lambda data: got.append(_value(data)), QOS, raw=True
    )
    executor = LeanExecutor(context=context)
    for node in (managed, reader):
        executor.add_node(node)
    executor.deliver_in_process(pub, sub)
    pub.publish(_int_bytes(1))  # not activated: dropped, as rclpy's lifecycle publisher does
    pub.on_activate(None)
    pub.publish(_int_bytes(2))
    spin_until(executor, lambda: got == [2])
    for _ in range(5):
        executor.spin_once(timeout_sec=0.01)
    assert got == [2]
    executor.shutdown()


def test_deliver_in_process_refuses_what_it_cannot_link(ctx):
    node = make_node(ctx, "n", start_parameter_services=False)
    pub = node.create_publisher(Int32, "topic", QOS)
    typed = node.create_subscription(Int32, "topic", lambda m: None, QOS)
    raw = node.create_subscription(Int32, "other", lambda m: None, QOS, raw=True)
    executor = LeanExecutor(context=ctx[0])
    with pytest.raises(ValueError, match="on this executor"):
        executor.deliver_in_process(pub, raw)
    executor.add_node(node)
    with pytest.raises(ValueError, match="serialized bytes"):
        executor.deliver_in_process(pub, typed)
    with pytest.raises(ValueError, match="is not"):
        executor.deliver_in_process(pub, raw)
    executor.shutdown()


def test_deliveries_to_a_busy_callback_group_wait_in_order(ctx):
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.task import Future

    a = make_node(ctx, "a", start_parameter_services=False)
    b = make_node(ctx, "b", start_parameter_services=False)
    group = MutuallyExclusiveCallbackGroup()
    release = Future()
    held: list[str] = []

    async def hold_the_group():  # a coroutine of the group, pending until ``release``
        if not held:
            held.append("held")
            await release
            held.append("released")

    b.create_timer(0.01, hold_the_group, callback_group=group)
    ping = a.create_publisher(Int32, "ping", QOS)
    got: list[int] = []
    sub = b.create_subscription(
        Int32, "ping", lambda d: got.append(_value(d)), QOS, raw=True, callback_group=group
    )
    executor = LeanExecutor(context=ctx[0])
    for node in (a, b):
        executor.add_node(node)
    executor.deliver_in_process(ping, sub)
    spin_until(executor, lambda: held == ["held"])
    for i in (1, 2, 3):
        ping.publish(_int_bytes(i))
    for _ in range(20):
        executor.spin_once(timeout_sec=0.01)
    assert got == []  # the group is busy: nothing delivered, nothing dropped
    release.set_result(None)
    spin_until(executor, lambda: len(got) == 3)
    assert got == [1, 2, 3] and held == ["held", "released"]
    executor.shutdown()
