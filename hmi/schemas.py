"""JSON Schemas and JSON encoding of the telemetry channels: one place for the recorder (MCAP) and the
Foxglove bridge (WebSocket), so a file and a live view show the same topics, fields and units.

Every property has exactly one JSON type ("number", "integer", "string", "boolean", "object", "array")
and every object lists its `properties`, because that is all the viewers accept: Foxglove's and
Lichtblick's parser (`parseJsonSchema`, repository lichtblick-suite/lichtblick, file
packages/mcap-support/src/parseJsonSchema.ts) switches on one type string and throws on a type list
such as ["number", "null"] ("Unsupported type"), on an object without `properties` (Object.entries of
undefined) and on arrays whose items are arrays; the channel is then dropped. JSON has no NaN:
non-finite values are written as null and each such field says so in its description (a null where
the schema says "number" is read as a missing value, not an error). docs/PROTOCOL.md section 5 and
docs/HMI.md give the message paths (`itbot/state.q[0]`).
"""

from __future__ import annotations

import json
import math
from typing import Any

from wire.state import MODE_NAMES, STATE_FIELDS, STATE_INT_KEYS

STATE_TOPIC = "itbot/state"
STATUS_TOPIC = "itbot/status"
GAPS_TOPIC = "itbot/gaps"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
_DRAFT = "https://json-schema.org/draft/2020-12/schema"
NOT_FINITE = "null = not finite"


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _integer(description: str) -> dict[str, Any]:
    return {"type": "integer", "description": description}


def _object(description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"type": "object", "description": description, "properties": properties,
            "additionalProperties": True}


def state_schema() -> dict[str, Any]:
    """JSON Schema of one itbot/state sample, generated from wire.state.STATE_FIELDS: unit and
    meaning per field; vectors are arrays of 2 (joint 1, joint 2 or x, y)."""
    props: dict[str, Any] = {}
    for f in STATE_FIELDS:
        if f.key in STATE_INT_KEYS:  # integers, never null
            codes = ", ".join(f"{c} {n}" for c, n in MODE_NAMES.items()) if f.key == "mode" else ""
            props[f.key] = _integer(f"{f.doc}: {codes}" if codes else f.doc)
        elif f.width == 1:
            props[f.key] = _number(f"{f.doc} ({f.unit}); {NOT_FINITE}")
        else:
            props[f.key] = {"type": "array", "minItems": f.width, "maxItems": f.width,
                            "items": _number(f"({f.unit}); {NOT_FINITE}"),
                            "description": f"{f.doc} ({f.unit}); [0] joint 1 or x, [1] joint 2 or y; "
                                           f"{NOT_FINITE}"}
    return {"$schema": _DRAFT, "title": "itbot/state sample", "type": "object", "properties": props,
            "required": ["t", "seq"], "additionalProperties": True}


_COUNT = "count"  # the description of plain counters
STATUS_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT, "title": "itbot/status snapshot", "type": "object", "additionalProperties": True,
    "required": ["t"],
    "properties": {
        "t": _number("daemon time (s), same clock as the samples"),
        "seq": _integer("cycle counter of the last cycle"),
        "mode": {"type": "string", "description": "mode name"},
        "mode_code": _integer("mode code (as in itbot/state)"),
        "faults": {"type": "array", "items": {"type": "string"}, "description": "active and seen faults"},
        "fault": _object("the latched fault; null when none", {
            "code": {"type": "string", "description": "fault name"},
            "joint": _integer("joint (1, 2; 0 = none)"), "value": _number("value that tripped it"),
            "limit": _number("its limit"), "seq": _integer("cycle it tripped in"),
            "message": {"type": "string"}, "holding": {"type": "boolean"}}),
        "faults_total": _integer("faults latched since start"),
        "estop": _object("e-stops", {"count": _integer(_COUNT), "seq": _integer("cycle of the last one"),
                                     "reason": {"type": "string"}}),
        "estimator_ready": {"type": "boolean"},
        "controller": {"type": "string"}, "controller_label": {"type": "string"},
        "gains": _object("FBC gains, joints 1 and 2", {
            "kp": {"type": "array", "items": _number("(1/s^2)")},
            "kd": {"type": "array", "items": _number("(1/s)")}}),
        "task": {"type": "string", "description": "running task; null when none"},
        "task_progress": {"type": "array", "items": _integer("[reference row, rows]"),
                          "description": "null when no task"},
        "heartbeat": _object("deadman", {"armed": {"type": "boolean"}, "timeout_s": _number("(s)"),
                                         "remaining_s": _number("(s); null when not armed")}),
        "loop": _object("RT loop statistics (lateness in us)", {
            "cycles": _integer(_COUNT), "missed": _integer("missed deadlines"),
            "consecutive_missed": _integer(_COUNT), "max_consecutive_missed": _integer(_COUNT),
            "lateness_mean_us": _number(f"(us); {NOT_FINITE}"), "lateness_p50_us": _number("(us)"),
            "lateness_p99_us": _number("(us)"), "lateness_p999_us": _number("(us)"),
            "lateness_max_us": _number(f"(us); {NOT_FINITE}"), "lateness_overflow": _integer(_COUNT),
            "skipped": _integer("cycles skipped by the pacer")}),
        "running": {"type": "boolean"}, "curve": {"type": "boolean"},
        "plant": _object("plant kind and counters", {"kind": {"type": "string"}}),
        "telemetry": _object("publisher counters", {k: _integer(_COUNT) for k in (
            "samples_sent", "batches_sent", "dropped_samples", "overrun_samples", "status_sent",
            "status_dropped", "status_errors", "subscribe_events", "polls", "rebinds")}),
    },
}
GAP_SCHEMA: dict[str, Any] = {
    "$schema": _DRAFT, "title": "itbot/state seq gap", "type": "object", "required": ["seq", "missing"],
    "properties": {
        "seq": _integer("first sample received after the gap"),
        "missing": _integer("samples lost just before it"),
        "first_missing": _integer("seq of the first lost sample; null when none is missing (backwards)"),
        "t": _number("t of the sample after the gap (s)"),
        "backwards": {"type": "boolean", "description": "seq went backwards (daemon restart)"},
        "skipped": _integer("scheduled cycles the daemon did not run just before it (a stall; from the "
                            "samples' slot): 0 when only the transport lost samples"),
    },
}
SCHEMAS: dict[str, dict[str, Any]] = {STATE_TOPIC: state_schema(), STATUS_TOPIC: STATUS_SCHEMA,
                                      GAPS_TOPIC: GAP_SCHEMA}
"""Topic -> JSON Schema, in the order the channels are registered; the schema name is the topic."""


class LogClock:
    """The time stamp of every message (MCAP log_time and publish_time, Foxglove's message time), in
    Unix ns: the local wall clock when the first message arrived + (t - t of that message) x 1e9, t
    being the daemon's clock in the message. Viewers show real dates and the exact 1 ms spacing of the
    cycles (arrival times would pile the samples of a batch up). Messages without a finite `t` get
    their arrival time."""

    def __init__(self) -> None:
        self._anchor: tuple[int, float] | None = None  # (unix ns, daemon t) of the first message

    def stamp(self, t: Any, recv_ns: int) -> int:
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            return recv_ns
        if self._anchor is None:
            self._anchor = (recv_ns, float(t))
        return max(0, self._anchor[0] + round((t - self._anchor[1]) * 1e9))


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    return value


def to_json_bytes(obj: Any) -> bytes:
    """Compact JSON, Python's shortest round-trip floats; non-finite floats become null."""
    try:
        text = json.dumps(obj, allow_nan=False, separators=(",", ":"))
    except ValueError:
        text = json.dumps(_finite_or_none(obj), allow_nan=False, separators=(",", ":"))
    return text.encode()
