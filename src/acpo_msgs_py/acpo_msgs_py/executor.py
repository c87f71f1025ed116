"""A single-threaded executor for the lock-step exchange: one cached wait set, no per-message
task.

The lock-step exchange costs two messages and two executor turns per vector step. With rclpy's
``SingleThreadedExecutor`` a turn is mostly Python bookkeeping, not DDS (the data is ready
when the wait starts; ``bench/ros_throughput.py``): every ``spin_once`` rebuilds the wait set
from scratch (an ``ExitStack`` entering every handle, a ``NumberOfEntities`` sum per QoS event
handler, a new rcl wait set), creates an rcl timer for its timeout, and runs each callback as
a coroutine ``Task`` whose guard-condition triggers wake the next wait for nothing.

:class:`LeanExecutor` is that executor with three changes, nothing else:

* the wait set and the entered handles are **kept** while the nodes' entities stay the same
  (a tuple of their ids), and rebuilt when any is added or removed. rclpy wakes the executor
  (its guard condition) after every change to a node's entities and to the executor's nodes,
  so the tuple is checked only after such a wake, while a task is in progress, or when the
  node list differs, not on every turn;
* the timeout is the wait's own, not a timer;
* the **cold** entities, services, clients and QoS-event handlers (rclpy's ``EventHandler``:
  incompatible QoS or type, liveliness, ...), join the wait set at most every
  :data:`EVENT_PERIOD` s, not on every turn; a wait without them is cut short at that
  period's end, and the turn then waits again with them, so a request, a response or an
  event (each stays ready in rcl until it is taken) is served late by that much at most. The
  lock-step turn, twice per vector step, thus neither re-adds the graph's ~19 lifecycle and
  parameter services nor polls its ~27 event handlers;
* what became ready is looked up by handle in a table made with the plan, not found by
  walking every entity after each wait;
* a **subscription with a plain function** as its callback is taken and called directly, in
  its callback group's ``beginning_execution``/``ending_execution`` like rclpy's handler.
  Everything else (timers, services, clients, guard conditions, waitables, coroutine
  callbacks, tasks from ``create_task``) goes through rclpy's own handler path unchanged.

**In-process delivery** (:meth:`LeanExecutor.deliver_in_process`, what rclcpp's intra-process
communication does for C++ nodes): a publisher and a subscription of two nodes on this
executor can be linked. A message published then goes to the subscription's callback
directly, its bytes as published, served in the executor's next turn without an rcl wait;
it goes to DDS only while readers other than the linked ones are matched (``ros2 topic
echo``, a recorder), and the copy DDS delivers back to the linked subscription is dropped,
so each message reaches it once. The linked subscription joins the wait set with the cold
entities, so what other publishers send it (a rogue, a forger, a second sim) is still taken
and judged by its callback, at most :data:`EVENT_PERIOD` s late. While deliveries keep
coming (a lock-step pair answers each message with the next), the wait set is still polled
every :data:`LOCAL_POLL_PERIOD` s, so timers and the other nodes' topics are served meanwhile
(and after every message sent to DDS too, so that a reader on this executor, which takes one
message per wait, keeps up). A link is undone when either end is destroyed or its node is
removed; a message on its way to a destroyed subscription goes out by DDS instead.
``acpo-stack`` links its lock-step pair (``sim/observation``, ``executor/action``).

All ready entities of one wait are served, in rclpy's order (per node: timers, subscriptions,
guard conditions, clients, services; waitables first), before the next wait. Written against
rclpy 7.1.6 (Jazzy; pinned in ``requirements-ros.txt``): it uses the executor's internal
hooks (``_wait_for_ready_callbacks``' building blocks), so a new rclpy must pass
``tests/ros/test_executor.py`` before it is pinned. ``ACPO_EXECUTOR=rclpy`` in the environment
makes every node and ``acpo-stack`` use rclpy's own executor instead (:func:`make_executor`).
"""

from __future__ import annotations

import inspect
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any

from rclpy.event_handler import EventHandler
from rclpy.exceptions import InvalidHandle
from rclpy.executors import (
    ConditionReachedException,
    ExternalShutdownException,
    ShutdownException,
    SingleThreadedExecutor,
    TimeoutException,
)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.serialization import serialize_message
from rclpy.subscription import Subscription
from rclpy.utilities import timeout_sec_to_nsec
from rclpy.waitable import NumberOfEntities

from acpo_msgs_py.qos import ReaderCount

_KINDS = ("subscriptions", "timers", "clients", "services", "guards", "waitables")

#: Seconds between two turns whose wait set includes the cold entities (services, clients,
#: QoS-event handlers): the most they are served late.
EVENT_PERIOD = 0.1
EVENT_PERIOD_NS = int(EVENT_PERIOD * 1e9)

#: Seconds between two polls of the wait set while in-process deliveries keep the executor
#: busy: the most a timer or another topic's message is served late meanwhile.
LOCAL_POLL_PERIOD = 0.005
LOCAL_POLL_PERIOD_NS = int(LOCAL_POLL_PERIOD * 1e9)

#: How many messages a link remembers as sent to DDS too, to drop their copies coming back.
ECHOES = 64


class _Plan:
    """One wait set over a fixed set of entities, their handles held (entered) meanwhile."""

    def __init__(self, executor: LeanExecutor, nodes: list[Any], key: tuple) -> None:
        self.key = key
        self.nodes = nodes
        self.stack = ExitStack()
        self.subs: list[tuple[Any, Any]] = []  # (subscription, node)
        self.timers: list[tuple[Any, Any]] = []
        self.clients: list[tuple[Any, Any]] = []
        self.services: list[tuple[Any, Any]] = []
        self.guards: list[Any] = []
        self.node_guards: list[tuple[Any, Any]] = []
        self.waitables: list[tuple[Any, Any]] = []
        # Subscriptions served directly: a plain-function callback (not a coroutine).
        self.direct: set[int] = set()
        self.polled: list[tuple[Any, Any]] = []  # the waitables in this turn's wait set
        self.cold = False  # whether this turn's wait set holds the cold entities
        self.cold_due = 0  # time.monotonic_ns() of the next turn that holds them
        count = NumberOfEntities()
        try:
            for node in nodes:
                for kind, into in (
                    ("subscriptions", self.subs),
                    ("timers", self.timers),
                    ("clients", self.clients),
                    ("services", self.services),
                ):
                    for entity in getattr(node, kind):
                        if not executor.can_execute(entity):
                            continue
                        try:
                            self.stack.enter_context(entity.handle)
                        except InvalidHandle:
                            continue
                        into.append((entity, node))
                for gc in node.guards:
                    if executor.can_execute(gc):
                        try:
                            self.stack.enter_context(gc.handle)
                        except InvalidHandle:
                            continue
                        self.node_guards.append((gc, node))
                for waitable in node.waitables:
                    if executor.can_execute(waitable):
                        try:
                            self.stack.enter_context(waitable)
                        except InvalidHandle:
                            continue
                        self.waitables.append((waitable, node))
                        count += waitable.get_num_entities()
            for gc in (executor._guard, executor._sigint_gc):
                self.stack.enter_context(gc.handle)
                self.guards.append(gc)
            self.stack.enter_context(executor._context.handle)
            self.wait_set = _rclpy.WaitSet(
                count.num_subscriptions + len(self.subs),
                count.num_guard_conditions + len(self.guards) + len(self.node_guards),
                count.num_timers + len(self.timers),
                count.num_clients + len(self.clients),
                count.num_services + len(self.services),
                count.num_events,
                executor._context.handle,
            )
        except BaseException:
            self.stack.close()
            raise
        self.not_events = [w for w in self.waitables if not isinstance(w[0], EventHandler)]
        # Subscriptions fed in-process wait with the cold entities; the others on every turn.
        self.hot = [sub for sub, _ in self.subs if id(sub) not in executor._echoes]
        self.linked = [sub for sub, _ in self.subs if id(sub) in executor._echoes]
        for sub, _ in self.subs:
            if sub._callback_type is Subscription.CallbackType.MessageOnly and not (
                inspect.iscoroutinefunction(sub.callback)
            ):
                self.direct.add(id(sub))
        # Ready handle -> (rclpy's serving order, kind, entity, node), per kind of handle:
        # per node timers, subscriptions, guard conditions, clients, services.
        position = {id(node): i for i, node in enumerate(nodes)}
        self.lookup: dict[str, dict[int, tuple]] = {}
        for rank, (kind, rcl_kind, entities) in enumerate(
            (
                ("timer", "timer", self.timers),
                ("sub", "subscription", self.subs),
                ("guard", "guard_condition", self.node_guards),
                ("client", "client", self.clients),
                ("service", "service", self.services),
            )
        ):
            table = self.lookup[rcl_kind] = {}
            for i, (entity, node) in enumerate(entities):
                order = (position[id(node)], rank, i)
                table[entity.handle.pointer] = (order, kind, entity, node)

    def wait(self, timeout_nsec: int) -> bool:
        """Wait (``timeout_nsec`` < 0: without end); False if the wait was cut short at the
        cold entities' due time (module docstring) and so must be waited again."""
        ws = self.wait_set
        ws.clear_entities()
        for sub in self.hot:
            ws.add_subscription(sub.handle)
        for tmr, _ in self.timers:
            ws.add_timer(tmr.handle)
        for gc, _ in self.node_guards:
            if gc._executor_triggered:  # retrigger a guard that was triggered, not handled
                gc.trigger()
            ws.add_guard_condition(gc.handle)
        for gc in self.guards:
            ws.add_guard_condition(gc.handle)
        now = time.monotonic_ns()
        complete = True
        if now >= self.cold_due:
            self.cold_due = now + EVENT_PERIOD_NS
            self.cold, self.polled = True, self.waitables
            for sub in self.linked:
                ws.add_subscription(sub.handle)
            for cli, _ in self.clients:
                ws.add_client(cli.handle)
            for srv, _ in self.services:
                ws.add_service(srv.handle)
        else:
            self.cold, self.polled = False, self.not_events
            left = self.cold_due - now
            if timeout_nsec < 0 or timeout_nsec > left:
                timeout_nsec, complete = left, False
        for waitable, _ in self.polled:
            waitable.add_to_wait_set(ws)
        ws.wait(timeout_nsec)
        return complete

    def ready(self, kind: str) -> list[tuple]:
        """The lookup entries of the handles of ``kind`` the last wait found ready."""
        table = self.lookup[kind]
        return [table[p] for p in self.wait_set.get_ready_entities(kind) if p in table]

    def close(self) -> None:
        self.stack.close()


class LeanExecutor(SingleThreadedExecutor):
    """``SingleThreadedExecutor`` with a cached wait set and direct subscription callbacks
    (module docstring). Same API; ``spin_once(timeout)`` may return before the timeout
    when woken (by ``wake()``, a guard condition) with nothing to run, as callers that loop
    on a condition expect."""

    def __init__(self, *, context: Any = None) -> None:
        super().__init__(context=context)
        self._plan: _Plan | None = None
        self._recheck = True  # the entities may have changed since the plan was made
        self._ready: deque[tuple[Callable[[], Any], Any, Any]] = deque()
        self._served_tasks = False
        # In-process delivery (module docstring): the links, the deliveries waiting to be
        # served, and per linked subscription the messages also sent to DDS (their echoes).
        self._routes: list[_Route] = []
        self._echoes: dict[int, deque[bytes]] = {}
        self._local: deque[tuple[Callable[[], Any], Any, Any]] = deque()
        self._poll_due = 0
        self._spinner = 0  # the thread serving the deliveries (threading.get_ident())
        self._takes = {
            "sub": self._take_subscription,
            "timer": self._take_timer,
            "guard": self._take_guard_condition,
            "client": self._take_client,
            "service": self._take_service,
        }

    # ----------------------------------------------------------------- the wait
    def _key(self, nodes: list[Any]) -> tuple:
        """What the wait set holds: every node's entities, by identity. While a task is in
        progress (a coroutine callback, a handler not yet run) some entities may not run: then
        which may, as rclpy's ``can_execute`` says, is part of the key too."""
        key: list[Any] = []
        ok = self.can_execute if self._tasks else None  # no task: every entity may run
        for node in nodes:
            key.append(id(node))
            for kind in _KINDS:
                entities = getattr(node, kind)
                if ok is None:
                    key.extend(map(id, entities))
                else:
                    key.extend(id(e) if ok(e) else None for e in entities)
                key.append(kind)
        return tuple(key)

    def _wait_once(self, timeout_sec: Any, condition: Callable[[], bool]) -> None:
        """One wait; queue what became ready; raise like rclpy when nothing did."""
        if self._is_shutdown:
            raise ShutdownException()
        if condition():
            raise ConditionReachedException()
        nodes = list(self.get_nodes())
        if not self._served_tasks:
            # Tasks in progress (coroutines, create_task) run before the wait, as in rclpy;
            # the next turn waits even if they are still pending (no busy loop).
            self._served_tasks = True
            with self._tasks_lock:
                self._tasks = [t for t in self._tasks if not t[0].done()]
                pending = [t for t in reversed(self._tasks) if not t[0].executing()]
            self._ready.extend(t for t in pending if t[2] is None or t[2] in nodes)
            if self._ready:
                return
        self._served_tasks = False
        timeout = getattr(timeout_sec, "timeout", timeout_sec)
        self._collect(nodes, timeout_sec_to_nsec(timeout))
        if not self._ready and self._recheck:
            # Woken by a change of entities with nothing to run: what the new plan finds ready
            # now is served in this turn, as rclpy's wait set, built per turn, would.
            self._collect(list(self.get_nodes()), 0)
        if not self._ready:
            raise TimeoutException()

    def _collect(self, nodes: list[Any], timeout_nsec: int) -> None:
        """Wait on the plan for ``nodes`` (rebuilt if their entities changed); queue what
        became ready."""
        plan = self._plan
        if plan is None or self._recheck or self._tasks or plan.nodes != nodes:
            if self._routes:
                self._prune_routes(nodes)
            key = self._key(nodes)
            if plan is None or plan.key != key:
                self._drop_plan()
                plan = self._plan = _Plan(self, nodes, key)
            self._recheck = False
        deadline = time.monotonic_ns() + timeout_nsec if timeout_nsec >= 0 else None
        while True:
            complete = plan.wait(timeout_nsec)
            if self._is_shutdown:
                raise ShutdownException()
            if not self._context.ok():
                raise ExternalShutdownException()
            self._queue_ready(plan)
            if complete or self._ready or self._recheck:
                return
            # Cut short at the cold entities' due time with nothing ready: wait on (the
            # next turn holds them), for what is left of the caller's timeout.
            if deadline is not None:
                timeout_nsec = deadline - time.monotonic_ns()
                if timeout_nsec <= 0:
                    return

    def _queue_ready(self, plan: _Plan) -> None:
        """Queue the handlers of what the plan's last wait found ready, in rclpy's order."""
        ws = plan.wait_set
        guards_ready = ws.get_ready_entities("guard_condition")
        if self._guard is None or self._guard.handle.pointer in guards_ready:
            self._recheck = True  # woken: an entity or a node may have come or gone
        ready = self._ready
        for waitable, node in plan.polled:
            if waitable.is_ready(ws) and waitable.callback_group.can_execute(waitable):
                ready.append(
                    (self._make_handler(waitable, node, self._take_waitable), waitable, node)
                )
        entries = plan.ready("subscription")
        entries += (e for e in plan.ready("timer") if e[2].handle.is_timer_ready())
        if plan.node_guards:
            node_guards = plan.lookup["guard_condition"]
            for gc, _ in plan.node_guards:
                if gc.handle.pointer in guards_ready:
                    gc._executor_triggered = True
                if gc._executor_triggered:
                    entries.append(node_guards[gc.handle.pointer])
        if plan.cold:
            entries += plan.ready("client")
            entries += plan.ready("service")
        if len(entries) > 1:
            entries.sort(key=lambda e: e[0])
        for _, kind, entity, owner in entries:
            if not entity.callback_group.can_execute(entity):
                continue
            if kind == "sub" and id(entity) in plan.direct:
                ready.append((_DirectTake(entity, self._echoes.get(id(entity))), entity, owner))
            else:
                fn = self._takes[kind]
                ready.append((self._make_handler(entity, owner, fn), entity, owner))

    def _prune_routes(self, nodes: list[Any]) -> None:
        """Unlink what is no longer on this executor (a node removed, an entity destroyed)."""
        for route in list(self._routes):
            if route.node not in nodes or route.publisher not in route.node.publishers:
                self._unlink(route)
                continue
            for sub, node, _ in list(route.targets):
                if node not in nodes or sub not in node.subscriptions:
                    self._unlink_target(route, sub)

    def _unlink_target(self, route: _Route, sub: Any) -> None:
        """Take ``sub`` off ``route`` (and the route off its publisher once it feeds none)."""
        route.targets[:] = [t for t in route.targets if t[0] is not sub]
        self._echoes.pop(id(sub), None)
        self._drop_plan()
        if not route.targets and route in self._routes:
            self._unlink(route)

    def _unlink(self, route: _Route) -> None:
        self._routes.remove(route)
        for sub, _, _ in route.targets:
            self._echoes.pop(id(sub), None)
        route.targets.clear()
        route.publisher.__dict__.pop("publish", None)  # the class's own publish again
        self._drop_plan()

    def _drop_plan(self) -> None:
        self._recheck = True
        if self._plan is not None:
            self._plan.close()
            self._plan = None

    # ------------------------------------------------------------ in-process delivery
    def deliver_in_process(self, publisher: Any, subscription: Any) -> None:
        """Link ``publisher`` to ``subscription`` (module docstring): both of nodes on this
        executor, of the same topic, the subscription's callback a plain function. Undone
        when either is destroyed or its node is removed from the executor."""
        nodes = list(self.get_nodes())
        pub_node = next((n for n in nodes if publisher in n.publishers), None)
        sub_node = next((n for n in nodes if subscription in n.subscriptions), None)
        if pub_node is None or sub_node is None:
            raise ValueError("deliver_in_process: both nodes must be on this executor")
        if publisher.topic_name != subscription.topic_name:
            raise ValueError(
                f"deliver_in_process: {publisher.topic_name} is not {subscription.topic_name}"
            )
        if not subscription.raw:
            raise ValueError("deliver_in_process: the subscription must take serialized bytes")
        if subscription._callback_type is not Subscription.CallbackType.MessageOnly or (
            inspect.iscoroutinefunction(subscription.callback)
        ):
            raise ValueError("deliver_in_process: the callback must be a plain function")
        if id(subscription) in self._echoes:
            raise ValueError(f"deliver_in_process: {subscription.topic_name} is linked already")
        route = next((r for r in self._routes if r.publisher is publisher), None)
        if route is None:
            route = _Route(self, publisher, pub_node)
            self._routes.append(route)
            publisher.publish = route  # this instance's publish (undone by _unlink)
        # Room for every copy the subscription's history can hold, and those in flight.
        echoes: deque[bytes] = deque(maxlen=ECHOES + subscription.qos_profile.depth)
        route.targets.append((subscription, sub_node, echoes))
        self._echoes[id(subscription)] = echoes
        self._drop_plan()

    def _deliver(self, route: _Route, sub: Any, node: Any, msg: bytes) -> None:
        self._local.append((_LocalDelivery(route, sub, node, msg), sub, node))
        if threading.get_ident() != self._spinner:
            self.wake()  # published from another thread: the wait must end for it

    # ------------------------------------------------------- rclpy's entry points
    def wait_for_ready_callbacks(
        self, timeout_sec: Any = None, nodes: Any = None, condition: Callable[[], bool] = bool
    ) -> tuple[Callable[[], Any], Any, Any]:
        if nodes is not None:  # rclpy's path serves a subset of nodes; not used by the stack
            return super().wait_for_ready_callbacks(timeout_sec, nodes, condition)
        if not self._ready:
            condition = condition if callable(condition) else bool
            if self._local:
                self._spinner = threading.get_ident()
                now = time.monotonic_ns()
                if now < self._poll_due and not self._is_shutdown:
                    return self._local.popleft()
                # Due: poll the wait set (no waiting) before the next delivery.
                self._poll_due = now + LOCAL_POLL_PERIOD_NS
                try:
                    self._wait_once(0.0, condition)
                except TimeoutException:
                    pass
                if not self._ready:
                    return self._local.popleft()
            else:
                self._wait_once(timeout_sec, condition)
                self._spinner = threading.get_ident()
        return self._ready.popleft()

    def _spin_once_impl(self, timeout_sec: Any = None, wait_condition: Any = lambda: False):
        try:
            handler, _, _ = self.wait_for_ready_callbacks(timeout_sec, None, wait_condition)
        except (ShutdownException, TimeoutException, ConditionReachedException):
            return
        handler()
        if handler.exception() is not None:
            raise handler.exception()
        handler.result()

    def remove_node(self, node: Any) -> None:
        super().remove_node(node)
        self._ready = deque(r for r in self._ready if r[2] is not node)
        self._local = deque(r for r in self._local if r[2] is not node)
        self._prune_routes(list(self.get_nodes()))
        self._drop_plan()

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        done = super().shutdown(timeout_sec)
        self._ready.clear()
        self._local.clear()
        for route in list(self._routes):
            self._unlink(route)
        self._drop_plan()
        return done


class _Route:
    """A linked publisher's ``publish``: to its in-process subscriptions directly; to DDS only
    while other readers are matched (each such message remembered, to drop its echo)."""

    __slots__ = ("executor", "node", "publish_dds", "publisher", "readers", "targets")

    def __init__(self, executor: LeanExecutor, publisher: Any, node: Any) -> None:
        self.executor = executor
        self.publisher = publisher
        self.node = node
        self.publish_dds = type(publisher).publish.__get__(publisher)  # the class's publish
        self.readers = ReaderCount(publisher)  # the linked ones among them
        self.targets: list[tuple[Any, Any, deque[bytes]]] = []  # (sub, its node, echoes)

    def __call__(self, msg: Any) -> None:
        if not getattr(self.publisher, "_enabled", True):
            self.publish_dds(msg)  # an inactive lifecycle publisher: it says so, sends nothing
            return
        targets = self.targets
        data = msg if isinstance(msg, bytes) else serialize_message(msg)  # what DDS would give
        for sub, node, _ in targets:
            self.executor._deliver(self, sub, node, data)
        if self.readers() > len(targets):
            for _, _, echoes in targets:
                echoes.append(data)
            self.publish_dds(msg)
            # A reader on this executor takes one message per wait: poll before the next
            # delivery, so that it keeps up as it would without the link.
            self.executor._poll_due = 0

    def lost(self, sub: Any, msg: bytes) -> None:
        """``sub`` was destroyed with ``msg`` on its way: unlink it, send ``msg`` by DDS."""
        self.executor._unlink_target(self, sub)
        self.publish_dds(msg)


class _Served:
    """A handler the spin loop calls, with the Task-like ``exception()``/``result()`` it
    reads afterwards."""

    __slots__ = ("_error",)

    def __init__(self) -> None:
        self._error: BaseException | None = None

    def exception(self) -> BaseException | None:
        return self._error

    def result(self) -> None:
        return None


class _LocalDelivery(_Served):
    """One in-process message (its serialized bytes) for a linked subscription's callback,
    called in its callback group like :class:`_DirectTake` (a busy group: first in the
    queue again, so that a subscription's messages keep their order)."""

    __slots__ = ("msg", "node", "route", "sub")

    def __init__(self, route: _Route, sub: Any, node: Any, msg: bytes) -> None:
        super().__init__()
        self.route, self.sub, self.node, self.msg = route, sub, node, msg

    def __call__(self) -> None:
        sub = self.sub
        try:
            with sub.handle:
                pass
        except InvalidHandle:  # destroyed since the publish: the link is gone
            self.route.lost(sub, self.msg)
            return
        group = sub.callback_group
        if not group.beginning_execution(sub):
            executor = self.route.executor
            executor._local.appendleft((self, sub, self.node))
            executor._poll_due = 0  # serve the wait set (the task that holds the group)
            return
        try:
            sub.callback(self.msg)
        except BaseException as error:
            self._error = error
        finally:
            group.ending_execution(sub)


class _DirectTake(_Served):
    """Take one message from a subscription and call its (plain) callback, now, in its
    callback group."""

    __slots__ = ("echoes", "sub")

    def __init__(self, sub: Any, echoes: deque[bytes] | None = None) -> None:
        super().__init__()
        self.sub = sub
        self.echoes = echoes  # a linked subscription's messages that came in-process already

    def __call__(self) -> None:
        sub = self.sub
        group = sub.callback_group
        if not group.beginning_execution(sub):
            return  # its group is busy: the next wait reports it again
        try:
            with sub.handle:
                msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
            if msg_info is not None:
                msg = msg_info[0]
                echoes = self.echoes
                if echoes and msg in echoes:
                    echoes.remove(msg)  # DDS's copy of an in-process delivery: had it
                    return
                sub.callback(msg)
        except InvalidHandle:
            pass  # destroyed since the wait: nothing to take
        except BaseException as error:
            self._error = error
        finally:
            group.ending_execution(sub)


def make_executor(context: Any = None) -> SingleThreadedExecutor:
    """The executor the stack's processes spin: :class:`LeanExecutor`, or rclpy's
    ``SingleThreadedExecutor`` where ``ACPO_EXECUTOR=rclpy`` (a fallback, and the baseline
    of ``bench/ros_throughput.py --executor rclpy``)."""
    choice = os.environ.get("ACPO_EXECUTOR", "lean").strip().lower()
    if choice not in ("lean", "rclpy"):
        raise ValueError(f"ACPO_EXECUTOR={choice!r}: expected 'lean' or 'rclpy'")
    cls = SingleThreadedExecutor if choice == "rclpy" else LeanExecutor
    return cls(context=context)
