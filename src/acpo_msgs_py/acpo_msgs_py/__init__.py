"""The topic contract of the ACPO stack (``docs/architecture.md`` §3).

This package is the one place that gives stock ROS message types our meaning:

* :mod:`acpo_msgs_py.topics`: topic names, types, QoS names and layouts (imports no ROS);
* :mod:`acpo_msgs_py.qos`: the QoS profiles;
* :mod:`acpo_msgs_py.codec`: one encode/decode pair per message kind, numpy in and out;
* :mod:`acpo_msgs_py.params`: config dataclasses declared as ROS parameters and read back;
* :mod:`acpo_msgs_py.run`: the ``main()`` every node shares (init, spin, shutdown).

Only the topic table is imported here, so ``import acpo_msgs_py`` needs no ROS install.
"""

from acpo_msgs_py.topics import DEFAULT_NAMESPACE, TOPICS, Topic, resolve

__all__ = ["DEFAULT_NAMESPACE", "TOPICS", "Topic", "resolve"]
