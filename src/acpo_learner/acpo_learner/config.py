"""Configuration dataclasses and their 1:1 mirrors as CLI flags (and, later, ROS parameters).

Every field is declared with :func:`option`, which stores its help text and optional
choices/range in the field metadata; :func:`add_arguments` turns a dataclass into argparse flags
and :func:`from_arguments` builds the frozen config back, so every field is reachable from the
command line with its documentation. Values are restricted to types a ROS parameter can hold
(bool, int, float, str, lists of them); no ``None``. :func:`validate` (every config's
``__post_init__``) refuses NaN and infinities in any numeric field, so no entry path (flags,
ROS parameters, YAML, :func:`from_dict`) can build a config with one.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

T = TypeVar("T")


def option(
    default: Any,
    help: str,
    *,
    choices: Sequence[str] | None = None,
    low: float | None = None,
    high: float | None = None,
) -> Any:
    """A documented dataclass field; ``low``/``high`` are inclusive bounds checked on build."""
    metadata = {"help": help, "choices": tuple(choices) if choices else None}
    metadata["low"], metadata["high"] = low, high
    if isinstance(default, list | tuple):
        return dataclasses.field(default_factory=lambda: tuple(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


class ConfigError(ValueError):
    """A configuration value (or combination of values) that cannot be used."""


def validate(config: Any) -> None:
    """Check choices and ranges declared with :func:`option`, and that every number is finite
    (NaN passes every ``<``/``>`` range check); raise :class:`ConfigError` on failure."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        meta = f.metadata
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{f.name}={value!r} is not one of {meta['choices']}")
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float):
                continue
            if isinstance(v, float) and not math.isfinite(v):
                if isinstance(value, tuple):
                    raise ConfigError(f"{f.name}={value!r}: {v!r} is not a finite number")
                raise ConfigError(f"{f.name}={value!r} is not a finite number")
            if meta.get("low") is not None and v < meta["low"]:
                raise ConfigError(f"{f.name}={value!r} is below its minimum {meta['low']}")
            if meta.get("high") is not None and v > meta["high"]:
                raise ConfigError(f"{f.name}={value!r} is above its maximum {meta['high']}")


def _field_type(cls: type, f: dataclasses.Field) -> Any:
    return typing.get_type_hints(cls)[f.name]


def parse_bool(text: str) -> bool:
    """``1 true yes on`` / ``0 false no off`` (any case), as every boolean flag reads them."""
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {text!r}")


def add_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
    """Add one ``--flag`` per field of dataclass ``cls`` (underscores become dashes)."""
    group = parser.add_argument_group(cls.__name__, (cls.__doc__ or "").strip().split("\n")[0])
    for f in dataclasses.fields(cls):
        hint = _field_type(cls, f)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        flag = "--" + prefix + f.name.replace("_", "-")
        kwargs: dict[str, Any] = {
            "dest": prefix.replace("-", "_") + f.name,
            "default": argparse.SUPPRESS,
            "help": f"{f.metadata.get('help', '')} (default: {default!r})",
        }
        origin = typing.get_origin(hint)
        if origin is tuple:
            (item_type, *_) = typing.get_args(hint)
            kwargs.update(type=item_type, nargs="+")
        elif hint is bool:
            kwargs.update(type=parse_bool, metavar="BOOL")
        else:
            kwargs.update(type=hint)
        if f.metadata.get("choices"):
            kwargs["choices"] = f.metadata["choices"]
        group.add_argument(flag, **kwargs)


def from_arguments(cls: type[T], args: argparse.Namespace, prefix: str = "", **extra: Any) -> T:
    """Build ``cls`` from the flags that were given (defaults for the rest) plus ``extra``."""
    values = dict(extra)
    for f in dataclasses.fields(cls):
        dest = prefix.replace("-", "_") + f.name
        if hasattr(args, dest):
            value = getattr(args, dest)
            values[f.name] = tuple(value) if isinstance(value, list) else value
    return cls(**values)


def to_dict(config: Any) -> dict[str, Any]:
    """JSON-friendly dict of a config (tuples become lists)."""
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()
    }


def from_dict(cls: type[T], values: dict[str, Any]) -> T:
    """Inverse of :func:`to_dict`; unknown keys are an error (a renamed field must not pass)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
