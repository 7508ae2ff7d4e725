"""One validated base for every command's settings (flow, tank, gradient, gymnax).

It lives in ``agents/`` beside the run-folder rules (``agents.runfolder``), which
store a command's settings in its manifest and compare them on ``--resume``.

A settings class is a frozen dataclass deriving from :class:`SettingsBase`. Before its
own range checks, the base checks every field against its annotation: ``bool`` fields
take only bools (``one_action="yes"`` is refused), ``int`` fields integers (numpy ones
too), ``float`` fields finite real numbers (numpy scalars too, stored as Python
floats), ``str`` fields strings, ``tuple[...]`` fields sequences (stored as tuples),
each optionally ``| None``. The result is JSON-able (:meth:`to_dict`) and rebuilt by
:meth:`from_dict`, which names any unknown field.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxflow import validate


class SettingsError(ValueError):
    """A setting is out of range; the message names it and the allowed values."""


def _parse(annotation: str) -> tuple[str, bool]:
    """``"float | None"`` -> ``("float", True)``."""
    parts = [p.strip() for p in annotation.split("|")]
    optional = "None" in parts
    parts = [p for p in parts if p != "None"]
    return (parts[0] if len(parts) == 1 else annotation), optional


def _check_field(name: str, kind: str, value):
    if kind == "bool":
        return validate.boolean(name, value, error=SettingsError)
    if kind == "int":
        return validate.integer(name, value, error=SettingsError)
    if kind == "float":
        if not validate.is_number(value) or not math.isfinite(float(value)):
            raise SettingsError(f"{name} must be a finite number, got {value!r}")
        return float(value)
    if kind == "str":
        if not isinstance(value, str):
            raise SettingsError(f"{name} must be a string, got {value!r}")
        return value
    if kind.startswith("tuple["):
        if isinstance(value, str) or not isinstance(value, list | tuple | np.ndarray):
            raise SettingsError(f"{name} must be a sequence, got {value!r}")
        inner = kind[len("tuple[") : -1].split(",")[0].strip()
        items = tuple(value)
        if inner in ("int", "float", "bool"):
            items = tuple(_check_field(name, inner, v) for v in items)
        return items
    return value


@dataclasses.dataclass(frozen=True)
class SettingsBase:
    """Type checks from the annotations, ``replace``, ``to_dict``, ``from_dict``."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if not isinstance(f.type, str):
                continue
            kind, optional = _parse(f.type)
            value = getattr(self, f.name)
            if value is None:
                if not optional:
                    raise SettingsError(f"{f.name} must be set, got None")
                continue
            object.__setattr__(self, f.name, _check_field(f.name, kind, value))
        self.check()

    def check(self) -> None:
        """Range checks of the subclass (the types are checked already)."""

    def _set(self, name: str, value) -> None:
        object.__setattr__(self, name, value)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {
            f.name: (list(v) if isinstance(v, tuple) else v)
            for f in dataclasses.fields(self)
            for v in [getattr(self, f.name)]
        }

    @classmethod
    def from_dict(cls, data: dict, *, where: str = "settings"):
        """The settings stored by :meth:`to_dict` (unknown fields are an error)."""
        if not isinstance(data, dict):
            raise SettingsError(f"{where}: settings must be a JSON object")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise SettingsError(f"{where}: unknown settings {sorted(unknown)}")
        return cls(**data)


def require(value, cls: type, what: str):
    """``value`` if it is a ``cls``; else one :class:`SettingsError` line."""
    if not isinstance(value, cls):
        hint = (
            f"; build one with {cls.__name__}(**d)" if isinstance(value, dict) else ""
        )
        raise SettingsError(
            f"{what} must be a {cls.__name__}, got {type(value).__name__}{hint}"
        )
    return value
