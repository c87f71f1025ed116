"""``acpo-record``: record a running training graph's topics to a rosbag2 MCAP bag.

What ``ros2 bag record -s mcap`` would write, for PyPI installs (no rosbag2 there): a
directory ``NAME/`` holding ``NAME.mcap`` and rosbag2's ``metadata.yaml`` (bag version 9, as
Jazzy writes), every schema embedded as ``ros2msg`` text with its dependencies, messages as
``cdr``, each channel's ``offered_qos_profiles`` as rosbag2 writes them. ``ros2 bag info`` /
``ros2 bag play`` on a Jazzy machine and Foxglove open it as it is.

Recorded: every topic of ``--namespace`` (default ``/acpo``, as ``acpo-stack``'s) and
``/diagnostics``; the graph is scanned again every second, so topics that appear later are
recorded from then on. The topics of the contract (``acpo_msgs_py.topics.TOPICS``) are
subscribed at once with the contract's reader QoS, so the latched policy is recorded as a
late joiner gets it; other topics with a QoS their publishers offer. Subscriptions are raw:
the CDR bytes rclpy receives are written as they are (nothing is deserialised or serialised
again, so recording cannot change the data), stamped with the middleware's receive time.

Writing uses ``rosbags`` (its rosbag2 writer with the MCAP storage plugin; the message
definitions come from its Jazzy typestore). Ctrl-C or SIGTERM finalise the bag (the MCAP
summary and ``metadata.yaml``) and exit with status 130; ``--duration S`` stops after S
seconds (status 0). ``--timeout S`` bounds the wait for the namespace's first topic (status 1
after it, nothing written). Bad input, an existing output: one line, status 2.

In-process use (``acpo-stack --record PATH``): :class:`Recorder` on a node of the stack's
context and executor; :meth:`Recorder.finish` takes what is still queued and closes the bag.
"""

from __future__ import annotations

import datetime
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from acpo_learner.cli.errors import (
    FAILURE,
    INTERRUPTED,
    USAGE,
    OneLineParser,
    namespace_argument,
    report,
    seconds_argument,
)
from acpo_msgs_py import DEFAULT_NAMESPACE, TOPICS, resolve
from acpo_msgs_py.middleware import use_stack_profile

PROG = "acpo-record"
#: rosbag2 bag format version written (Jazzy's).
BAG_VERSION = 9
#: How often the graph is scanned for new topics, in seconds.
RESCAN_S = 1.0
#: Default ``--timeout``: how long to wait for the namespace's first topic.
TIMEOUT_S = 30.0
#: A wait longer than this says on stderr what it waits for.
QUIET_WAIT_S = 1.0


class RecordError(RuntimeError):
    """A failure of the command (nothing to record in time): exit status 1."""


def default_bag_name(now: datetime.datetime | None = None) -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS``, as ``ros2 bag record`` names its bags."""
    now = now or datetime.datetime.now()
    return now.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


def in_scope(name: str, namespace: str) -> bool:
    """Whether topic ``name`` is recorded: in ``namespace`` or ``/diagnostics``."""
    return name.startswith(namespace.rstrip("/") + "/") or name == TOPICS["diagnostics"].name


def _qos_time(ns: int) -> Any:
    from rosbags.interfaces import QosTime

    ns = max(int(ns), 0)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def bag_qos(profile: Any) -> Any:
    """An rclpy ``QoSProfile`` as rosbags' ``Qos`` (what goes into ``offered_qos_profiles``).
    Durations as rmw gives them: 0 is 'default', 2**63-1 ns 'infinite'."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability

    def enum(cls: Any, value: Any) -> Any:
        return cls.__members__.get(getattr(value, "name", ""), cls.UNKNOWN)

    return Qos(
        history=enum(QosHistory, profile.history),
        depth=int(profile.depth),
        reliability=enum(QosReliability, profile.reliability),
        durability=enum(QosDurability, profile.durability),
        deadline=_qos_time(profile.deadline.nanoseconds),
        lifespan=_qos_time(profile.lifespan.nanoseconds),
        liveliness=enum(QosLiveliness, profile.liveliness),
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _contract_key(name: str, namespace: str) -> str | None:
    for key in TOPICS:
        if resolve(key, namespace) == name:
            return key
    return None


class Recorder:
    """Record ``namespace``'s topics and ``/diagnostics`` into the bag directory ``path``.

    ``node`` is an rclpy node that the caller spins (any executor; writes are serialised by a
    lock). The bag is created here (``rosbags.rosbag2.WriterError`` if ``path`` exists). A
    topic gets its connection in the bag with its first message, so a topic that never
    carries one is not in the bag. ``note`` receives one-line remarks (a topic skipped).
    """

    def __init__(
        self,
        node: Any,
        path: str | os.PathLike,
        namespace: str = DEFAULT_NAMESPACE,
        rescan_period: float = RESCAN_S,
        compress: bool = False,
        note: Callable[[str], None] | None = None,
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
        from rosbags.typesys import Stores, get_typestore

        if not namespace.startswith("/"):
            raise ValueError(f"namespace must be absolute, got {namespace!r}")
        self.node, self.namespace = node, namespace
        self.path = Path(path)
        self.note = note or (lambda text: node.get_logger().warning(text))
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        if compress:  # zstd-compressed MCAP chunks, which every MCAP reader reads
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        # rosbag2's name for the first (here: only) file of a bag, NAME_0.mcap; rosbags writes
        # NAME.mcap. The file is open; the name that metadata.yaml lists is the storage's path.
        storage = self.writer.storage
        self.mcap_path = storage.path.with_name(f"{self.path.name}_0.mcap")
        storage.path.rename(self.mcap_path)
        storage.path = self.mcap_path
        self.counts: dict[str, int] = {}
        self._connections: dict[str, Any] = {}
        self._subs: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self._lock = threading.Lock()
        self._closed = False
        self.last_message = 0.0  # time.monotonic() of the last message written
        for key in TOPICS:  # the contract's topics at once: the first messages count
            self._subscribe(resolve(key, namespace), TOPICS[key].msg_type)
        self.scan()
        self._timer = node.create_timer(rescan_period, self.scan) if rescan_period > 0 else None

    # ------------------------------------------------------------------ subscriptions
    def scan(self) -> None:
        """Subscribe to the topics in scope that the graph shows and that are not yet."""
        if self._closed:
            return
        for name, types in self.node.get_topic_names_and_types():
            if name in self._subs or name in self._skipped or not in_scope(name, self.namespace):
                continue
            if len(types) != 1:
                self._skip(name, f"it has {len(types)} types ({', '.join(types)})")
                continue
            self._subscribe(name, types[0])

    def _skip(self, name: str, why: str) -> None:
        self._skipped.add(name)
        self.note(f"not recording {name}: {why}")

    def _subscribe(self, name: str, msg_type: str) -> None:
        import importlib

        from acpo_msgs_py.qos import qos_for, quiet_events

        if msg_type not in self.typestore.fielddefs:
            self._skip(name, f"type {msg_type} is not in rosbags' Jazzy typestore")
            return
        package, _, cls_name = msg_type.replace("/msg/", "/").partition("/")
        try:
            cls = getattr(importlib.import_module(f"{package}.msg"), cls_name)
        except (ImportError, AttributeError):
            self._skip(name, f"type {msg_type} is not installed here")
            return
        key = _contract_key(name, self.namespace)
        qos = qos_for(key, reader=True) if key is not None else self._offered(name)

        def received(data: bytes, info: dict, name: str = name, msg_type: str = msg_type) -> None:
            self._write(name, msg_type, data, info)

        # No QoS-event handlers: each is one more waitable in every wait of the executor
        # (acpo_msgs_py.qos.quiet_events), which the lock-step exchange shares with us.
        self._subs[name] = self.node.create_subscription(
            cls, name, received, qos, raw=True, event_callbacks=quiet_events(False)
        )

    def _offered(self, name: str) -> Any:
        """A reader QoS that matches every publisher of ``name`` (as ``ros2 bag record``
        adapts to them): best effort if one is, transient local if all are."""
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        infos = self.node.get_publishers_info_by_topic(name)
        qos = QoSProfile(depth=100)
        latched = DurabilityPolicy.TRANSIENT_LOCAL
        if infos and all(i.qos_profile.durability == latched for i in infos):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
        if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos):
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        return qos

    def offered_profiles(self, name: str) -> list[Any]:
        """``offered_qos_profiles`` of ``name``: one per publisher the graph shows. A topic of
        the contract gets the contract's writer profile (the graph does not announce history
        and depth); others what the graph reports."""
        from acpo_msgs_py.qos import qos_for

        infos = [
            i
            for i in self.node.get_publishers_info_by_topic(name)
            if i.node_name != self.node.get_name() or i.node_namespace != self.node.get_namespace()
        ]
        key = _contract_key(name, self.namespace)
        if key is not None:
            return [bag_qos(qos_for(key))] * max(len(infos), 1)
        return [bag_qos(i.qos_profile) for i in infos]

    # ------------------------------------------------------------------ writing
    def _write(self, name: str, msg_type: str, data: bytes, info: dict) -> None:
        stamp = int(info.get("received_timestamp") or 0) or time.time_ns()
        with self._lock:
            if self._closed:
                return
            conn = self._connections.get(name)
            if conn is None:
                conn = self._connections[name] = self.writer.add_connection(
                    name,
                    msg_type,
                    typestore=self.typestore,
                    offered_qos_profiles=self.offered_profiles(name),
                )
                self.counts[name] = 0
            self.writer.write(conn, stamp, data)
            self.counts[name] += 1
        self.last_message = time.monotonic()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def finish(
        self, executor: Any = None, quiet_s: float = 0.2, max_s: float = 2.0
    ) -> dict[str, int]:
        """Take what is still queued for the recorder (``executor``: the one spinning
        ``node``, which loses it; only the recorder's node is spun here, until ``quiet_s``
        passes without a message or ``max_s`` in all), then close the bag (MCAP summary and
        ``metadata.yaml``). Returns the message count per topic. Idempotent."""
        if self._closed:
            return dict(self.counts)
        if executor is not None:
            from rclpy.executors import SingleThreadedExecutor

            executor.remove_node(self.node)
            drain = SingleThreadedExecutor(context=self.node.context)
            drain.add_node(self.node)
            try:
                start = time.monotonic()
                while time.monotonic() - start < max_s:
                    drain.spin_once(timeout_sec=0.05)
                    if time.monotonic() - max(self.last_message, start) >= quiet_s:
                        break
            finally:
                drain.remove_node(self.node)
                drain.shutdown()
        self.close()
        return dict(self.counts)

    def close(self) -> None:
        """Close the bag (idempotent); the subscriptions stay until the node is destroyed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.writer.close()
        if self._timer is not None:
            self._timer.cancel()

    def summary(self) -> str:
        """``'recorded 1234 messages on 9 topics to PATH'`` plus one line per topic."""
        width = max((len(n) for n in self.counts), default=0)
        lines = [f"recorded {self.total} messages on {len(self.counts)} topics to {self.path}"]
        lines += [f"  {n:<{width}}  {c}" for n, c in sorted(self.counts.items())]
        return "\n".join(lines)


# ------------------------------------------------------------------ command line
def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog=PROG,
        description=__doc__.split("\n")[0],
        epilog="The graph must share this shell's ROS_DOMAIN_ID.",
    )
    parser.add_argument(
        "-o",
        "--output",
        metavar="PATH",
        help="bag directory to create (default: ./rosbag2_YYYY_MM_DD-HH_MM_SS)",
    )
    parser.add_argument(
        "--namespace",
        type=namespace_argument,
        default=DEFAULT_NAMESPACE,
        help=f"the graph's namespace (default {DEFAULT_NAMESPACE}, as acpo-stack's)",
    )
    parser.add_argument(
        "--duration",
        type=seconds_argument(True),
        default=0.0,
        metavar="S",
        help="stop after S s of recording (default 0: until Ctrl-C)",
    )
    parser.add_argument(
        "--timeout",
        type=seconds_argument(True),
        default=TIMEOUT_S,
        metavar="S",
        help=f"give up after S s without a topic of the namespace (default {TIMEOUT_S:g}; "
        "0: wait forever)",
    )
    parser.add_argument("--compress", action="store_true", help="zstd-compress the MCAP chunks")
    return parser


def _stderr(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


def record(
    output: str | os.PathLike,
    namespace: str = DEFAULT_NAMESPACE,
    duration: float | None = None,
    timeout: float | None = TIMEOUT_S,
    compress: bool = False,
    stop: Any = None,
    note: Callable[[str], None] = _stderr,
    context: Any = None,
) -> Recorder:
    """Wait (up to ``timeout``) for a topic of ``namespace``, record until ``duration``
    passes or ``stop.requested``, finish the bag; return the closed :class:`Recorder`.
    ``context``: an initialised rclpy context (default: one made and shut down here)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    own = context is None
    if own:
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        use_stack_profile()  # acpo_msgs_py/middleware.py
        context = Context()
        # args=None: rclpy reads sys.argv, so `--ros-args ...` after the command is honoured
        rclpy.init(args=None, context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = recorder = None
    try:
        node = rclpy.create_node(
            f"_acpo_record_{os.getpid()}",
            context=context,
            start_parameter_services=False,
            enable_rosout=False,
        )
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        if stop is not None:
            stop.executor = executor

        def stopped() -> bool:
            return stop is not None and stop.requested

        domain = os.environ.get("ROS_DOMAIN_ID", "0")
        what = f"topics in namespace {namespace} (ROS_DOMAIN_ID={domain})"
        start = time.monotonic()
        told = False
        while not any(
            name.startswith(namespace.rstrip("/") + "/")
            for name, _ in node.get_topic_names_and_types()
        ):
            if stopped():
                raise KeyboardInterrupt
            waited = time.monotonic() - start
            if timeout and waited >= timeout:
                raise RecordError(f"timed out after {timeout:g} s waiting for {what}")
            if not told and waited >= QUIET_WAIT_S:
                limit = f"up to {timeout:g} s" if timeout else "no timeout"
                note(f"waiting for {what} ({limit})")
                told = True
            executor.spin_once(timeout_sec=0.1)
        recorder = Recorder(node, output, namespace, compress=compress, note=note)
        note(f"recording {namespace} and /diagnostics to {output} (Ctrl-C stops)")
        end = None if not duration else time.monotonic() + duration
        while not stopped() and (end is None or time.monotonic() < end):
            wait = 0.1 if end is None else min(0.1, end - time.monotonic())
            executor.spin_once(timeout_sec=max(wait, 0.0))
        recorder.finish(executor)
        return recorder
    finally:
        if stop is not None:
            stop.executor = None
        if recorder is not None:
            recorder.close()  # a bag that an error interrupted is still readable
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        if own:
            rclpy.try_shutdown(context=context)


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rosbags.rosbag2 import WriterError

    from acpo_msgs_py.run import StopOnSignal

    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(rclpy.utilities.remove_ros_args(["x", *argv])[1:])
    output = Path(args.output or default_bag_name())
    if output.exists():
        return report(PROG, f"{output} exists already; name another --output", USAGE)
    stop = StopOnSignal()
    try:
        with stop:
            recorder = record(
                output,
                args.namespace,
                duration=args.duration,
                timeout=args.timeout or None,
                compress=args.compress,
                stop=stop,
            )
    except KeyboardInterrupt:
        print(file=sys.stderr)
        return INTERRUPTED
    except RecordError as error:
        return report(PROG, error, FAILURE)
    except WriterError as error:
        return report(PROG, error, USAGE)
    except OSError as error:
        return report(PROG, error, FAILURE)
    _stderr(recorder.summary())
    return INTERRUPTED if stop.requested else 0


if __name__ == "__main__":
    sys.exit(main())
