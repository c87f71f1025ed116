"""``acpo-train``: train an algorithm on a task with the offline runner (no ROS).

Every field of the run configuration and of the chosen algorithm's configuration is a flag
(``acpo-train --algo acpo --help`` lists them with their defaults); ``--steps`` is short for
``--total-steps`` and ``--algo`` for ``--algorithm``.

Bad input ends in one line on stderr and exit status 2 (usage, configuration) or 1 (a run
directory in use or corrupted), see :mod:`acpo_learner.cli.errors`. SIGINT and SIGTERM end the
run after its current epoch's checkpoint is safe, with exit status 130, even when the process
was started with SIGINT ignored (a background job of a non-interactive shell).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import warnings
from collections.abc import Iterator
from typing import Any

from acpo_learner import config as config_lib
from acpo_learner.algos import ALGORITHMS, get_algorithm
from acpo_learner.algos.acpo import PRESETS
from acpo_learner.cli import errors
from acpo_learner.runner import RunConfig, interrupt, train


def build_parser(algo: str, prog: str = "acpo-train") -> argparse.ArgumentParser:
    parser = errors.OneLineParser(
        prog=prog,
        description="Train a constrained RL algorithm on a safety task (offline runner).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    config_lib.add_arguments(parser, RunConfig)
    parser.add_argument(
        "--algo",
        dest="algorithm",
        choices=sorted(ALGORITHMS),
        default=argparse.SUPPRESS,
        help="alias of --algorithm",
    )
    parser.add_argument(
        "--steps",
        dest="total_steps",
        type=int,
        default=argparse.SUPPRESS,
        help="total env steps (alias of --total-steps)",
    )
    if algo == "acpo":
        parser.add_argument(
            "--preset",
            choices=("default", *PRESETS),
            default="default",
            help="named ACPO settings, explicit flags override them: acpo-code (the ACPO code) "
            "or paper (the paper's Algorithm 3); see docs/algorithms.md §2.5",
        )
    config_lib.add_arguments(parser, get_algorithm(algo).config_class)
    return parser


def parse(argv: list[str] | None = None, prog: str = "acpo-train"):
    pre = errors.OneLineParser(prog=prog, add_help=False)
    pre.add_argument(
        "--algorithm", "--algo", dest="algorithm", default="acpo", choices=sorted(ALGORITHMS)
    )
    known, _ = pre.parse_known_args(argv)
    args = build_parser(known.algorithm, prog).parse_args(argv)
    run = config_lib.from_arguments(RunConfig, args)
    preset = PRESETS.get(getattr(args, "preset", "default"), {})
    algo_config = config_lib.from_arguments(
        get_algorithm(run.algorithm).config_class, args, **preset
    )
    return run, algo_config


def stop_on_signals() -> dict[int, Any]:
    """SIGINT and SIGTERM stop training (:func:`acpo_learner.runner.interrupt`: they raise
    ``KeyboardInterrupt``; explicitly, since a background job of a non-interactive shell
    starts with SIGINT ignored). Returns the previous handlers."""
    return {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}


@contextlib.contextmanager
def quiet_traced_backward() -> Iterator[None]:
    """Without torch's "Error detected in ...Backward" warning. torch.compile traces the
    backward pass under anomaly mode (to keep forward stack traces), so a Ctrl-C or SIGTERM
    that lands there printed a 30-line forward traceback before the one-line interrupt
    message. The error itself still propagates, with its own message."""
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=r"Error detected in \w+Backward", category=UserWarning
        )
        yield


def main(argv: list[str] | None = None) -> int:
    prog = "acpo-train"
    errors.show_warnings(prog)
    previous = stop_on_signals()
    try:
        try:
            run, algo_config = parse(argv)
        except ValueError as error:  # invalid config values: say which, no traceback
            return errors.report(prog, error, errors.USAGE)
        try:
            with quiet_traced_backward():
                records = train(run, algo_config)
        except KeyboardInterrupt:
            return errors.interrupted(prog, run.run_dir)
        except Exception as error:
            status = errors.exit_status(error)
            if status is None:
                raise
            return errors.report(prog, error, status)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if records:
        print_summary(records[-1], run.run_dir)
    return 0


def print_summary(last: dict, run_dir: str) -> None:
    print(
        f"done: epoch {last['epoch']}  EpRet {last['episode/return']:.1f}  "
        f"EpCost {last.get('episode/cost', float('nan')):.2f}  run dir {run_dir}"
    )


if __name__ == "__main__":
    sys.exit(main())
