<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the ACPO stack's processes (acpo_msgs_py/middleware.py says when it is
  used and how to turn it off). It changes two timings of reliable writers and nothing else:
  no QoS policy (reliability, durability, history and depth stay what the topic contract and
  each endpoint's ROS QoS say), no transport.

  nackSupressionDuration, the time after sending a sample during which the writer ignores
  NACKs for it. At Fast DDS's default of 0, the participant's event thread (dds.ev) wakes about
  3 times per lock-step round trip. Each wake takes the core from a node, and each switch costs
  the nodes' Python code its caches (bench/RESULTS.md, "the three-process graph"). At 50 ms,
  one wake serves every sample sent in that time. Measured with two processes on one core,
  over 20 000 reliable round trips: ~59 000 context switches of dds.ev at 0, ~1 500 here. A
  shorter time does not do it: at 1 ms, each sample of the three-process graph (~1 ms per
  round trip) still gets its own wake, later and at a worse moment.

  heartbeatPeriod (default 3 s), how often a writer with unacknowledged samples asks its
  readers what they lack. A reader NACKs only in answer to a heartbeat, and a NACK that comes
  within 50 ms of the send is ignored. So the repair of a lost sample waits for the next
  periodic heartbeat: about 100 ms with this file. With Fast DDS's defaults, the repair of
  a lost last sample (the lock-step has one in flight) waits up to the default 3 s.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="acpo_stack_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
        <nackSupressionDuration>
          <sec>0</sec>
          <nanosec>50000000</nanosec>
        </nackSupressionDuration>
      </times>
    </data_writer>
  </profiles>
</dds>
