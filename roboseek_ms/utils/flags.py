"""Command-line types: numbers that must be positive are refused while the flags are parsed, with
the flag and the value in the message (``--views 0`` never reaches the renderer)."""

from __future__ import annotations

from typing import Annotated

from tyro.constructors import PrimitiveConstructorSpec


def _positive_int(args: list[str]) -> int:
    (text,) = args
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise ValueError(f"must be a positive integer (>= 1), got {value}")
    return value


PositiveInt = Annotated[int, PrimitiveConstructorSpec(
    nargs=1, metavar="INT>=1", instance_from_str=_positive_int,
    is_instance=lambda x: isinstance(x, int) and not isinstance(x, bool) and x >= 1,
    str_from_instance=lambda x: [str(x)])]
"""An int >= 1 on the command line (in Python, a plain int: configs still check it)."""
