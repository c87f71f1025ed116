"""``acpo-eval CHECKPOINT``: the paper-style evaluation protocol (algorithms.md §1.8).

CHECKPOINT is a checkpoint directory or a run directory (its newest intact checkpoint is used:
a corrupted newer one is skipped with a warning), a policy file (``acpo-export``'s), or a
directory that holds one as ``policy.safetensors`` beside ``run.json`` (a record under
``results/``, which keeps no checkpoint). Prints a table per evaluation seed and the
overall mean ± std; ``--stochastic`` samples the actions as in training instead of taking the
mean action; ``--json`` writes the numbers; ``--video out.gif|out.mp4`` records the
episodes (tasks with ``render_mode="rgb_array"``). Bad input ends in one line on stderr, exit
status 2 (usage) or 1 (no intact checkpoint, unreadable files).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from acpo_learner.cli import errors


def main(argv: list[str] | None = None) -> int:
    prog = "acpo-eval"
    errors.show_warnings(prog)
    parser = errors.OneLineParser(prog=prog, description=__doc__.split("\n")[0])
    parser.add_argument(
        "checkpoint", help="checkpoint or run directory, policy file, or results record"
    )
    parser.add_argument("--task", help="task id (default: the one the policy was trained on)")
    parser.add_argument("--seeds", type=int, default=10, help="evaluation seeds")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per seed")
    parser.add_argument(
        "--stochastic",
        action="store_true",
        help="sample the actions, as in training (default: the deterministic mean action)",
    )
    parser.add_argument("--json", help="also write the summary to this JSON file")
    parser.add_argument("--video", help="record the episodes to this .gif or .mp4 file")
    parser.add_argument("--fps", type=int, default=30, help="video frame rate")
    parser.add_argument(
        "--max-episode-steps",
        type=int,
        default=0,
        help="cut episodes at this many steps (0: the task's own limit); handy for videos",
    )
    args = parser.parse_args(argv)
    for flag, value, least in (
        ("--seeds", args.seeds, 1),
        ("--episodes", args.episodes, 1),
        ("--fps", args.fps, 1),
        ("--max-episode-steps", args.max_episode_steps, 0),
    ):
        if value < least:
            parser.error(f"{flag} must be at least {least}, got {value}")
    if not Path(args.checkpoint).exists():
        parser.error(f"{args.checkpoint}: no such checkpoint or run directory")
    try:
        return _evaluate(args, prog)
    except Exception as error:
        status = errors.exit_status(error)
        if status is None:
            raise
        return errors.report(prog, error, status)


#: The policy file of a ``bench/learning.py --results`` record.
RECORD_POLICY = "policy.safetensors"


def _load(source: Path, task: str | None):
    """``(policy, task, clip_actions, algorithm, epoch)`` of a checkpoint or run directory, a
    policy file or a results record."""
    from acpo_learner.runner import load_algorithm

    if source.is_dir() and not (source / "checkpoints").is_dir():
        if (source / RECORD_POLICY).is_file():
            source = source / RECORD_POLICY
    if source.is_dir():
        algo, meta = load_algorithm(source)
        run = meta["run"]
        return (
            algo.policy,
            task or run["task"],
            bool(run.get("clip_actions", True)),
            meta["algorithm"],
            meta["epoch"],
        )
    from acpo_learner.cli.export import PolicyFileInvalid, read_policy_file
    from acpo_learner.core.policy import Policy

    tensors, metadata = read_policy_file(source)
    try:
        policy, _ = Policy.from_message_parts(tensors, metadata)
    except ValueError as err:
        raise PolicyFileInvalid(f"{source}: not a policy file ({err})") from None
    task = task or metadata.get("task")
    if not task:
        from acpo_learner.config import ConfigError

        raise ConfigError(f"{source} names no task: give --task")
    run_json = source.parent / "run.json"  # a record's, for the run's action clipping
    clip = True
    if run_json.is_file():
        try:
            clip = bool(json.loads(run_json.read_text())["run"].get("clip_actions", True))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise PolicyFileInvalid(f"{run_json}: not a run's run.json ({err!r})") from None
    return policy, task, clip, metadata.get("algorithm", "policy"), metadata.get("epoch", "?")


def _evaluate(args: argparse.Namespace, prog: str) -> int:
    from acpo_learner.cli.export import PolicyFileInvalid
    from acpo_learner.evaluation import evaluate

    try:
        policy, task, clip, algorithm, epoch = _load(Path(args.checkpoint), args.task)
    except PolicyFileInvalid as error:
        return errors.report(prog, error, errors.FAILURE)
    writer = None
    if args.video:
        import imageio.v2 as imageio

        try:
            if args.video.endswith(".gif"):
                writer = imageio.get_writer(args.video, duration=1000.0 / args.fps, loop=0)
            else:  # mp4 and friends go through ffmpeg (pip install imageio-ffmpeg)
                writer = imageio.get_writer(args.video, fps=args.fps)
        except (ImportError, ValueError, RuntimeError) as error:
            return errors.report(prog, f"--video {args.video}: {error}", errors.USAGE)
    try:
        result = evaluate(
            policy,
            task,
            seeds=args.seeds,
            episodes=args.episodes,
            clip_actions=clip,
            frame_callback=writer.append_data if writer else None,
            render_mode="rgb_array" if writer else None,
            max_episode_steps=args.max_episode_steps or None,
            deterministic=not args.stochastic,
        )
    finally:
        if writer is not None:
            writer.close()
    costs = result.costs.sum(-1)
    mode = "stochastic" if args.stochastic else "deterministic"
    print(f"{algorithm} on {task}, epoch {epoch}, {mode} policy")
    print(f"{'seed':>6} {'EpRet mean':>12} {'EpRet std':>10} {'EpCost mean':>12} {'EpLen':>7}")
    for s in range(args.seeds):
        print(
            f"{s:>6} {result.returns[s].mean():>12.2f} {result.returns[s].std():>10.2f} "
            f"{costs[s].mean():>12.2f} {result.lengths[s].mean():>7.0f}"
        )
    summary = result.summary()
    print(
        f"{'all':>6} {summary['eval/return_mean']:>12.2f} {summary['eval/return_std']:>10.2f} "
        f"{costs.mean():>12.2f} {result.lengths.mean():>7.0f}   "
        f"({result.returns.size} episodes; EpCost std {costs.std():.2f})"
    )
    if args.json:
        with open(args.json, "w") as f:
            record = {"task": task, "algorithm": algorithm, **summary}
            if args.stochastic:  # (a record without the key is the deterministic protocol)
                record["policy"] = "stochastic"
            json.dump(record, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
