"""Config validation shared by every config dataclass: dict round trip and field checks."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import fields
from typing import Any


class DictConfig:
    """from_dict / to_dict for a config dataclass: unknown keys raise, naming them."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Any:
        if not isinstance(data, dict):
            raise ValueError(f"{cls.__name__}.from_dict: expected a dict, got "
                             f"{type(data).__name__}")
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown field(s) {unknown}")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def check_ints(cfg: Any, names: tuple[str, ...], minimum: int = 1) -> None:
    """Refuse a bool, a non-integer or a value below `minimum` in each field."""
    for name in names:
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
            raise ValueError(f"{type(cfg).__name__}.{name}={value!r}: must be {what}")


def check_finite_numbers(cfg: Any, names: tuple[str, ...]) -> None:
    """Refuse a bool, a non-number, NaN or inf in each field; store the rest as float (JSON
    gives ints for whole numbers)."""
    for name in names:
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise ValueError(f"{type(cfg).__name__}.{name}={value!r}: must be a finite number")
        setattr(cfg, name, float(value))
