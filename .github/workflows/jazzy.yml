# Users' CI on a real ROS 2 Jazzy install (docs/architecture.md §5): colcon build + test with
# ros-tooling/action-ros-ci, the workspace test suite against the installed overlay, and a
# `ros2 launch` smoke test of the three-process graph inspected with the ros2 CLI.
name: jazzy

on:
  push:
    branches: [main]
  pull_request:
  workflow_dispatch:

env:
  # DDS stays on this runner (docs/ros2.md §3.6); a fixed domain of our own.
  ROS_AUTOMATIC_DISCOVERY_RANGE: LOCALHOST
  ROS_DOMAIN_ID: "42"
  # Noble's Python is externally managed (PEP 668); our pins go to the user site.
  PIP_BREAK_SYSTEM_PACKAGES: "1"
  # Flush the ros2 CLI's output even when `timeout` stops it.
  PYTHONUNBUFFERED: "1"

jobs:
  jazzy:
    runs-on: ubuntu-24.04
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4

      - uses: ros-tooling/setup-ros@v0.7
        with:
          required-ros-distributions: jazzy

      - name: Python dependencies (pinned; torch from the CPU index)
        # Jazzy's rclpy and messages come from apt, so requirements-ros.txt is not installed.
        # numpy is pinned to 2.x in requirements.txt while Noble's apt packages were built
        # against numpy 1.26: if a message extension refuses numpy 2, this is where it shows.
        run: |
          python3 -m pip install --user \
            --extra-index-url https://download.pytorch.org/whl/cpu \
            -r requirements.txt -r requirements-test.txt

      - name: colcon build and test
        id: action_ros_ci_step
        uses: ros-tooling/action-ros-ci@v0.4
        with:
          target-ros2-distro: jazzy
          package-name: acpo_msgs_py safe_sim_bridge acpo_learner
          vcs-repo-file-url: ""
          # colcon test runs pytest in each package (they hold no test/ folder of their own, so
          # pytest collects nothing there; exit code 5 counts as a pass for colcon). The
          # workspace suite in tests/ runs in the next step.
          colcon-defaults: |
            {
              "test": {
                "pytest-args": ["-p", "no:cacheprovider", "-m", "not slow"],
                "event-handlers": ["console_direct+"]
              }
            }

      - name: Workspace test suite (tests/, against the installed overlay)
        run: |
          source /opt/ros/jazzy/setup.bash
          source "${{ steps.action_ros_ci_step.outputs.ros-workspace-directory-name }}/install/setup.bash"
          export ROS_LOG_DIR="$RUNNER_TEMP/roslog-tests"
          python3 -m pytest tests -m "not slow"

      - name: ros2 launch smoke test
        shell: bash
        run: |
          set -euo pipefail
          source /opt/ros/jazzy/setup.bash
          source "${{ steps.action_ros_ci_step.outputs.ros-workspace-directory-name }}/install/setup.bash"
          export ROS_LOG_DIR="$RUNNER_TEMP/roslog-launch"
          RUN_DIR="$RUNNER_TEMP/acpo-smoke"
          LOG="$RUNNER_TEMP/launch.log"
          # Job control: the launch runs as its own process group with default signal
          # handling, so SIGINT below reaches it as Ctrl-C does.
          set -m
          # Small epochs so that metrics and a checkpoint appear within seconds; total_steps is
          # large so the graph is still training while the CLI inspects it.
          # record:= also checks that `ros2 bag info` reads what acpo-record writes.
          ros2 launch acpo_learner train.launch.py num_envs:=2 steps_per_epoch:=200 \
            total_steps:=1000000 run_dir:="$RUN_DIR" record:="$RUN_DIR/bag" > "$LOG" 2>&1 &
          LAUNCH_PID=$!
          trap 'kill -INT "$LAUNCH_PID" 2>/dev/null || true; echo "--- launch log"; cat "$LOG"' EXIT

          for _ in $(seq 90); do
            ros2 topic list > topics.txt || true
            grep -qx /acpo/sim/observation topics.txt && break
            sleep 2
          done
          cat topics.txt
          for topic in sim/observation executor/action sim/transitions sim/episodes \
                       learner/policy learner/metrics; do
            grep -qx "/acpo/$topic" topics.txt || { echo "missing /acpo/$topic"; exit 1; }
          done

          timeout -s INT 20 ros2 topic hz /acpo/sim/observation --window 50 | tee hz.txt || true
          awk '/average rate:/ { if ($3 + 0 > 0) ok = 1 } END { exit !ok }' hz.txt

          timeout 300 ros2 topic echo --once /acpo/learner/metrics | tee metrics.txt
          grep -q "acpo_learner/epoch" metrics.txt

          ros2 lifecycle get /acpo/acpo_learner | tee state.txt
          grep -q "^active" state.txt

          kill -INT "$LAUNCH_PID"  # Ctrl-C: every node stops, the learner checkpoints
          for _ in $(seq 60); do
            kill -0 "$LAUNCH_PID" 2>/dev/null || break
            sleep 1
          done
          wait "$LAUNCH_PID" || true
          ls -R "$RUN_DIR/checkpoints"
          test -f "$RUN_DIR/checkpoints/latest.json"
          test -f "$RUN_DIR/metrics.jsonl"
          ros2 bag info "$RUN_DIR/bag" | tee baginfo.txt
          grep -q "/acpo/learner/policy" baginfo.txt

      - name: Logs
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: jazzy-logs
          path: |
            ros_ws/log
            ${{ runner.temp }}/launch.log
            ${{ runner.temp }}/roslog-*
          if-no-files-found: ignore
