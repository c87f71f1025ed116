"""The topic contract of the ACPO stack (``docs/architecture.md`` §3).

This package is the one place that gives stock ROS message types our meaning. For now it holds
the topic names and their message types; the QoS profiles and the array codecs arrive with the
ROS node graph. It imports no ROS itself, so the names can be used anywhere.
"""

from acpo_msgs_py.topics import DEFAULT_NAMESPACE, TOPICS, Topic, resolve

__all__ = ["DEFAULT_NAMESPACE", "TOPICS", "Topic", "resolve"]
