"""Config dataclasses mirrored 1:1 as ROS parameters (``docs/architecture.md`` §4).

A field's metadata (``help``, ``low``, ``high``, ``choices``, as written by the projects'
``option()`` helpers) becomes its ``ParameterDescriptor``: the description, an integer or
floating-point range enforced by ROS on every set, and the allowed choices in
``additional_constraints``. Fields are declared read-only by default: a change needs a restart
(reconfigure through the lifecycle), which is what ``ros2 param set`` then reports.

A start-up value out of its range or of the wrong type makes :func:`declare` raise rclpy's
``ParameterException``; :func:`read` raises ``ValueError`` for NaN or an infinity (in scalars
and arrays alike, ranged or not) and for whatever the dataclass's own validation refuses.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from typing import Any, TypeVar

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)
from rclpy.exceptions import ParameterUninitializedException
from rclpy.parameter import Parameter

T = TypeVar("T")

_INT_MAX = 2**63 - 1


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def _descriptor(cls: type, f: dataclasses.Field, read_only: bool) -> ParameterDescriptor:
    hint = typing.get_type_hints(cls)[f.name]
    meta = f.metadata
    item = typing.get_args(hint)[0] if typing.get_origin(hint) is tuple else hint
    types = {
        bool: ParameterType.PARAMETER_BOOL,
        int: ParameterType.PARAMETER_INTEGER,
        float: ParameterType.PARAMETER_DOUBLE,
        str: ParameterType.PARAMETER_STRING,
    }
    array_types = {
        bool: ParameterType.PARAMETER_BOOL_ARRAY,
        int: ParameterType.PARAMETER_INTEGER_ARRAY,
        float: ParameterType.PARAMETER_DOUBLE_ARRAY,
        str: ParameterType.PARAMETER_STRING_ARRAY,
    }
    is_array = typing.get_origin(hint) is tuple
    descriptor = ParameterDescriptor(
        name=f.name,
        type=(array_types if is_array else types)[item],
        description=meta.get("help", ""),
        read_only=read_only,
    )
    low, high = meta.get("low"), meta.get("high")
    # ROS enforces ranges on scalar parameters only; arrays are checked by the dataclass.
    if not is_array and (low is not None or high is not None):
        if item is int:
            descriptor.integer_range = [
                IntegerRange(
                    from_value=int(low) if low is not None else -_INT_MAX,
                    to_value=int(high) if high is not None else _INT_MAX,
                    step=0,
                )
            ]
        elif item is float:
            descriptor.floating_point_range = [
                FloatingPointRange(
                    from_value=float(low) if low is not None else -sys.float_info.max,
                    to_value=float(high) if high is not None else sys.float_info.max,
                    step=0.0,
                )
            ]
    if meta.get("choices"):
        descriptor.additional_constraints = "one of: " + ", ".join(meta["choices"])
    return descriptor


def _ros_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def declare(node: Any, cls: type, read_only: bool = True, exclude: tuple[str, ...] = ()) -> None:
    """Declare one parameter per field of ``cls`` on ``node`` (defaults from the dataclass;
    launch files, YAML and ``parameter_overrides`` set them), skipping ``exclude`` and names
    already declared."""
    for f in dataclasses.fields(cls):
        if f.name in exclude or node.has_parameter(f.name):
            continue
        descriptor = _descriptor(cls, f, read_only)
        default = _ros_value(_default(f))
        if default == []:
            # rclpy types an empty list as a byte array: declare the array type itself
            # (no default; read() then takes the dataclass's, the empty tuple).
            default = Parameter.Type(descriptor.type)
        node.declare_parameter(f.name, default, descriptor)


def read(node: Any, cls: type[T], **extra: Any) -> T:
    """Build ``cls`` from the node's parameters (``extra`` wins); the dataclass validates."""
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in extra:
            values[f.name] = extra[f.name]
            continue
        try:
            value = node.get_parameter(f.name).value
        except ParameterUninitializedException:  # an array declared without a default
            value = _default(f)
        if value is None:
            value = _default(f)
        if typing.get_origin(hints[f.name]) is tuple:
            (item,) = typing.get_args(hints[f.name])[:1]
            value = tuple(item(v) for v in value)
        elif hints[f.name] is float and isinstance(value, int):
            value = float(value)
        for number in value if isinstance(value, tuple) else (value,):
            if isinstance(number, float) and not math.isfinite(number):
                raise ValueError(f"{f.name}={value!r} is not a finite number")
        values[f.name] = value
    return cls(**values)


def yaml_parameters(*classes: type, overrides: dict | None = None) -> dict[str, Any]:
    """The ``ros__parameters`` mapping of the given dataclasses' defaults (for ``config/``)."""
    overrides = overrides or {}
    values: dict[str, Any] = {}
    for cls in classes:
        for f in dataclasses.fields(cls):
            values.setdefault(f.name, _ros_value(overrides.get(f.name, _default(f))))
    return values
