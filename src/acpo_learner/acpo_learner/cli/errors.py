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
import sys
from typing import NoReturn

USAGE = 2
FAILURE = 1
INTERRUPTED = 130


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (no usage block) and exit with
    :data:`USAGE`."""

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE, f"{self.prog}: error: {message} (see --help)\n")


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
