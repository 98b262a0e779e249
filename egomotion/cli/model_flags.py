"""Command-line flags made from a pydantic model's fields: name, type, choices, default, bounds and help are the
model's (``EstimatorOptions``' for ``run``, ``worker``, ``report`` and ``submit``), so a flag never restates one.

The model still checks the values (``EstimatorOptions.from_args``): the flags only say what they take.
"""
from __future__ import annotations

import argparse
import types
import typing
from typing import Any, Iterable, Literal

import annotated_types
from pydantic import BaseModel
from pydantic.fields import FieldInfo


def flag_name(name: str) -> str:
    """``linear_only`` -> ``--linear-only``."""
    return f"--{name.replace('_', '-')}"


def bounds_text(field: FieldInfo) -> str:
    """The field's numeric bounds in words, e.g. ``1 to 10000`` or ``> 0, at most 1000`` ('' without bounds)."""
    low = high = ""
    for bound in field.metadata:
        if isinstance(bound, annotated_types.Ge):
            low = f">= {bound.ge}"
        elif isinstance(bound, annotated_types.Gt):
            low = f"> {bound.gt}"
        elif isinstance(bound, annotated_types.Le):
            high = f"at most {bound.le}"
        elif isinstance(bound, annotated_types.Lt):
            high = f"< {bound.lt}"
    if low.startswith(">=") and high.startswith("at most"):
        return f"{low[3:]} to {high[8:]}"
    return ", ".join(part for part in (low, high) if part)


def _plain_type(annotation: Any) -> tuple[Any, tuple | None]:
    """``(type, choices)`` of an annotation: ``int | None`` -> ``(int, None)``, a Literal -> ``(str, values)``."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        annotation = next(a for a in typing.get_args(annotation) if a is not type(None))
    if typing.get_origin(annotation) is Literal:
        values = typing.get_args(annotation)
        return type(values[0]), values
    return annotation, None


def add_model_flags(parser: argparse.ArgumentParser, model: type[BaseModel], names: Iterable[str]) -> None:
    """One flag per field ``names`` of ``model``: ``--name VALUE``; a boolean that defaults to False is
    ``--name``, one that defaults to True is ``--no-name``. Defaults are the model's."""
    for name in names:
        field = model.model_fields[name]
        default = field.get_default(call_default_factory=True)
        description = field.description or name
        kind, choices = _plain_type(field.annotation)
        if kind is bool:
            if default:
                parser.add_argument(f"--no-{name.replace('_', '-')}", dest=name, action="store_false",
                                    help=f"switch off (on by default): {description}")
            else:
                parser.add_argument(flag_name(name), dest=name, action="store_true", help=description)
            continue
        bounds = bounds_text(field)
        shown = "; ".join(part for part in (f"default {default}" if default is not None else "", bounds) if part)
        parser.add_argument(flag_name(name), dest=name, type=kind, choices=choices, default=default,
                            help=f"{description} ({shown})" if shown else description)
