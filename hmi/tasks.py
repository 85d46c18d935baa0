"""Client-side check of task parameters against the daemon's task catalog, before `start` is sent.

The daemon validates everything again (`rt_core.tasks.build_task`: the whole trajectory against
joint position and velocity limits, workspace, singularities) and is the authority; checking here
first gives the therapist a clear message from the catalog itself (names, types, units, ranges) and
catches unreachable Cartesian targets without a round trip. Works on the plain JSON catalog
(`get_config()["tasks"]`, `rt_core.tasks.task_catalog()`), so it imports no numba.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from wire.taskspec import ParamSpec, TaskError

TaskParamError = TaskError
"""A task or parameter the catalog does not allow; the message names it and what is valid."""


def parse_assignments(items: Iterable[str]) -> dict[str, str]:
    """["move_time=3", "x1=0.4"] -> {"move_time": "3", "x1": "0.4"} (values stay text)."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise TaskParamError(f"--param {item!r}: expected NAME=VALUE, e.g. move_time=3.0")
        if key in out:
            raise TaskParamError(f"--param {key} given twice")
        out[key] = value.strip()
    return out


def _points(values: Mapping[str, Any], specs: Mapping[str, Any]) -> list[tuple[str, float, float]]:
    """Cartesian points of a task: parameter pairs xN / yN in metres ("x"/"y", "x0"/"y0", ...)."""
    out = []
    for name, spec in specs.items():
        if name.startswith("x") and spec.get("unit") == "m":
            partner = "y" + name[1:]
            if partner in specs and specs[partner].get("unit") == "m":
                out.append((f"({name}, {partner})", float(values[name]), float(values[partner])))
    return out


def check_task(catalog: Mapping[str, Any], task: str, params: Mapping[str, Any],
               reach: tuple[float, float] | None = None) -> dict[str, Any]:
    """The given parameters converted to their catalog types (missing ones are left to the daemon's
    defaults); raises TaskParamError. With `reach` = (r_min, r_max) in metres (the links' annulus
    |l1 - l2| .. l1 + l2), every Cartesian point of the task, defaults included, must lie inside it."""
    tasks = catalog.get("tasks", {})
    if task not in tasks:
        raise TaskParamError(f"unknown task {task!r}; valid: {', '.join(tasks)}")
    specs = tasks[task].get("params", {})
    unknown = [k for k in params if k not in specs]
    if unknown:
        raise TaskParamError(f"task '{task}': unknown parameter {unknown[0]!r}; valid: {', '.join(specs)}")
    given = {k: ParamSpec.from_json(specs[k]).coerce(v, f"task '{task}' parameter '{k}'")
             for k, v in params.items()}
    if reach is not None:
        r_min, r_max = reach
        merged = {k: given.get(k, spec.get("default")) for k, spec in specs.items()}
        for label, x, y in _points(merged, specs):
            r = math.hypot(x, y)
            if not r_min <= r <= r_max:
                raise TaskParamError(
                    f"task '{task}': point {label} = ({x:g}, {y:g}) m is out of reach: its distance "
                    f"{r:.3f} m from the base is outside [{r_min:.3f}, {r_max:.3f}] m")
    return given


def reach_of(config: Mapping[str, Any]) -> tuple[float, float] | None:
    """(|l1 - l2|, l1 + l2) from a get_config reply's robot parameters, None if it has no link lengths."""
    robot = config.get("params", {}).get("robot", {}) if isinstance(config.get("params"), Mapping) else {}
    l1, l2 = robot.get("l1"), robot.get("l2")
    if isinstance(l1, (int, float)) and isinstance(l2, (int, float)):
        return abs(l1 - l2), l1 + l2
    return None


def describe(catalog: Mapping[str, Any]) -> str:
    """The catalog as text for `itbot hmi tasks`: each task, its parameters, unit, range, default."""
    lines = []
    for name, task in catalog.get("tasks", {}).items():
        flag = "  [simulation only: leaves the joint limits]" if task.get("limits_lifted") else ""
        lines.append(f"{name}{flag}")
        lines.append(f"    {task.get('description', '')}")
        for key, spec in task.get("params", {}).items():
            if spec.get("type") == "choice":
                rng = "one of " + "|".join(spec.get("choices") or [])
            else:
                rng = f"[{spec.get('min')}, {spec.get('max')}] {spec.get('unit')}"
            default = f"{'required':<14}" if spec.get("required") else f"default {spec.get('default')!s:<6}"
            lines.append(f"    -p {key + '=':<10} {default} {rng:<24} {spec.get('help', '')}")
    return "\n".join(lines)
