"""Lossless telemetry recording to MCAP (JSON messages with JSON Schemas), reading it back, repairing
it, CSV export.

Why MCAP + JSON: Foxglove and PlotJuggler open it directly, the schemas (`hmi.schemas`, shared with
the Foxglove bridge) make every field self-describing, and Python's float repr in JSON round-trips
exactly (non-finite values, which JSON cannot hold, are written as null: NaN means "not known" in the
telemetry, e.g. q_true on hardware). Channels (docs/HMI.md "Recording format"):

- `itbot/state`: one message per RT cycle sample, exactly as received (all keys, newer ones too);
- `itbot/status`: one message per status snapshot (about 10 Hz);
- `itbot/gaps`: one message per discontinuity of `seq` (lost samples, daemon restart).

log_time (ns) = publish_time = the local wall clock when the first message arrived + (t - t of that
message): real dates in the viewers, exact 1 ms spacing from the daemon's own clock (samples arrive
in batches, so arrival times would pile up; PlotJuggler stamps with publish_time by default).

Crash safety (`AlwaysValidFile`): every `flush_interval` seconds the chunk in progress is committed
so that the file is a complete MCAP (data end, footer, magic) after every single write() the recorder
makes: a recorder killed at any instant (SIGKILL, OOM, power of the terminal; not a power cut of the
computer, which only the final fsync covers) leaves a file that `mcap.reader.make_reader(f)` and the
viewers read, holding everything up to the last flush. The index and the summary are written on a
clean finish; `recover` rewrites any cut file, also one from another writer, into an indexed one.
"""

from __future__ import annotations

import csv
import json
import os
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from hmi.schemas import (
    GAPS_TOPIC,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SCHEMAS,
    STATE_TOPIC,
    STATUS_TOPIC,
    LogClock,
    to_json_bytes,
)
from hmi.telemetry import Message as TelemetryMessage
from hmi.telemetry import TelemetrySubscriber
from wire.protocol import PROTOCOL_VERSION, ProtocolError
from wire.state import MODE_NAMES, STATE_FIELDS

DEFAULT_FLUSH_INTERVAL = 0.5  # s: the most a killed recorder can lose
DEFAULT_CHUNK_SIZE = 1 << 20  # bytes: chunks also end at this size between flushes


# --- a file that is a valid MCAP at every instant ------------------------------------------------
def _records(*records: Any) -> bytes:
    builder = RecordBuilder()
    for r in records:
        r.write(builder)
    return builder.end()


PAD_OPCODE = 0xFF  # MCAP reserves 0x80-0xFF for application records; every reader skips unknown ones
_PAD_HEADER = struct.Struct("<BQ")  # opcode, length: the 9 bytes that start every MCAP record
_EMPTY_FOOTER = _records(Footer(summary_start=0, summary_offset_start=0, summary_crc=0)) + MCAP0_MAGIC
_OPEN_END = _records(DataEnd(data_section_crc=0)) + _EMPTY_FOOTER
"""Data end, a footer without summary, magic: the end of a file still being written. A reader that finds
this footer (`summary_start` 0) reads the file linearly up to the first footer it meets."""
PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _pad(length: int) -> bytes:
    """A whole record of `length` bytes (>= 9) that readers skip."""
    return _PAD_HEADER.pack(PAD_OPCODE, length - _PAD_HEADER.size) + bytes(length - _PAD_HEADER.size)


def _pwrite_all(fd: int, data: bytes, offset: int) -> None:
    view = memoryview(data)
    while view:
        n = os.pwrite(fd, view, offset)
        if n <= 0:
            raise OSError(f"short write at offset {offset}")
        view, offset = view[n:], offset + n


class AlwaysValidFile:
    """The byte sink of `mcap.Writer` (it calls write/tell/flush only): buffers what the writer emits and
    commits it so that the file on disk is a complete MCAP before and after every write() system call.

    On disk the file always ends in `_OPEN_END` (data end, footer with no summary, magic). A commit of
    new bytes C (chunks, metadata) at the end of a file whose current end sits at offset E:

    1. writes a new end beyond EOF, after a gap of len(C) bytes: one write of 50 bytes placed inside one
       page (an alignment pad is added to C when needed), so it is never torn (Linux copies a write
       into the page cache page by page, and SIGKILL can stop it only between pages). The file ends in a
       valid footer; a reader reads linearly and stops at the first footer, the old one at E;
    2. writes C into the gap, still behind the old footer, so a kill part-way changes nothing readers see;
    3. turns the old end into padding: one 9-byte write at E (inside one page since the end was
       placed there), after which readers skip it and read C and the new end.

    A write that fails (disk full, RLIMIT_FSIZE) in step 1 or 2 cuts the file back to its size before
    the commit, so it stays exactly what it was. The first commit writes a temporary file and renames it
    into place: nothing exists at `path` until there is something to keep. `finish()` adds the summary
    the same way and then writes the real footer over the empty one (only its summary offsets change).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None
        self._buffer = bytearray()
        self._eof = 0  # file size: where buffered bytes go, after the current end
        self._end_at = 0  # offset of the current `_OPEN_END`
        self.commits = 0

    # the interface mcap.Writer uses
    def write(self, data: bytes) -> int:
        self._buffer += data
        return len(data)

    def tell(self) -> int:
        return self._eof + len(self._buffer)

    def flush(self) -> None:
        """Called by `Writer.flush()`: commit everything buffered."""
        self.commit()

    @property
    def on_disk(self) -> bool:
        return self._fd is not None

    def commit(self, footer: bytes = b"") -> None:
        """Make the buffered bytes part of the file; `footer` (29 bytes) replaces the empty footer last."""
        if not self._buffer and not footer:
            return
        data = bytes(self._buffer)
        if footer:  # the writer's own end (summary ... footer, magic) is in the buffer: keep it readable
            data, end = data[:-len(_EMPTY_FOOTER)], _EMPTY_FOOTER
        else:
            data, end = data + self._alignment(self._eof + len(data)), _OPEN_END
        start = self._eof
        end_at = start + len(data)
        if self._fd is None:
            self._create(data + end)
        else:
            try:
                _pwrite_all(self._fd, end, end_at)
                _pwrite_all(self._fd, data, start)
            except OSError:
                os.ftruncate(self._fd, start)  # the file as it was before this commit
                raise
            old_end = _PAD_HEADER.pack(PAD_OPCODE, start - self._end_at - _PAD_HEADER.size)
            _pwrite_all(self._fd, old_end, self._end_at)
        if footer:
            _pwrite_all(self._fd, footer, end_at)
        self._end_at, self._eof = end_at, end_at + len(end)
        self._buffer.clear()
        self.commits += 1

    @staticmethod
    def _alignment(end_at: int) -> bytes:
        """Padding that puts a `_OPEN_END` starting at `end_at` inside one page (one untorn write)."""
        room = PAGE - end_at % PAGE
        if room >= len(_OPEN_END):
            return b""
        return _pad(room if room >= _PAD_HEADER.size else room + PAGE)

    def _create(self, content: bytes) -> None:
        temp = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")
        fd = os.open(temp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            _pwrite_all(fd, content, 0)
            os.replace(temp, self.path)
        except OSError:
            os.close(fd)
            temp.unlink(missing_ok=True)
            raise
        self._fd = fd

    def finish(self) -> None:
        """Commit the writer's final bytes (data end, summary, footer, magic), fsync and close."""
        data = bytes(self._buffer)
        footer = data[-len(_EMPTY_FOOTER):-len(MCAP0_MAGIC)]
        self._buffer[-len(_EMPTY_FOOTER):] = _EMPTY_FOOTER
        self.commit(footer)
        os.fsync(self._fd)
        self.close()

    def close(self) -> None:
        """Close without writing (what was committed stays, valid)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


@dataclass
class RecordStats:
    """What a recording holds; `gaps` lists every discontinuity seen (`Gap.to_json`)."""

    path: str
    samples: int = 0
    status: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    missing: int = 0
    backwards: int = 0
    gaps: list[dict[str, Any]] = field(default_factory=list)
    bad_messages: int = 0
    flushes: int = 0
    wall_s: float = 0.0
    bytes: int = 0

    def to_json(self) -> dict[str, Any]:
        return {"path": self.path, "samples": self.samples, "status": self.status,
                "first_seq": self.first_seq, "last_seq": self.last_seq, "gaps": len(self.gaps),
                "missing": self.missing, "backwards": self.backwards, "bad_messages": self.bad_messages,
                "flushes": self.flushes, "wall_s": round(self.wall_s, 3), "bytes": self.bytes,
                "gap_list": self.gaps[:100]}


class McapRecorder:
    """Writes telemetry messages to an MCAP file; commits a chunk every `flush_interval` seconds
    (`AlwaysValidFile`). Nothing is written to `path` before the first message has been committed."""

    def __init__(self, path: str | Path, *, flush_interval: float = DEFAULT_FLUSH_INTERVAL,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, compress: bool = True,
                 metadata: dict[str, str] | None = None, config: Any = None) -> None:
        if not flush_interval > 0:
            raise ValueError(f"flush_interval must be > 0 s, got {flush_interval!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not os.access(self.path.parent, os.W_OK):  # say so now, not at the first flush
            raise PermissionError(f"cannot write in {self.path.parent}")
        self.flush_interval = flush_interval
        self._file = AlwaysValidFile(self.path)
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.ZSTD if compress else CompressionType.NONE)
        self._writer.start(profile="", library="itbot-rt hmi recorder")
        ids = {}
        for topic, schema in SCHEMAS.items():
            sid = self._writer.register_schema(topic, SCHEMA_ENCODING, json.dumps(schema).encode())
            ids[topic] = self._writer.register_channel(topic, MESSAGE_ENCODING, sid)
        self._state_ch, self._status_ch, self._gaps_ch = ids[STATE_TOPIC], ids[STATUS_TOPIC], ids[GAPS_TOPIC]
        now = time.time_ns()
        self._writer.add_metadata("itbot.recording", {
            "started": datetime.now(UTC).isoformat(), "protocol": str(PROTOCOL_VERSION),
            "log_time": "unix ns at the first message + (t - t of that message) * 1e9; t is the daemon "
                        "clock; publish_time = log_time",
            "non_finite": "written as null", **(metadata or {})})
        if config is not None:
            self._writer.add_attachment(now, now, "get_config.json", "application/json",
                                        to_json_bytes(config))
        self._clock = LogClock()
        self._next_flush = time.monotonic() + flush_interval
        self._started = time.monotonic()
        self._closed = False
        self.stats = RecordStats(str(self.path))
        self.saved_samples = 0  # samples on disk as of the last commit

    def _add(self, channel: int, t: Any, recv_ns: int, data: Any, sequence: int = 0) -> None:
        stamp = self._clock.stamp(t, recv_ns)  # log_time = publish_time: the sample's own time
        self._writer.add_message(channel, stamp, to_json_bytes(data), stamp, sequence=sequence)

    def add(self, msg: TelemetryMessage) -> None:
        """Write one telemetry message (every sample of a batch, its gaps, or a status map)."""
        s = self.stats
        for gap in msg.gaps:
            s.gaps.append(gap.to_json())
            s.missing += gap.missing
            s.backwards += gap.backwards
            self._add(self._gaps_ch, gap.t, msg.recv_ns, gap.to_json())
        for sample in msg.samples:
            seq = sample["seq"]
            self._add(self._state_ch, sample["t"], msg.recv_ns, sample, seq & 0xFFFFFFFF)
            if s.first_seq is None:
                s.first_seq = seq
            s.last_seq = seq
        s.samples += len(msg.samples)
        if msg.status is not None:
            self._add(self._status_ch, msg.status.get("t"), msg.recv_ns, msg.status)
            s.status += 1

    @property
    def received(self) -> bool:
        """Whether any message has been added."""
        return self.stats.samples + self.stats.status + len(self.stats.gaps) > 0

    def maybe_flush(self, now: float | None = None) -> None:
        """Flush if `flush_interval` has passed since the last flush."""
        now = time.monotonic() if now is None else now
        if now >= self._next_flush:
            self.flush()
            self._next_flush = now + self.flush_interval

    def flush(self) -> None:
        """Finish the chunk in progress and commit it to the file (none before the first message)."""
        if not self.received:
            return
        self._writer.flush()
        self.stats.flushes += 1
        self.saved_samples = self.stats.samples

    def close(self) -> RecordStats:
        """Write the summary metadata and the MCAP index, fsync, close; returns the statistics."""
        if self._closed:
            return self.stats
        self._closed = True
        s = self.stats
        s.wall_s = time.monotonic() - self._started
        summary = {k: json.dumps(v) for k, v in s.to_json().items() if k != "bytes"}
        self._writer.add_metadata("itbot.summary", summary)
        self._writer.finish()
        try:
            self._file.finish()
        finally:
            self._file.close()
        self.saved_samples = s.samples
        s.bytes = self.path.stat().st_size
        return s

    def abandon(self) -> None:
        """Stop without writing anything more: what was committed stays on disk, complete and valid
        (nothing at all when no message had been committed)."""
        self._closed = True
        self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NoTelemetryError(TimeoutError):
    """No telemetry arrived; nothing was written."""


def record(sub: TelemetrySubscriber, path: str | Path, duration: float | None = None, *,
           stop: threading.Event | None = None, first_timeout: float | None = 10.0,
           on_message: Callable[[TelemetryMessage], None] | None = None,
           **recorder_kwargs: Any) -> RecordStats:
    """Record everything `sub` receives into `path` until `duration` seconds have passed, `stop` is
    set, or KeyboardInterrupt; the file is closed properly in every case.

    Raises NoTelemetryError, leaving no file, when no message arrives within `first_timeout` seconds or
    before the recording ends. A write that fails (disk full, file size limit) raises OSError naming the
    file and how many samples it holds: the file stays readable with everything up to the last flush."""
    rec = McapRecorder(path, **recorder_kwargs)
    end = None if duration is None else time.monotonic() + duration
    first_deadline = None if first_timeout is None else time.monotonic() + first_timeout
    poll_ms = max(1, int(min(rec.flush_interval, 0.1) * 1000))
    try:
        while not (stop is not None and stop.is_set()):
            now = time.monotonic()
            if end is not None and now >= end:
                break
            try:
                msg = sub.recv(poll_ms)
            except ProtocolError:  # a malformed message is counted (sub.bad_messages), never fatal
                continue
            if msg is not None:
                rec.add(msg)
                if on_message is not None:
                    on_message(msg)
            elif first_deadline is not None and not rec.received and now >= first_deadline:
                break
            rec.maybe_flush()
        if not rec.received:
            waited = time.monotonic() - rec._started
            raise NoTelemetryError(f"no telemetry from {sub.endpoint} in {waited:.1f} s; is the RT daemon "
                                   f"running and publishing there? (nothing written to {path})")
        rec.stats.bad_messages = sub.bad_messages
        return rec.close()
    except NoTelemetryError:
        rec.abandon()
        raise
    except OSError as exc:
        rec.abandon()
        kept = (f"{path} holds the {rec.saved_samples} samples up to the last flush and stays readable"
                if rec.saved_samples else f"nothing was written to {path}")
        raise OSError(exc.errno, f"{exc.strerror or exc} while recording; {kept}") from exc
    except BaseException:  # Ctrl-C: keep what arrived
        rec.stats.bad_messages = sub.bad_messages
        if rec.received:
            rec.close()
        else:
            rec.abandon()
        raise


# --- reading -----------------------------------------------------------------------------------
@dataclass
class Recording:
    """A recording read back: messages per channel in file order, metadata, attachments. `complete`:
    the recorder finished cleanly (its `itbot.summary` is in the file); `indexed`: the file has an MCAP
    summary (index, statistics); `truncated`: it ends inside a record (a cut file from an older recorder
    or another writer: the tail after the last flush is lost, everything before is here)."""

    path: str
    samples: list[dict[str, Any]] = field(default_factory=list)
    status: list[dict[str, Any]] = field(default_factory=list)
    gaps: list[dict[str, Any]] = field(default_factory=list)
    log_times: list[int] = field(default_factory=list)  # of the state samples, ns
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    complete: bool = False
    indexed: bool = False
    truncated: bool = False
    error: str | None = None

    def keys(self) -> list[str]:
        """State keys in protocol order, then any others in order of first appearance."""
        known = [f.key for f in STATE_FIELDS]
        seen: dict[str, None] = {}
        for s in self.samples:
            for k in s:
                seen.setdefault(k, None)
        return [k for k in known if k in seen] + [k for k in seen if k not in known]

    def series(self, key: str, samples: Iterable[dict[str, Any]] | None = None) -> Any:
        """numpy float array of one key over the samples ((n,) or (n, width)); null -> NaN."""
        import numpy as np

        rows = [s.get(key) for s in (self.samples if samples is None else samples)]
        return np.array([[np.nan if v is None else v for v in r] if isinstance(r, list)
                         else (np.nan if r is None else r) for r in rows], dtype=float)


class _Scan:
    """Every record of an MCAP file in file order, read linearly up to its first footer or to the first
    unreadable byte (a torn tail raises anything from EndOfFile to a decompression error: `error`)."""

    def __init__(self, path: str | Path) -> None:
        self.path = path
        self.error: str | None = None

    def __iter__(self) -> Iterable[Any]:
        with open(self.path, "rb") as f:
            try:
                yield from StreamReader(f).records
            except Exception as exc:  # noqa: BLE001 - whatever the torn bytes make the parser raise
                self.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP written by `McapRecorder` (or any MCAP with these topics), also a cut one."""
    rec = Recording(str(path))
    channels: dict[int, str] = {}
    targets = {STATE_TOPIC: rec.samples, STATUS_TOPIC: rec.status, GAPS_TOPIC: rec.gaps}
    scan = _Scan(path)
    for r in scan:
        if isinstance(r, Channel):
            channels[r.id] = r.topic
        elif isinstance(r, Message):
            topic = channels.get(r.channel_id)
            if topic in targets:
                targets[topic].append(json.loads(r.data))
                if topic == STATE_TOPIC:
                    rec.log_times.append(r.log_time)
        elif isinstance(r, Metadata):
            rec.metadata[r.name] = dict(r.metadata)
        elif isinstance(r, Attachment):
            rec.attachments[r.name] = r.data
        elif isinstance(r, Footer):
            rec.indexed = r.summary_start != 0
    rec.truncated, rec.error = scan.error is not None, scan.error
    rec.complete = "itbot.summary" in rec.metadata and not rec.truncated
    return rec


@dataclass
class RecoverStats:
    """What `recover` copied; `cut` is the reason the input ended early (None: it ended cleanly)."""

    source: str
    out: str
    messages: dict[str, int] = field(default_factory=dict)  # per topic
    metadata: int = 0
    attachments: int = 0
    orphans: int = 0  # messages of a channel never declared (skipped)
    cut: str | None = None
    was_indexed: bool = False
    bytes: int = 0

    def to_json(self) -> dict[str, Any]:
        return {"source": self.source, "out": self.out, "messages": self.messages,
                "metadata": self.metadata, "attachments": self.attachments, "orphans": self.orphans,
                "cut": self.cut, "was_indexed": self.was_indexed, "bytes": self.bytes}


RECOVER_COMMIT_EVERY = 20_000  # messages between commits: bounds the memory a long file needs


def recover(source: str | Path, out: str | Path, *, compress: bool = True) -> RecoverStats:
    """Copy every readable record of `source` (a recording cut by a crash, or any MCAP) into a new,
    indexed MCAP `out`: schemas, channels, messages with their times and sequence numbers, metadata and
    attachments, then a summary with statistics, which viewers that insist on an index need. `out` is
    created atomically (nothing there until the first commit) and must differ from `source`."""
    source, out = Path(source), Path(out)
    if out.exists() and source.resolve() == out.resolve():
        raise ValueError(f"{out}: the output must be another file than the input")
    stats = RecoverStats(str(source), str(out))
    sink = AlwaysValidFile(out)
    writer = Writer(sink, compression=CompressionType.ZSTD if compress else CompressionType.NONE)
    writer.start(profile="", library="itbot-rt hmi recover")
    schemas: dict[int, int] = {}
    channels: dict[int, tuple[int, str]] = {}
    scan = _Scan(source)
    try:
        for r in scan:
            if isinstance(r, Schema) and r.id not in schemas:
                schemas[r.id] = writer.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel) and r.id not in channels:
                cid = writer.register_channel(r.topic, r.message_encoding, schemas.get(r.schema_id, 0),
                                              dict(r.metadata))
                channels[r.id] = (cid, r.topic)
            elif isinstance(r, Message):
                if r.channel_id not in channels:
                    stats.orphans += 1
                    continue
                cid, topic = channels[r.channel_id]
                writer.add_message(cid, r.log_time, r.data, r.publish_time, sequence=r.sequence)
                stats.messages[topic] = stats.messages.get(topic, 0) + 1
                if sum(stats.messages.values()) % RECOVER_COMMIT_EVERY == 0:
                    writer.flush()
            elif isinstance(r, Metadata):
                writer.add_metadata(r.name, dict(r.metadata))
                stats.metadata += 1
            elif isinstance(r, Attachment):
                writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
                stats.attachments += 1
            elif isinstance(r, Footer):
                stats.was_indexed = r.summary_start != 0
        stats.cut = scan.error
        if not channels and scan.error is not None:
            raise ValueError(f"{source}: not a readable MCAP file ({scan.error})")
        writer.finish()
        sink.finish()
    finally:
        sink.close()
    stats.bytes = out.stat().st_size
    return stats


def check_continuity(rec: Recording) -> dict[str, Any]:
    """seq coverage of the state samples: first, last, count, and what is missing in between."""
    seqs = [s["seq"] for s in rec.samples]
    if not seqs:
        return {"samples": 0, "first_seq": None, "last_seq": None, "missing": 0, "gaps": 0, "backwards": 0}
    missing = gaps = backwards = 0
    for a, b in zip(seqs, seqs[1:], strict=False):
        if b <= a:
            backwards += 1
        elif b > a + 1:
            gaps += 1
            missing += b - a - 1
    return {"samples": len(seqs), "first_seq": seqs[0], "last_seq": seqs[-1], "missing": missing,
            "gaps": gaps, "backwards": backwards}


_UNIT_SUFFIX = {"rad": "rad", "rad/s": "rad_per_s", "rad/s^2": "rad_per_s2", "N*m": "Nm", "A": "A",
                "N": "N", "m": "m", "us": "us", "s": "s", "-": ""}
_CARTESIAN_UNITS = frozenset({"m", "N"})  # vectors in the base frame (x, y); the others are per joint


def csv_columns(key: str, width: int) -> list[str]:
    """Column names of one state key: unit in the name, joints as j1/j2 and Cartesian axes as x/y
    (protocol order: joint 1, joint 2 or x, y); keys the protocol does not know get _1, _2."""
    spec = next((f for f in STATE_FIELDS if f.key == key), None)
    unit = _UNIT_SUFFIX.get(spec.unit, "") if spec else ""
    suffix = f"_{unit}" if unit and not key.endswith(f"_{unit}") else ""
    if not width:
        return [f"{key}{suffix}"]
    axes = ("x", "y") if spec and spec.unit in _CARTESIAN_UNITS else ("j1", "j2") if spec else None
    return [f"{key}_{axes[i] if axes and i < 2 else i + 1}{suffix}" for i in range(width)]


def export_csv(rec: Recording, out: str | Path,
               fault_names: Sequence[str] | None = None) -> tuple[int, list[str]]:
    """The state samples as CSV: one column per scalar and per vector component, the unit in each name
    (`t_s`, `q_j1_rad`, `x_ref_y_m`, `tau_j2_Nm`), `mode_name` after `mode` and, given the daemon's
    fault names indexed by code, `fault_name` after `fault`; null (non-finite) as NaN, which MATLAB,
    pandas and spreadsheets read. Returns (rows, header)."""
    keys = rec.keys()
    widths = {}
    for k in keys:
        first = next((s[k] for s in rec.samples if k in s and s[k] is not None), None)
        widths[k] = len(first) if isinstance(first, list) else 0
    names = {"mode": lambda c: MODE_NAMES.get(c, "")}
    if fault_names is not None:
        names["fault"] = lambda c: fault_names[c] if isinstance(c, int) and 0 <= c < len(fault_names) else ""
    header: list[str] = []
    for k in keys:
        header += csv_columns(k, widths[k]) + ([f"{k}_name"] if k in names else [])

    def cell(v: Any) -> Any:
        return "NaN" if v is None else (repr(v) if isinstance(v, float) else v)

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for s in rec.samples:
            row = []
            for k in keys:
                v = s.get(k)
                if widths[k]:
                    vec = v if isinstance(v, list) else []
                    row.extend(cell(vec[i]) if i < len(vec) else "NaN" for i in range(widths[k]))
                elif isinstance(v, (list, dict)):
                    row.append(json.dumps(v))
                else:
                    row.append(cell(v))
                if k in names:
                    row.append(names[k](v))
            w.writerow(row)
    return len(rec.samples), header
