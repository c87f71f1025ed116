"""``acpo-inspect``: look at a running training graph without the ros2 CLI (PyPI installs).

Subcommands (each takes ``--namespace``, default ``/acpo`` as ``acpo-stack``, and
``--timeout S``; the graph must share this shell's ``ROS_DOMAIN_ID``):

* ``list``: the namespace's topics (and ``/diagnostics``) with their type, their publishers
  and subscribers (node names) and the QoS each endpoint announces (reliability, durability,
  liveliness and deadlines where not default; Fast DDS does not announce history and depth,
  so for a topic of the contract its contract profile is shown too);
* ``echo TOPIC [--count N] [--raw]``: each message decoded with the contract's codecs: the
  label header as named fields, arrays summarised (shape, min/mean/max, non-finite values),
  policies summarised (version, sha256, metadata, tensor names and shapes: safetensors, never
  unpickled), ``DiagnosticArray`` as a table; ``--raw``: rclpy's ``repr`` of the message;
* ``hz TOPIC [--window 50] [--duration S]``: the rate, as ``ros2 topic hz`` prints it;
* ``metrics [--count N]``: one line per learner epoch from ``learner/metrics`` (EpRet,
  EpCost, the algorithm's multipliers, fps) as the epochs finish.

TOPIC is a key of the topic contract (``observation``), a name relative to the namespace
(``sim/observation``) or an absolute one. A topic of the contract is read with the contract's
QoS, so a late joiner receives the latched policy; another topic with a QoS that its
publishers offer. ``--timeout S`` bounds every wait (for the graph, the next message):
after S seconds it says what it waited for and exits with status 1 (0: wait forever). Bad
input: one line, status 2; Ctrl-C: status 130.

A thin client: rclpy's graph API and ``acpo_msgs_py``'s codecs; the ``format_*`` and
``describe_*`` functions are pure (message in, text out).
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import math
import os
import re
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from acpo_learner.cli.errors import (
    FAILURE,
    INTERRUPTED,
    USAGE,
    OneLineParser,
    namespace_argument,
    positive_int,
    report,
    seconds_argument,
)
from acpo_msgs_py import DEFAULT_NAMESPACE, TOPICS, resolve
from acpo_msgs_py.middleware import use_stack_profile

PROG = "acpo-inspect"
#: Default ``--timeout`` of each subcommand, in seconds (an epoch can take minutes).
TIMEOUTS = {"list": 10.0, "echo": 30.0, "hz": 30.0, "metrics": 600.0}
#: How long the endpoints of the graph must stay unchanged before ``list`` prints them.
SETTLE_S = 1.0
#: A wait that lasts longer than this says on stderr what it waits for.
QUIET_WAIT_S = 1.0
_INFINITE_NS = 2**63 - 1
_NODE_IDS = itertools.count()


class InspectError(RuntimeError):
    """A failure of the command (nothing arrived in time, an unusable topic): exit status 1."""


class BadTopic(ValueError):
    """A TOPIC argument that is no valid topic name: exit status 2."""


class Interrupted(Exception):
    """Ctrl-C or SIGTERM during a wait."""


# ------------------------------------------------------------------ pure formatting
def format_number(value: float, spec: str = ".4g") -> str:
    return f"{value:{spec}}" if math.isfinite(value) else str(value)


def summarize_array(name: str, values: Any) -> str:
    """``'obs  (4, 17) float32  min -1.2 mean 0.03 max 2.5'``, plus the count of non-finite
    values when there are any."""
    a = np.asarray(values)
    text = f"{name}  {tuple(a.shape)} {a.dtype}"
    if a.size == 0:
        return f"{text}  empty"
    if a.dtype.kind in "fc":
        finite = np.isfinite(a)
        good = a[finite]
    else:
        finite, good = np.ones(a.shape, bool), a
    if good.size:
        text += (
            f"  min {format_number(float(good.min()))} mean {format_number(float(good.mean()))}"
            f" max {format_number(float(good.max()))}"
        )
    bad = int(a.size - finite.sum())
    if bad:
        nan = int(np.isnan(a).sum())
        text += f"  NON-FINITE {bad} of {a.size} ({nan} nan, {bad - nan} inf)"
    return text


#: Header integers shown in hexadecimal: identities, digests and checksums.
HEX_KEYS = ("learner", "sha", "attempt", "node", "crc")


def format_header(header: Any) -> str:
    """A decoded label header (:class:`acpo_msgs_py.codec.Header`) as named fields; the
    protocol identities in hex, omitted when 0 (as in the label)."""
    parts = [header.kind]
    for key, value in header._asdict().items():
        if key == "kind" or (key in HEX_KEYS and not value):
            continue
        parts.append(f"{key}=0x{value:x}" if key in HEX_KEYS else f"{key}={value}")
    return " ".join(parts)


def format_layout(msg: Any) -> str:
    """The axes of a MultiArray as the contract writes layouts: ``[1 header, 4 env, 17 obs]``."""
    dims = list(msg.layout.dim)
    parts = [f"{d.size} {d.label}" for d in dims[1:]]
    if dims:
        first = "header" if str(dims[0].label).startswith("acpo/") else str(dims[0].label)
        parts.insert(0, f"{dims[0].size} {first}")
    return "[" + ", ".join(parts) + "]"


def format_array_message(msg: Any) -> list[str]:
    """A ``Float32MultiArray``: header fields, layout, one summary line per field."""
    from acpo_msgs_py import codec

    try:
        view = codec.view_array(msg)
    except codec.MessageError as err:
        return [
            f"(not an ACPO array message: {err})",
            f"  layout {format_layout(msg)}",
            "  " + summarize_array("data", np.asarray(msg.data, np.float32)),
        ]
    lines = [format_header(view.header), f"  layout {format_layout(msg)}"]
    lines += ["  " + summarize_array(name, values) for name, values in view.fields.items()]
    if view.error:
        lines.append(f"  INVALID: {view.error}")
    return lines


def format_policy_message(msg: Any, max_value: int = 100) -> list[str]:
    """A ``UInt8MultiArray`` policy: label, metadata, tensors (from the safetensors payload,
    after its sha256 is checked; nothing is unpickled)."""
    from acpo_msgs_py import codec

    try:
        label = codec.decode_policy_label(msg)
    except codec.MessageError as err:
        return [f"(not an ACPO policy message: {err})", f"  {len(msg.data)} bytes"]
    ids = "".join(
        f" {key}={value}"
        for key, value in (("learner", f"0x{label.learner:x}"), ("announce", label.announce))
        if label._asdict()[key]
    )
    lines = [
        f"policy version={label.version} sha256={label.sha256}{ids}",
        f"  payload {len(msg.data)} bytes (safetensors)",
    ]
    try:
        policy = codec.decode_policy(msg)
    except codec.MessageError as err:
        return [*lines, f"  INVALID: {err}"]
    lines.append(f"  metadata ({len(policy.metadata)}):")
    width = max((len(k) for k in policy.metadata), default=0)
    for key, value in sorted(policy.metadata.items()):
        shown = value if len(value) <= max_value else value[: max_value - 3] + "..."
        lines.append(f"    {key:<{width}}  {shown}")
    lines.append(f"  tensors ({len(policy.tensors)}):")
    lines += ["    " + summarize_array(k, v) for k, v in sorted(policy.tensors.items())]
    return lines


LEVEL_NAMES = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


def _level(level: Any) -> str:
    code = level[0] if isinstance(level, bytes | bytearray) else int(level)
    return LEVEL_NAMES.get(code, str(code))


def format_diagnostics(msg: Any) -> list[str]:
    """A ``DiagnosticArray`` as a table: level, name and message per status, then its
    hardware id and key/values, aligned."""
    if not msg.status:
        return ["(no status)"]
    name_width = max(len(s.name) for s in msg.status)
    lines = [f"{'LEVEL':<6} {'NAME':<{name_width}}  MESSAGE"]
    for status in msg.status:
        lines.append(f"{_level(status.level):<6} {status.name:<{name_width}}  {status.message}")
        pairs = [("hardware_id", status.hardware_id)] if status.hardware_id else []
        pairs += [(kv.key, kv.value) for kv in status.values]
        width = max((len(k) for k, _ in pairs), default=0)
        lines += [f"       {key:<{width}}  {value}" for key, value in pairs]
    return lines


def format_message(msg: Any) -> list[str]:
    """Any message of the contract, decoded (others: rclpy's repr)."""
    from acpo_msgs_py.codec import message_class

    formatters = {
        "std_msgs/msg/Float32MultiArray": format_array_message,
        "std_msgs/msg/UInt8MultiArray": format_policy_message,
        "diagnostic_msgs/msg/DiagnosticArray": format_diagnostics,
    }
    for type_name, formatter in formatters.items():
        if isinstance(msg, message_class(type_name)):
            return formatter(msg)
    return [repr(msg)]


def format_echo(msg: Any, topic: str, index: int, raw: bool = False) -> str:
    """One ``echo`` block: a separator line naming the topic and the message's number."""
    type_name = f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"
    body = [repr(msg)] if raw else format_message(msg)
    return "\n".join([f"--- {topic} #{index} [{type_name}]", *body])


# ------------------------------------------------------------------ QoS and graph
def _seconds(ns: int) -> str:
    return f"{ns / 1e9:g} s"


def _set(ns: int) -> bool:
    """A QoS duration other than 'default' (0) and 'infinite'."""
    return 0 < ns < _INFINITE_NS


def describe_qos(profile: Any) -> str:
    """``'RELIABLE TRANSIENT_LOCAL KEEP_LAST(1) liveliness AUTOMATIC lease 2 s'``: history
    when known (the graph may report UNKNOWN), liveliness, deadline and lifespan when not
    default."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, ReliabilityPolicy

    parts = [
        ReliabilityPolicy(profile.reliability).name,
        DurabilityPolicy(profile.durability).name,
    ]
    history = HistoryPolicy(profile.history)
    if history == HistoryPolicy.KEEP_LAST:
        parts.append(f"KEEP_LAST({profile.depth})")
    elif history == HistoryPolicy.KEEP_ALL:
        parts.append("KEEP_ALL")
    liveliness = LivelinessPolicy(profile.liveliness)
    lease = profile.liveliness_lease_duration.nanoseconds
    default = (LivelinessPolicy.AUTOMATIC, LivelinessPolicy.SYSTEM_DEFAULT)
    if liveliness not in default or _set(lease):
        parts.append(f"liveliness {liveliness.name}")
        if _set(lease):
            parts.append(f"lease {_seconds(lease)}")
    for name in ("deadline", "lifespan"):
        ns = getattr(profile, name).nanoseconds
        if _set(ns):
            parts.append(f"{name} {_seconds(ns)}")
    return " ".join(parts)


class Endpoint(NamedTuple):
    node: str  # fully qualified node name
    qos: str  # describe_qos of what it announces


class TopicInfo(NamedTuple):
    name: str
    types: tuple[str, ...]
    publishers: tuple[Endpoint, ...]
    subscribers: tuple[Endpoint, ...]


def contract_key(name: str) -> str | None:
    """The key of :data:`acpo_msgs_py.TOPICS` whose topic ``name`` (fully qualified) is, in
    whatever namespace, or None."""
    for key, topic in TOPICS.items():
        if topic.name.startswith("/"):
            if name == topic.name:
                return key
        elif name.endswith("/" + topic.name):
            return key
    return None


def format_topics(topics: Sequence[TopicInfo]) -> str:
    """The ``list`` output: per topic, its type(s), its contract QoS if it has one, and one
    line per endpoint."""
    from acpo_msgs_py.qos import qos_for

    if not topics:
        return "(no topics)"
    lines = []
    for topic in topics:
        pubs, subs = len(topic.publishers), len(topic.subscribers)
        lines.append(
            f"{topic.name}  [{', '.join(topic.types)}]  "
            f"{pubs} publisher{'s' * (pubs != 1)}, {subs} subscriber{'s' * (subs != 1)}"
        )
        key = contract_key(topic.name)
        if key is not None:
            lines.append(f"  contract     {TOPICS[key].qos}: {describe_qos(qos_for(key))}")
        width = max((len(e.node) for e in (*topic.publishers, *topic.subscribers)), default=0)
        for role, endpoints in (
            ("publisher", topic.publishers),
            ("subscriber", topic.subscribers),
        ):
            lines += [f"  {role:<11}  {e.node:<{width}}  {e.qos}" for e in endpoints]
    return "\n".join(lines)


def _node_name(info: Any) -> str:
    return f"{info.node_namespace.rstrip('/')}/{info.node_name}"


def in_namespace(name: str, namespace: str) -> bool:
    return name.startswith(namespace.rstrip("/") + "/")


def graph_topics(node: Any, namespace: str) -> list[TopicInfo]:
    """The namespace's topics and ``/diagnostics`` as the graph shows them to ``node`` (its
    own endpoints left out)."""
    own = node.get_fully_qualified_name()
    out = []
    for name, types in sorted(node.get_topic_names_and_types()):
        if not (in_namespace(name, namespace) or name == TOPICS["diagnostics"].name):
            continue
        ends = []
        for infos in (
            node.get_publishers_info_by_topic(name),
            node.get_subscriptions_info_by_topic(name),
        ):
            found = [Endpoint(_node_name(i), describe_qos(i.qos_profile)) for i in infos]
            ends.append(tuple(sorted(e for e in found if e.node != own)))
        if ends[0] or ends[1]:
            out.append(TopicInfo(name, tuple(types), ends[0], ends[1]))
    return out


# ------------------------------------------------------------------ rate
class Rate(NamedTuple):
    hz: float
    min: float
    max: float
    std: float
    window: int  # periods


def rate_stats(stamps: Sequence[float]) -> Rate | None:
    """The rate of arrival times ``stamps`` (seconds, ascending); None with fewer than two."""
    if len(stamps) < 2:
        return None
    periods = np.diff(np.asarray(stamps, dtype=float))
    mean = float(periods.mean())
    hz = 1.0 / mean if mean > 0 else math.inf
    return Rate(hz, float(periods.min()), float(periods.max()), float(periods.std()), periods.size)


def format_rate(rate: Rate | None) -> str:
    if rate is None:
        return "no new messages"
    return (
        f"average rate: {rate.hz:.3f} Hz  min: {rate.min:.4f}s max: {rate.max:.4f}s "
        f"std dev: {rate.std:.5f}s window: {rate.window}"
    )


# ------------------------------------------------------------------ metrics
#: Statistics that are constraint multipliers (Lagrange multipliers, ADMM duals and slacks,
#: trust-region duals): ``<algo>/lambda``, ``acpo/xi``, ``cpo/nu_star``, ``/k`` per cost.
MULTIPLIER = re.compile(r"[a-z0-9_]+/(lambda|xi|nu|lambda_star|nu_star)(/\d+)?")


class Column(NamedTuple):
    title: str
    key: str
    spec: str


def metrics_columns(values: dict[str, float]) -> list[Column]:
    """The ``metrics`` table's columns for an epoch's statistics: EpRet, EpCost (one per
    constraint when there are several), the multipliers present, fps."""
    columns = [Column("EpRet", "episode/return", ".1f")]
    if "episode/cost" in values:
        columns.append(Column("EpCost", "episode/cost", ".2f"))
    else:
        costs = sorted(
            (k for k in values if re.fullmatch(r"episode/cost/\d+", k)),
            key=lambda k: int(k.rsplit("/", 1)[1]),
        )
        columns += [Column(f"EpCost/{k.rsplit('/', 1)[1]}", k, ".2f") for k in costs]
    columns += [Column(k, k, ".4g") for k in values if MULTIPLIER.fullmatch(k)]
    columns.append(Column("fps", "time/fps", ".0f"))
    return columns


def _width(column: Column) -> int:
    return max(len(column.title), 9)


def format_metrics_header(columns: Sequence[Column]) -> str:
    return "  ".join([f"{'epoch':>6}", *(f"{c.title:>{_width(c)}}" for c in columns)])


def format_metrics_row(epoch: int, values: dict[str, float], columns: Sequence[Column]) -> str:
    cells = [f"{epoch:>6}"]
    for c in columns:
        text = format_number(values[c.key], c.spec) if c.key in values else "-"
        cells.append(f"{text:>{_width(c)}}")
    return "  ".join(cells)


# ------------------------------------------------------------------ the ROS side
class Session:
    """One command's rclpy context, a light node (no parameter services, no rosout) and an
    executor; :meth:`wait` spins with a deadline."""

    def __init__(self, stop: Any = None, note: Callable[[str], None] | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        use_stack_profile()  # acpo_msgs_py/middleware.py
        self.stop, self.note = stop, note or (lambda text: None)
        self.context = Context()
        # args=None: rclpy reads sys.argv, so `--ros-args ...` after the command is honoured
        rclpy.init(args=None, context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = rclpy.create_node(
                f"_acpo_inspect_{os.getpid()}_{next(_NODE_IDS)}",
                context=self.context,
                start_parameter_services=False,
                enable_rosout=False,
            )
        except Exception:
            rclpy.try_shutdown(context=self.context)
            raise
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        if stop is not None:
            stop.executor = self.executor

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        import rclpy

        if self.stop is not None:
            self.stop.executor = None
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def wait(self, ready: Callable[[], bool], timeout: float | None, what: str) -> None:
        """Spin until ``ready()``; :class:`InspectError` after ``timeout`` seconds (None or 0:
        never), :class:`Interrupted` on Ctrl-C. A wait longer than :data:`QUIET_WAIT_S` says
        on stderr what it waits for."""
        start = time.monotonic()
        deadline = start + timeout if timeout else None
        told = False
        while not ready():
            if self.stop is not None and self.stop.requested:
                raise Interrupted
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                raise InspectError(f"timed out after {timeout:g} s waiting for {what}")
            if what and not told and now - start >= QUIET_WAIT_S:
                limit = f"up to {timeout:g} s" if deadline else "no timeout"
                self.note(f"waiting for {what} ({limit})")
                told = True
            step = 0.1 if deadline is None else min(0.1, deadline - now)
            self.executor.spin_once(timeout_sec=max(step, 0.0))


def resolve_topic(topic: str, namespace: str) -> str:
    """The fully qualified name of TOPIC: a contract key, a name relative to ``namespace``,
    or an absolute name; :class:`BadTopic` for an invalid name."""
    from rclpy.validate_full_topic_name import validate_full_topic_name

    if topic in TOPICS:
        name = resolve(topic, namespace)
    elif topic.startswith("/"):
        name = topic
    else:
        name = f"{namespace.rstrip('/')}/{topic}"
    try:
        validate_full_topic_name(name)
    except Exception as err:  # rclpy's InvalidTopicNameException
        raise BadTopic(f"invalid topic name {topic!r}: {str(err).splitlines()[0]}") from None
    return name


def _message_class(type_name: str) -> type:
    package, _, cls = type_name.replace("/msg/", "/").partition("/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), cls)
    except (ImportError, AttributeError):
        raise InspectError(f"message type {type_name} is not installed here") from None


def _offered_qos(infos: Sequence[Any]) -> Any:
    """A reader QoS that matches every publisher: best effort if one is, transient local if
    all are (what ``ros2 topic echo`` does)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(depth=10)
    if infos and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos):
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos):
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    return qos


def _subscribe(
    session: Session,
    name: str,
    timeout: float | None,
    callback: Callable[[Any], None],
    raw: bool = False,
) -> None:
    """Subscribe to ``name``: a contract topic with the contract's reader QoS, another one
    (once the graph shows it) with a QoS its publishers offer."""
    from acpo_msgs_py import codec
    from acpo_msgs_py.qos import qos_for

    node, key = session.node, contract_key(name)
    if key is not None:
        cls, qos = codec.message_class(TOPICS[key].msg_type), qos_for(key, reader=True)
    else:
        types: list[str] = []

        def found() -> bool:
            types[:] = dict(node.get_topic_names_and_types()).get(name, [])
            return bool(types)

        session.wait(found, timeout, f"topic {name} to appear in the graph")
        cls = _message_class(types[0])
        qos = _offered_qos(node.get_publishers_info_by_topic(name))
    node.create_subscription(cls, name, lambda msg: callback(msg), qos, raw=raw)


# ------------------------------------------------------------------ subcommands
Out = Callable[[str], None]


def _stderr(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


def _stdout(text: str) -> None:
    print(text, flush=True)


def inspect_list(
    namespace: str = DEFAULT_NAMESPACE,
    timeout: float | None = TIMEOUTS["list"],
    out: Out = _stdout,
    note: Out = _stderr,
    stop: Any = None,
) -> list[TopicInfo]:
    """Print (and return) the namespace's topics once the graph has settled: some topic of
    the namespace shows, and the endpoints stay the same for :data:`SETTLE_S`."""
    with Session(stop=stop, note=note) as session:
        state: dict[str, Any] = {"topics": None, "since": 0.0}

        def settled() -> bool:
            topics = graph_topics(session.node, namespace)
            now = time.monotonic()
            if topics != state["topics"]:
                state["topics"], state["since"] = topics, now
            mine = any(in_namespace(t.name, namespace) for t in topics)
            return mine and now - state["since"] >= SETTLE_S

        domain = os.environ.get("ROS_DOMAIN_ID", "0")
        what = f"topics in namespace {namespace} (ROS_DOMAIN_ID={domain})"
        try:
            session.wait(settled, timeout, what)
        except InspectError:
            if not any(in_namespace(t.name, namespace) for t in state["topics"] or []):
                raise
        topics = state["topics"]
    out(format_topics(topics))
    return topics


def inspect_echo(
    topic: str,
    namespace: str = DEFAULT_NAMESPACE,
    count: int | None = None,
    raw: bool = False,
    timeout: float | None = TIMEOUTS["echo"],
    out: Out = _stdout,
    note: Out = _stderr,
    stop: Any = None,
) -> int:
    """Print ``count`` messages (None: until Ctrl-C) of TOPIC; returns how many it printed."""
    name = resolve_topic(topic, namespace)
    received: deque = deque()
    with Session(stop=stop, note=note) as session:
        _subscribe(session, name, timeout, received.append)
        shown = 0
        while count is None or shown < count:
            session.wait(lambda: bool(received), timeout, f"a message on {name}")
            shown += 1
            out(format_echo(received.popleft(), name, shown, raw))
    return shown


def inspect_hz(
    topic: str,
    namespace: str = DEFAULT_NAMESPACE,
    window: int = 50,
    duration: float | None = None,
    timeout: float | None = TIMEOUTS["hz"],
    out: Out = _stdout,
    note: Out = _stderr,
    stop: Any = None,
    period: float = 1.0,
) -> Rate | None:
    """Print the rate of TOPIC every ``period`` seconds over the last ``window`` messages,
    for ``duration`` seconds after the first message (None: until Ctrl-C); returns the last
    rate."""
    name = resolve_topic(topic, namespace)
    stamps: deque[float] = deque(maxlen=window + 1)
    total = [0]

    def arrived(_: Any) -> None:
        stamps.append(time.monotonic())
        total[0] += 1

    with Session(stop=stop, note=note) as session:
        _subscribe(session, name, timeout, arrived, raw=True)
        session.wait(lambda: bool(stamps), timeout, f"a message on {name}")
        end = None if duration is None else stamps[0] + duration
        last, seen, rate = stamps[0], 0, None
        while end is None or time.monotonic() < end:
            wake = last + period if end is None else min(last + period, end)
            session.wait(lambda wake=wake: time.monotonic() >= wake, None, "")
            last = time.monotonic()
            # like ros2 topic hz: a report without a message since the last one says so
            rate = rate_stats(stamps) if total[0] != seen else None
            seen = total[0]
            out(format_rate(rate))
    return rate


def inspect_metrics(
    namespace: str = DEFAULT_NAMESPACE,
    count: int | None = None,
    timeout: float | None = TIMEOUTS["metrics"],
    out: Out = _stdout,
    note: Out = _stderr,
    stop: Any = None,
) -> list[Any]:
    """Print one table line per learner epoch (``count`` of them, None: until Ctrl-C) as the
    metrics arrive; returns the decoded :class:`~acpo_msgs_py.codec.Metrics`."""
    from acpo_msgs_py import codec

    name = resolve("metrics", namespace)
    received: deque = deque()
    shown: list[Any] = []
    columns: list[Column] | None = None
    with Session(stop=stop, note=note) as session:
        _subscribe(session, name, timeout, received.append)
        while count is None or len(shown) < count:
            session.wait(lambda: bool(received), timeout, f"the next epoch's metrics on {name}")
            try:
                metrics = codec.decode_metrics(received.popleft())
            except codec.MessageError as err:
                note(f"warning: skipped a message: {err}")
                continue
            if columns is None:
                columns = metrics_columns(metrics.values)
                out(format_metrics_header(columns))
            out(format_metrics_row(metrics.epoch, metrics.values, columns))
            shown.append(metrics)
    return shown


# ------------------------------------------------------------------ command line
def build_parser() -> OneLineParser:
    parser = OneLineParser(prog=PROG, description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, text: str) -> argparse.ArgumentParser:
        sub = commands.add_parser(name, help=text, description=text)
        sub.error = parser.error  # one line, exit 2, from every subcommand too
        sub.add_argument(
            "--namespace",
            type=namespace_argument,
            default=DEFAULT_NAMESPACE,
            help=f"the graph's namespace (default {DEFAULT_NAMESPACE}, as acpo-stack's)",
        )
        sub.add_argument(
            "--timeout",
            type=seconds_argument(True),
            default=TIMEOUTS[name],
            metavar="S",
            help=f"give up after S s of waiting (default {TIMEOUTS[name]:g}; 0: wait forever)",
        )
        return sub

    command("list", "the namespace's topics, types, endpoints and QoS")
    echo = command("echo", "print a topic's messages, decoded")
    echo.add_argument("topic", help="contract key, name relative to the namespace, or absolute")
    echo.add_argument("--count", type=positive_int, help="stop after N messages")
    echo.add_argument("--raw", action="store_true", help="print rclpy's repr of each message")
    hz = command("hz", "the rate of a topic")
    hz.add_argument("topic", help="contract key, name relative to the namespace, or absolute")
    hz.add_argument("--window", type=positive_int, default=50, help="periods averaged")
    hz.add_argument("--duration", type=seconds_argument(False), metavar="S", help="stop after S s")
    metrics = command("metrics", "a live table of the learner's epochs")
    metrics.add_argument("--count", type=positive_int, help="stop after N epochs")
    return parser


def main(argv: list[str] | None = None) -> int:
    import rclpy

    from acpo_msgs_py.run import StopOnSignal

    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(rclpy.utilities.remove_ros_args(["x", *argv])[1:])
    timeout = args.timeout or None
    common = {"namespace": args.namespace, "timeout": timeout}
    stop = StopOnSignal()
    try:
        with stop:
            if args.command == "list":
                inspect_list(stop=stop, **common)
            elif args.command == "echo":
                inspect_echo(args.topic, count=args.count, raw=args.raw, stop=stop, **common)
            elif args.command == "hz":
                inspect_hz(
                    args.topic, window=args.window, duration=args.duration, stop=stop, **common
                )
            else:
                inspect_metrics(count=args.count, stop=stop, **common)
    except (Interrupted, KeyboardInterrupt):
        print(file=sys.stderr)
        return INTERRUPTED
    except BadTopic as error:
        return report(PROG, error, USAGE)
    except InspectError as error:
        return report(PROG, error, FAILURE)
    except BrokenPipeError:  # `acpo-inspect echo ... | head`
        sys.stderr.close()
        return 0
    if stop.requested:
        print(file=sys.stderr)
        return INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
