"""How the console scripts fail: one line on stderr for bad input, never a traceback.

Exit status :data:`USAGE` (2): a usage or configuration error, the command as given cannot
work (a bad flag value, an unknown task, a fresh run in a directory that holds one, a resume
with other settings than the run's). :data:`FAILURE` (1): the files let it down (a corrupted
run directory or checkpoint, a run directory in use by another trainer, an OS error such as a
full disk). 130: interrupted (Ctrl-C or SIGTERM). Any other exception is a bug and keeps its
traceback.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Callable
from typing import NoReturn

USAGE = 2
FAILURE = 1
INTERRUPTED = 130


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (no usage block) and exit with
    :data:`USAGE`."""

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE, f"{self.prog}: error: {message} (see --help)\n")


# ------------------------------------------------------------------ argument types
def namespace_argument(text: str) -> str:
    """An absolute, valid ROS namespace (``--namespace`` of the graph clients)."""
    from rclpy.validate_namespace import validate_namespace

    if not text.startswith("/"):
        raise argparse.ArgumentTypeError(f"must be absolute (start with '/'), got {text!r}")
    try:
        validate_namespace(text)
    except Exception as err:  # rclpy's InvalidNamespaceException
        raise argparse.ArgumentTypeError(str(err).splitlines()[0]) from None
    return text


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def seconds_argument(allow_zero: bool = True) -> Callable[[str], float]:
    """A finite number of seconds, non-negative (or positive with ``allow_zero=False``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
        if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
            kind = "non-negative" if allow_zero else "positive"
            raise argparse.ArgumentTypeError(f"must be a {kind} number of seconds, got {text!r}")
        return value

    return parse


def exit_status(error: BaseException) -> int | None:
    """:data:`USAGE` or :data:`FAILURE` for an error of bad input, None for anything else."""
    # Imported here: they pull in torch, which a light client of this module (acpo-inspect)
    # does not need.
    import gymnasium

    from acpo_learner.config import ConfigError
    from acpo_learner.core.checkpoint import CheckpointError
    from acpo_learner.runner import ResumeMismatch, RunDirError, RunDirNotEmpty

    if isinstance(error, ConfigError | RunDirNotEmpty | ResumeMismatch | gymnasium.error.Error):
        return USAGE
    if isinstance(error, RunDirError | CheckpointError | OSError):
        return FAILURE
    return None


def report(prog: str, error: BaseException | str, status: int) -> int:
    """Print ``prog: error: <message>`` as one line on stderr; return ``status``."""
    message = " ".join(str(error).split()) or type(error).__name__
    print(f"{prog}: error: {message}", file=sys.stderr)
    return status


def interrupted(prog: str, run_dir: str) -> int:
    """Say on stderr what an interrupted run left to continue from (its newest checkpoint,
    which is its last completed epoch, or nothing); return :data:`INTERRUPTED`."""
    from acpo_learner.runner import checkpoint_epoch, latest_checkpoint

    newest = latest_checkpoint(run_dir)
    if newest is None:
        text = f"no epoch completed, so {run_dir} holds nothing to resume (start it again)"
    else:
        text = (
            f"the last completed epoch, {checkpoint_epoch(newest)}, is checkpointed in "
            f"{run_dir}/checkpoints (continue with --resume true)"
        )
    print(f"\n{prog}: interrupted; {text}", file=sys.stderr)
    return INTERRUPTED


class _Formatter(logging.Formatter):
    def __init__(self, prog: str) -> None:
        super().__init__()
        self.prog = prog

    def format(self, record: logging.LogRecord) -> str:
        return f"{self.prog}: {record.levelname.lower()}: {record.getMessage()}"


def show_warnings(prog: str) -> None:
    """Library warnings (a checkpoint skipped as corrupted, a changed budget, ...) on stderr as
    ``prog: warning: ...``, unless logging is configured already."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(_Formatter(prog))
        root.addHandler(handler)
        root.setLevel(logging.WARNING)
