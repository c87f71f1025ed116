"""Shared learner machinery (no ROS): networks, rollout buffer and GAE, normalizer, episode
statistics, checkpoints. The algorithms in :mod:`acpo_learner.algos` are built from these."""
