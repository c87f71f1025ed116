"""ROS 2 nodes of the learner package: the learner, the policy executor and the composed
stack (all three nodes in one process)."""
