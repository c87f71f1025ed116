"""Checkpoints: safetensors for every tensor, JSON for everything else, written atomically.

A state is any nesting of dicts/lists with tensors, numpy arrays and JSON scalars at the leaves
(e.g. an algorithm's ``state_dict()``). :func:`save` splits it into ``tensors.safetensors`` and
``state.json`` (tensor leaves replaced by references), written into a temporary directory that
is renamed into place, so a crash leaves either the old checkpoint or the new one, never a
mixture. ``state.json`` records the sha256 and size of ``tensors.safetensors`` and the sha256
of its own content; :func:`load` verifies both and raises :class:`CheckpointError` for a
missing, truncated, unparseable or altered checkpoint (a checkpoint written before checksums
were recorded loads with a warning). No pickle anywhere.

Temporary names are ``.<name>.tmp-XXXXXXXX`` (and ``.<name>.old`` while a checkpoint of the
same name is replaced); :func:`remove_stale_temporaries` clears what a killed writer left.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save_file

TENSORS_FILE = "tensors.safetensors"
STATE_FILE = "state.json"
FORMAT = "acpo-checkpoint/1"
#: Key of ``state.json`` holding the checksums: ``{TENSORS_FILE: {"sha256", "bytes"},
#: STATE_FILE: {"sha256"}}`` (the latter over :func:`_canonical` of the other keys).
CHECKSUMS = "checksums"
TEMP_MARK = ".tmp-"

LOGGER = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, truncated, unparseable or failing its
    checksum."""


def _split(tree: Any, tensors: dict[str, torch.Tensor], path: str) -> Any:
    if isinstance(tree, torch.Tensor):
        tensors[path] = tree.detach().cpu().contiguous().clone()
        return {"__tensor__": path}
    if isinstance(tree, np.ndarray):
        tensors[path] = torch.from_numpy(np.ascontiguousarray(tree)).clone()
        return {"__ndarray__": path}
    if isinstance(tree, dict):
        return {"__dict__": [[k, _split(v, tensors, f"{path}/{k}")] for k, v in tree.items()]}
    if isinstance(tree, list | tuple):
        return [_split(v, tensors, f"{path}/{i}") for i, v in enumerate(tree)]
    if isinstance(tree, np.generic):
        return tree.item()
    if tree is None or isinstance(tree, bool | int | float | str):
        return tree
    raise TypeError(f"cannot checkpoint a {type(tree).__name__} at {path or '/'}")


def _join(tree: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(tree, dict):
        if "__tensor__" in tree:
            return tensors[tree["__tensor__"]]
        if "__ndarray__" in tree:
            return tensors[tree["__ndarray__"]].numpy()
        return {k: _join(v, tensors) for k, v in tree["__dict__"]}
    if isinstance(tree, list):
        return [_join(v, tensors) for v in tree]
    return tree


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _canonical(document: dict[str, Any]) -> bytes:
    """The bytes the ``state.json`` checksum covers: every key but the checksums, compact."""
    body = {k: v for k, v in document.items() if k != CHECKSUMS}
    return json.dumps(body, separators=(",", ":")).encode()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def save(directory: str | os.PathLike, state: dict, metadata: dict | None = None) -> Path:
    """Write ``state`` to ``directory`` atomically (replacing an older checkpoint there)."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    skeleton = _split(state, tensors, "")
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}{TEMP_MARK}", dir=directory.parent))
    try:
        save_file(tensors, str(tmp / TENSORS_FILE), metadata={"format": FORMAT})
        with open(tmp / TENSORS_FILE, "rb+") as f:
            os.fsync(f.fileno())
            data = f.read()
        document: dict[str, Any] = {"format": FORMAT, "metadata": metadata or {}}
        document["state"] = skeleton
        document[CHECKSUMS] = {
            TENSORS_FILE: {"sha256": _sha256(data), "bytes": len(data)},
            STATE_FILE: {"sha256": _sha256(_canonical(document))},
        }
        with open(tmp / STATE_FILE, "w") as f:
            json.dump(document, f)
            f.flush()
            os.fsync(f.fileno())
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(directory, old)
            os.replace(tmp, directory)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, directory)
        _fsync_dir(directory.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def load(directory: str | os.PathLike) -> tuple[dict, dict]:
    """Read a checkpoint written by :func:`save`: ``(state, metadata)``, verified against its
    checksums. Raises :class:`CheckpointError` if it is missing, truncated, unparseable or
    does not match its checksums."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: no such checkpoint directory")
    try:
        document = json.loads((directory / STATE_FILE).read_bytes())
    except FileNotFoundError:
        raise CheckpointError(f"{directory}: {STATE_FILE} is missing") from None
    except (OSError, ValueError) as err:  # unreadable, or not JSON (a truncated file)
        raise CheckpointError(f"{directory}: {STATE_FILE} is unreadable ({err})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise CheckpointError(f"{directory}: not an {FORMAT} checkpoint")
    try:
        data = (directory / TENSORS_FILE).read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{directory}: {TENSORS_FILE} is missing") from None
    except OSError as err:
        raise CheckpointError(f"{directory}: {TENSORS_FILE} is unreadable ({err})") from None
    _verify(directory, document, data)
    try:
        tensors = load_tensors(data)
        state = _join(document["state"], tensors)
        metadata = document.get("metadata", {})
    except SafetensorError as err:
        raise CheckpointError(f"{directory}: {TENSORS_FILE} is unreadable ({err})") from None
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"{directory}: {STATE_FILE} does not match {TENSORS_FILE} ({err!r})"
        ) from None
    return state, metadata


def _verify(directory: Path, document: dict[str, Any], data: bytes) -> None:
    checksums = document.get(CHECKSUMS)
    if checksums is None:
        LOGGER.warning(
            "%s: checkpoint without checksums (written by an older version), loaded unverified",
            directory,
        )
        return
    try:
        want_tensors = checksums[TENSORS_FILE]
        want_state = checksums[STATE_FILE]["sha256"]
        want_sha, want_bytes = want_tensors["sha256"], int(want_tensors["bytes"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{directory}: {STATE_FILE} has malformed checksums") from None
    if len(data) != want_bytes:
        raise CheckpointError(
            f"{directory}: {TENSORS_FILE} has {len(data)} bytes, {want_bytes} were written "
            "(truncated or replaced)"
        )
    if _sha256(data) != want_sha:
        raise CheckpointError(
            f"{directory}: {TENSORS_FILE} does not match its recorded sha256 (corrupted)"
        )
    if _sha256(_canonical(document)) != want_state:
        raise CheckpointError(
            f"{directory}: {STATE_FILE} does not match its recorded sha256 (corrupted)"
        )


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write a small text file atomically (temp file + fsync + rename)."""
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o777
    except FileNotFoundError:
        mode = 0o644  # not mkstemp's 0o600: run files are for everyone who reads the run
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TEMP_MARK}", dir=path.parent)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: str | os.PathLike, document: Any) -> None:
    """Write a small JSON file atomically (temp file + fsync + rename)."""
    write_text_atomic(path, json.dumps(document, indent=2))


#: The random part of ``tempfile``'s names (8 characters of this alphabet).
_RANDOM = "[a-z0-9_]{8}"


def remove_stale_temporaries(directory: str | os.PathLike, targets: str) -> list[Path]:
    """Remove what a killed :func:`save` / :func:`write_text_atomic` left in ``directory``
    for the final names matching the regular expression ``targets``: temporaries
    ``.<name>.tmp-XXXXXXXX`` (and ``.<name>.XXXXXXXX``, the naming of earlier versions), and
    ``.<name>.old``, which is moved back to ``<name>`` when a kill between the two renames of a
    replacement left ``<name>`` missing (it is a complete checkpoint). Nothing else is touched.
    Only safe while no other process writes there (the run directory lock). Returns the
    paths removed or restored."""
    directory = Path(directory)
    temp = re.compile(rf"\.(?P<name>{targets})(?:{re.escape(TEMP_MARK)}|\.){_RANDOM}")
    old = re.compile(rf"\.(?P<name>{targets})\.old")
    if not directory.is_dir():
        return []
    touched = []
    for path in sorted(directory.iterdir()):
        match = old.fullmatch(path.name)
        if match and path.is_dir():
            final = directory / match["name"]
            if final.exists():
                shutil.rmtree(path)
            else:
                os.replace(path, final)
                LOGGER.warning("%s: restored from %s (a replacement was cut short)", final, path)
            touched.append(path)
        elif temp.fullmatch(path.name):
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
            touched.append(path)
    return touched
