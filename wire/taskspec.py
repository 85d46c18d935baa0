"""Typed task parameters: the one definition of what a valid parameter value is.

Standard library only, so both the daemon's task registry (`rt_core.tasks`, which builds the
trajectories) and the HMI (`hmi.tasks`, which checks a command line against the daemon's JSON
catalog before sending `start`) use the same rules and messages without importing numba.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


class TaskError(ValueError):
    """An unknown task or parameter, or a parameter value of the wrong type or out of range."""


def _choice_key(value: Any) -> str | None:
    """Text of a choice value; integers and integer text are written signed, so 1, "1", "+1" match."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return f"{value:+d}"
    if isinstance(value, str):
        text = value.strip()
        try:
            return f"{int(text):+d}"
        except ValueError:
            return text
    return None


MAX_POINTS = 3000
"""The most waypoints a "points" parameter takes (60 s at 20 ms; about 57 kB on the wire, inside the
protocol's 64 KiB request limit)."""


def _points(value: Any, where: str, lo: float | None, hi: float | None) -> list[list[float]]:
    """A list of [a, b] pairs of finite numbers in [lo, hi], at least 2 and at most MAX_POINTS (also
    as JSON text, as typed on a command line)."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            raise TaskError(f"{where}: {value[:40]!r} is not a JSON list of [q1, q2] pairs") from None
    if not isinstance(value, (list, tuple)):
        raise TaskError(f"{where}: must be a list of [q1, q2] pairs, got {type(value).__name__}")
    if not 2 <= len(value) <= MAX_POINTS:
        raise TaskError(f"{where}: must have 2 to {MAX_POINTS} points, got {len(value)}")
    out = []
    for i, p in enumerate(value):
        if not (isinstance(p, (list, tuple)) and len(p) == 2):
            raise TaskError(f"{where}: point {i} must be a pair [q1, q2], got {p!r}")
        pair = []
        for v in p:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise TaskError(f"{where}: point {i} = {p!r}: must be two finite numbers")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise TaskError(f"{where}: point {i} = {p!r}: must be in [{lo}, {hi}]")
            pair.append(float(v))
        out.append(pair)
    return out


@dataclass(frozen=True)
class ParamSpec:
    """One task parameter: type "float" | "int" | "choice" | "points" (a list of [q1, q2] pairs),
    default, unit, inclusive range (per coordinate for points), help."""

    type: str
    default: float | int | str
    unit: str = "-"
    min: float | None = None
    max: float | None = None
    help: str = ""
    choices: tuple[str, ...] = ()
    required: bool = False  # no usable default: the request must give it

    def coerce(self, value: Any, where: str) -> float | int | str | list[list[float]]:
        """The checked value, or TaskError naming `where` (task and parameter)."""
        if self.type == "points":
            return _points(value, where, self.min, self.max)
        if self.type == "choice":
            key = _choice_key(value)
            if key not in self.choices:
                raise TaskError(f"{where} = {value!r}: must be one of {', '.join(self.choices)}")
            return key
        number = self._number(value, where)
        if not math.isfinite(number):
            raise TaskError(f"{where} = {value!r}: must be finite")
        if (self.min is not None and number < self.min) or (self.max is not None and number > self.max):
            raise TaskError(f"{where} = {value!r}: must be in [{self.min}, {self.max}] {self.unit}")
        return number

    def _number(self, value: Any, where: str) -> float | int:
        kind = "a whole number" if self.type == "int" else "a number"
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise TaskError(f"{where} = {value!r}: must be {kind} ({self.unit})")
        try:
            number = float(value) if self.type == "float" else int(value)
        except (ValueError, OverflowError):
            raise TaskError(f"{where} = {value!r}: must be {kind} ({self.unit})") from None
        if self.type == "int" and isinstance(value, float) and number != value:
            raise TaskError(f"{where} = {value!r}: must be {kind}")
        return number

    def to_json(self) -> dict[str, Any]:
        return {"type": self.type, "default": self.default, "unit": self.unit, "min": self.min,
                "max": self.max, "choices": list(self.choices), "help": self.help, "required": self.required}

    @classmethod
    def from_json(cls, spec: Mapping[str, Any]) -> ParamSpec:
        """The spec back from its `to_json` form (as the daemon's task catalog carries it)."""
        return cls(type=spec.get("type", "float"), default=spec.get("default"), unit=spec.get("unit") or "-",
                   min=spec.get("min"), max=spec.get("max"), help=spec.get("help", ""),
                   choices=tuple(spec.get("choices") or ()), required=bool(spec.get("required", False)))
