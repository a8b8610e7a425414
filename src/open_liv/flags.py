"""How a library config reads as command-line flags (tyro): its `Optional[X] = None` settings shown as
`--flag X ... (optional)`, not tyro's `--flag {None}|X ... (default: None)`, which reads as if None were
a value to type. The config class itself gains the metadata (no subclass: a config pickles, compares
and resumes as the library's own class)."""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from .modelspec import ModelSpec
from .readoptions import ReadOptions

_METAVARS = {Path: "PATH", str: "STR", int: "INT", float: "FLOAT"}


def optional_flags(cls):
    """Mark `cls`'s `Optional[X] = None` fields (and those of the sub-configs its fields default to)
    as optional flags for tyro, in place; returns `cls`. Idempotent."""
    if cls.__dict__.get("_optional_flags_done"):
        return cls
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        nested = None if f.default_factory is dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(nested):
            optional_flags(type(nested))  # a sub-config (BCConfig's encoder): its flags too
            continue
        kind = hints[f.name]
        if f.default is not None or typing.get_origin(kind) not in (Union, types.UnionType):
            continue
        inner = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(inner) != 1:
            continue
        if typing.get_origin(inner[0]) is Literal:
            metavar = "{" + ",".join(map(str, typing.get_args(inner[0]))) + "}"
        else:
            metavar = _METAVARS.get(inner[0], getattr(inner[0], "__name__", "VALUE").upper())
        owner = next(c for c in cls.__mro__ if f.name in c.__dict__.get("__annotations__", {}))
        owner.__annotations__[f.name] = Annotated[kind, tyro.conf.arg(metavar=metavar,
                                                                      help_behavior_hint="(optional)")]
    cls._optional_flags_done = True
    return cls


Model = tyro.conf.OmitArgPrefixes[optional_flags(ModelSpec)]
"""A command's model flags (--model, --pretrained, --precision, ...), unprefixed."""
Read = tyro.conf.OmitArgPrefixes[optional_flags(ReadOptions)]
"""A command's dataset-reading flags (--camera, --frame-offset), unprefixed."""
