"""Watching the robot: the sim node's ``sim/image`` (``sensor_msgs/Image`` of env 0).

A small composed stack trains with images on and the recorder on its executor; the frames are
read back from the bag with the independent ``mcap`` reader, and the run still equals the
offline runner's: rendering only reads the simulator. A task that cannot render is refused at
configure with its name. Nothing is asserted about how long anything takes.
"""

from __future__ import annotations

import itertools
import os
import time

import numpy as np
import pytest
import rclpy
import rclpy.executors
from test_graph import assert_same_run, run_config, small_config
from test_record import recorded_run

from acpo_learner.nodes.stack import ConfigureError, run_stack
from acpo_learner.runner import train
from acpo_msgs_py import TOPICS, codec, resolve
from acpo_msgs_py.run import bring_up
from safe_sim_bridge.sim_node import SimNode

NAMESPACE = f"/image_{os.getpid()}"
WIDTH, HEIGHT = 64, 48
# A frame costs ~30 ms to render on a CPU (OSMesa), the 2-epoch rollout ~0.1-0.3 s: at this
# period several frames fall within each rollout, at different steps.
IMAGES = {"image_period": 0.05, "image_width": WIDTH, "image_height": HEIGHT}


def sim_node(context, namespace: str, **values) -> SimNode:
    """A sim node of 2 envs and 200-step epochs, with ``values`` as its other parameters."""
    values = {"num_envs": 2, "steps_per_epoch": 200, **values}
    params = [rclpy.parameter.Parameter(k, value=v) for k, v in values.items()]
    return SimNode(parameter_overrides=params, namespace=namespace, context=context)


@pytest.fixture(scope="module")
def watched(tmp_path_factory):
    """One small run with images and recording on: (records, run dir, bag)."""
    base = tmp_path_factory.mktemp("image")
    return recorded_run(base, NAMESPACE, sim_options=IMAGES)[:3]


def test_images_do_not_change_the_run(watched, tmp_path):
    records, run_dir, _ = watched
    offline = train(run_config(tmp_path / "offline"), small_config())
    assert_same_run(offline, records, tmp_path / "offline", run_dir)


def test_frames_are_rgb8_images_of_env_0_that_ros_tools_read(watched):
    _, _, bag = watched
    topic = resolve("image", NAMESPACE)
    messages = bag.decoded(topic, TOPICS["image"].msg_type)
    assert len(messages) >= 2, f"{len(messages)} frames recorded on {topic}"
    frames = [codec.decode_image(m) for m in messages]
    assert all(f.shape == (HEIGHT, WIDTH, 3) for f in frames)
    assert all(m.header.frame_id == "sim0/env0" and m.encoding == "rgb8" for m in messages)
    assert max(float(f.std()) for f in frames) > 0  # a drawn scene, not a blank buffer
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in messages]
    assert stamps == sorted(stamps)
    # The cheetah moves between frames (and the camera tracks it over a textured floor).
    assert any(not np.array_equal(a, b) for a, b in itertools.pairwise(frames))
    topics = bag.metadata["rosbag2_bagfile_information"]["topics_with_message_count"]
    listed = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in topics}
    assert listed[topic] == "sensor_msgs/msg/Image"


def test_images_wait_for_the_first_epoch_instead_of_turning_off(context):
    """Brought up with no learner, the sim has no policy and so no scene yet: its image timer
    fires and publishes nothing, and images stay on for the first epoch (once, a render
    before the first reset failed and turned them off for the whole run)."""
    node = sim_node(
        context,
        NAMESPACE + "_early",
        task="SafetyHalfCheetahVelocity-v1",
        image_period=0.02,
        image_width=WIDTH,
        image_height=HEIGHT,
    )
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    try:
        assert bring_up(node)
        topic = resolve("image", NAMESPACE + "_early")
        assert node.count_publishers(topic) == 1
        executor.add_node(node)
        deadline = time.monotonic() + 1.0  # 50 image periods
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        assert not node.sim.env.ready
        assert node.count_publishers(topic) == 1  # still on: nothing was rendered, nothing failed
    finally:
        executor.shutdown()
        node.destroy_node()


def test_a_slow_renderer_leaves_the_sim_a_period_between_frames(context):
    """A draw that takes longer than ``image_period`` (software GL on a loaded CPU) must not
    take the sim's whole time: the next frame is due a period after the last one ended. (It
    was due a period after the last one started, so an overdue tick drew again at once and
    the lock-step only moved between frames.)"""
    period, draw = 0.05, 0.12
    node = sim_node(context, NAMESPACE + "_slow", image_period=period)
    draws: list[tuple[float, float]] = []

    def slow_draw() -> None:
        start = time.monotonic()
        time.sleep(draw)
        draws.append((start, time.monotonic()))

    node._publish_image = slow_draw
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    try:
        assert bring_up(node)
        executor.add_node(node)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
        assert len(draws) >= 2
        gaps = [b[0] - a[1] for a, b in itertools.pairwise(draws)]
        assert min(gaps) >= period, gaps
    finally:
        executor.shutdown()
        node.destroy_node()


def test_a_task_that_cannot_render_is_refused_at_configure(context):
    node = sim_node(context, NAMESPACE, task="SafetyToyBudget-v0", image_period=0.5)
    try:
        bring_up(node)
        assert node.sim is None  # configure failed, with the reason in the log
    finally:
        node.destroy_node()


def test_the_stack_says_which_node_failed(tmp_path, context):
    with pytest.raises(ConfigureError, match="failed to configure"):
        run_stack(
            run_config(tmp_path / "run", task="SafetyToyBudget-v0"),
            small_config(),
            NAMESPACE + "_toy",
            context,
            timeout_sec=60,
            sim_options={"image_period": 0.5},
        )
