"""``acpo-export SOURCE --out policy.safetensors``: the deployable policy file of a run.

SOURCE is a run directory (its newest intact checkpoint: a corrupted newer one is skipped
with a warning), a checkpoint directory, or a policy file written before policy files carried
the action bounds (e.g. an older ``bench/learning.py --results`` record): it is written again
with its task's bounds (``--task`` names the task if the file does not).

The file holds the actor's weights, the observation normalizer's statistics and the metadata
of ``Policy.to_message_parts`` (``format`` ``acpo-policy/1``, sizes, ``obs_clip``, the task's
``action_low``/``action_high``, ``task``, ``algorithm``, ``seed``) plus ``epoch``; the robot
side reads it with ``acpo_runtime`` (numpy only). The same policy gives the same bytes (the
metadata is written in sorted order). Bad input ends in one line on stderr, exit status 2
(usage) or 1 (no intact checkpoint, unreadable files).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from acpo_learner.cli import errors


def policy_parts(algo: Any, meta: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Tensors and metadata of the policy file of ``load_algorithm``'s ``(algo, meta)``: the
    action bounds come from the task's action space (:func:`acpo_learner.runner.task_spec`)."""
    from acpo_learner.runner import task_spec

    run = meta["run"]
    spec = task_spec(run["task"])
    tensors, metadata = algo.policy.to_message_parts(
        int(run["seed"]),
        task=run["task"],
        algorithm=meta.get("algorithm", algo.name),
        action_low=spec.action_low,
        action_high=spec.action_high,
    )
    metadata["epoch"] = str(int(meta.get("epoch", algo.epoch)))
    return tensors, metadata


class PolicyFileInvalid(ValueError):
    """A SOURCE file that is no policy file (exit status 1, as for a broken checkpoint)."""


def with_bounds(
    tensors: dict[str, np.ndarray], metadata: dict[str, str], task: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """A policy file's parts, with the format and the action bounds of its task added if it
    lacks them (``task``: for a file that names none); its other metadata (``epoch``) kept."""
    from acpo_learner.core.policy import Policy
    from acpo_learner.runner import task_spec

    try:
        policy, seed = Policy.from_message_parts(tensors, metadata)
    except ValueError as err:
        raise PolicyFileInvalid(f"not a policy file: {err}") from None
    named = metadata.get("task")
    if task and named and task != named:
        raise ValueError(f"--task {task}: the policy file was trained on {named}")
    task = task or named
    if not task:
        raise ValueError("the policy file names no task: give --task")
    if "action_low" in metadata:  # (from_message_parts checked them)
        low = [float(v) for v in metadata["action_low"].split(",")]
        high = [float(v) for v in metadata["action_high"].split(",")]
    else:
        spec = task_spec(task)
        if spec.act_dim != policy.act_dim:
            raise ValueError(
                f"{task} acts in {spec.act_dim} dimensions, the policy in {policy.act_dim}"
            )
        low, high = spec.action_low, spec.action_high
    algorithm = metadata.get("algorithm", "")
    new_tensors, new_metadata = policy.to_message_parts(
        seed, task=task, algorithm=algorithm, action_low=low, action_high=high
    )
    return new_tensors, {**metadata, **new_metadata}


def canonical_payload(tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> bytes:
    """The safetensors bytes of a policy file, metadata in sorted order (safetensors writes
    it in hash-map order, which differs between processes: the same policy, other bytes)."""
    from safetensors.numpy import save

    payload = save({k: np.ascontiguousarray(v) for k, v in tensors.items()}, metadata=metadata)
    size = int.from_bytes(payload[:8], "little")
    header = json.loads(payload[8 : 8 + size])
    header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    if len(text) > size:  # not the compact JSON safetensors writes: keep its own bytes
        return payload
    text += b" " * (size - len(text))  # safetensors pads its header with spaces
    return payload[:8] + text + payload[8 + size :]


def write_policy_file(
    path: str | os.PathLike, tensors: dict[str, np.ndarray], metadata: dict[str, str]
) -> Path:
    """Write a policy file atomically (a temporary file renamed into place)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(canonical_payload(tensors, metadata))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_policy_file(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The tensors and metadata of a safetensors file (no code is loaded from it); raises
    :class:`PolicyFileInvalid` for a file that is not one."""
    from safetensors import SafetensorError, safe_open
    from safetensors.numpy import load_file

    try:
        with safe_open(str(path), "np") as f:
            metadata = dict(f.metadata() or {})
        return load_file(str(path)), metadata
    except (SafetensorError, ValueError, OSError) as err:
        raise PolicyFileInvalid(f"{path}: not a safetensors file ({err})") from None


def export(source: str | os.PathLike, out: str | os.PathLike, task: str | None = None) -> dict:
    """Write the policy file of ``source`` (see the module doc) to ``out``; its metadata."""
    from acpo_learner.runner import load_algorithm

    source = Path(source)
    if source.is_dir():
        algo, meta = load_algorithm(source)
        if task and task != meta["run"]["task"]:
            raise ValueError(f"--task {task}: {source} was trained on {meta['run']['task']}")
        tensors, metadata = policy_parts(algo, meta)
    else:
        tensors, old = read_policy_file(source)
        try:
            tensors, metadata = with_bounds(tensors, old, task)
        except PolicyFileInvalid as err:
            raise PolicyFileInvalid(f"{source}: {err}") from None
    write_policy_file(out, tensors, metadata)
    return metadata


def main(argv: list[str] | None = None) -> int:
    prog = "acpo-export"
    errors.show_warnings(prog)
    parser = errors.OneLineParser(prog=prog, description=__doc__.split("\n")[0])
    parser.add_argument("source", help="run directory, checkpoint directory or policy file")
    parser.add_argument("--out", required=True, help="the policy file to write")
    parser.add_argument("--task", help="task of a policy file that names none (for its bounds)")
    args = parser.parse_args(argv)
    if not Path(args.source).exists():
        parser.error(f"{args.source}: no such run directory, checkpoint or policy file")
    if Path(args.out).is_dir():
        parser.error(f"--out {args.out} is a directory: name the file to write")
    try:
        metadata = export(args.source, args.out, args.task)
    except PolicyFileInvalid as error:
        return errors.report(prog, error, errors.FAILURE)
    except ValueError as error:  # a --task that contradicts SOURCE, and the errors.* kinds
        status = errors.exit_status(error)
        return errors.report(prog, error, errors.USAGE if status is None else status)
    except Exception as error:
        status = errors.exit_status(error)
        if status is None:
            raise
        return errors.report(prog, error, status)
    keys = ("task", "algorithm", "epoch", "obs_dim", "act_dim")
    summary = ", ".join(f"{k} {metadata[k]}" for k in keys if k in metadata)
    print(f"{prog}: wrote {args.out} ({summary}, hidden {metadata['hidden']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
