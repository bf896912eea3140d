"""PyYAML's safe loader, with the numbers YAML 1.2 has and YAML 1.1 lacks (pure).

PyYAML implements YAML 1.1, whose floats need a dot: ``1e-4``, ``6e0`` or ``1.0e300`` load
as *strings* there, though every YAML 1.2 reader (and every user) takes them for numbers.
:class:`Loader` adds the YAML 1.2 core schema's exponent forms as floats, so that every
consumer of a mapping (the experiment schema and the free sections it hands on: sensors,
estimator, bridge; the driver profiles) sees a number. Nothing else changes: ``12`` is still an
int, ``1.5`` a float, ``"1e-4"`` (quoted) a string."""

from __future__ import annotations

import re
from typing import Any

import yaml

__all__ = ["Loader", "safe_load"]


class Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` + floats in exponent form without a dot (YAML 1.2 core schema)."""


Loader.add_implicit_resolver(  # appended: the int and YAML 1.1 float resolvers still come first
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)[eE][-+]?[0-9]+$"),
    list("-+.0123456789"))


def safe_load(text: str) -> Any:
    """``yaml.safe_load`` with :class:`Loader`."""
    return yaml.load(text, Loader=Loader)  # noqa: S506 - a SafeLoader subclass
