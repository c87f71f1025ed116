"""Checkpoints: safetensors for every tensor, JSON for everything else, written atomically.

A state is any nesting of dicts/lists with tensors, numpy arrays and JSON scalars at the leaves
(e.g. an algorithm's ``state_dict()``). :func:`save` splits it into ``tensors.safetensors`` and
``state.json`` (tensor leaves replaced by references), written into a temporary directory that
is renamed into place, so a crash leaves either the old checkpoint or the new one, never a
mixture. :func:`load` reverses it, with no pickle anywhere.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

TENSORS_FILE = "tensors.safetensors"
STATE_FILE = "state.json"
FORMAT = "acpo-checkpoint/1"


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


def save(directory: str | os.PathLike, state: dict, metadata: dict | None = None) -> Path:
    """Write ``state`` to ``directory`` atomically (replacing an older checkpoint there)."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, torch.Tensor] = {}
    skeleton = _split(state, tensors, "")
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        save_file(tensors, str(tmp / TENSORS_FILE), metadata={"format": FORMAT})
        with open(tmp / STATE_FILE, "w") as f:
            json.dump({"format": FORMAT, "metadata": metadata or {}, "state": skeleton}, f)
            f.flush()
            os.fsync(f.fileno())
        with open(tmp / TENSORS_FILE, "rb+") as f:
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
    """Read a checkpoint written by :func:`save`: ``(state, metadata)``."""
    directory = Path(directory)
    with open(directory / STATE_FILE) as f:
        document = json.load(f)
    if document.get("format") != FORMAT:
        raise ValueError(f"{directory}: not an {FORMAT} checkpoint")
    tensors = load_file(str(directory / TENSORS_FILE))
    return _join(document["state"], tensors), document["metadata"]


def write_json_atomic(path: str | os.PathLike, document: Any) -> None:
    """Write a small JSON file atomically (temp file + fsync + rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(document, f, indent=2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
