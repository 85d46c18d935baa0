"""`itbot hmi monitor`: live terminal view of the robot, with the e-stop one key away.

Stdlib curses only (works over SSH, no mouse, fits 80x24). The e-stop goes over the command socket,
not the telemetry stream, so it works when telemetry is down; when no telemetry arrives the view
says so and falls back to polling `status` once a second to keep showing the mode. Drawing is split
from data: `render()` turns a `MonitorView` into lines (tested without a terminal), `run_monitor()`
owns the terminal and the sockets, waiting on keyboard and telemetry at once so a key acts at once.
"""

from __future__ import annotations

import curses
import math
import sys
import textwrap
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import zmq

from hmi import units
from hmi.client import Client, DaemonError
from hmi.telemetry import TelemetrySubscriber
from wire.state import MODE_ESTOP, MODE_FAULT, MODE_NAMES

STALE_AFTER = 1.0  # s without telemetry before the view says so and polls `status` instead
STATUS_POLL_PERIOD = 1.0  # s between `status` requests while telemetry is stale
STATUS_POLL_TIMEOUT = 0.3  # s; short, so a dead daemon cannot freeze the view
KEYS_HELP = "[SPACE]/[e] E-STOP   [s] stop task   [q] quit"
MAX_LINES = 22  # of a frame: fits 24 rows with a margin
# the title line's style by mode; colours where the terminal has them (_styles), else reverse video
MODE_STYLES = {"ESTOP": "estop", "FAULT": "fault", "RUNNING": "running", "ENABLED": "enabled"}


@dataclass
class MonitorView:
    """Everything one frame shows."""

    endpoint: str
    sample: dict[str, Any] | None = None
    status: dict[str, Any] | None = None
    status_source: str = "telemetry"
    telemetry_age: float = math.inf  # s since the last telemetry message
    sample_rate: float = 0.0  # samples/s over the last second
    gaps: int = 0
    missing: int = 0
    frame_rate: float = 0.0
    feedback: str = ""
    alarm: bool = False  # feedback is an e-stop problem: shown in reverse video
    reset_command: str = "itbot hmi reset"  # the exact command, with this monitor's endpoint and keys


def _num(v: Any, scale: float = 1.0, width: int = 10, digits: int = 3) -> str:
    """A number right-aligned in `width`, or "--" when it is missing or not finite."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return f"{'--':>{width}}"
    return f"{v * scale:{width}.{digits}f}"


def _pair(sample: dict[str, Any] | None, key: str) -> list[Any]:
    v = (sample or {}).get(key)
    return v if isinstance(v, list) and len(v) == 2 else [None, None]


def _diff(a: Any, b: Any) -> float | None:
    ok = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (a, b))
    return a - b if ok else None


def _mode_name(view: MonitorView) -> str:
    if view.sample is not None and view.telemetry_age <= STALE_AFTER:
        return MODE_NAMES.get(view.sample.get("mode"), f"mode {view.sample.get('mode')}")
    if view.status is not None:
        return str(view.status.get("mode", "?"))
    return "UNKNOWN"


def _loop_text(loop: Any) -> str:
    """The daemon's loop statistics as `key value` pairs (scalars only, in the daemon's order)."""
    if not isinstance(loop, dict):
        return "no loop statistics yet"
    parts = []
    for k, v in loop.items():
        if isinstance(v, float):
            parts.append(f"{k} {v:.4g}")
        elif isinstance(v, (int, str)) and not isinstance(v, bool):
            parts.append(f"{k} {v}")
    return "  ".join(parts) or "no scalar loop statistics"


def _split(text: str, width: int, rows: int = 2) -> list[str]:
    """`text` cut into at most `rows` lines of `width` (one empty line for no text): a command line
    must be shown whole, not clipped at the terminal's edge."""
    return [text[k:k + width] for k in range(0, max(1, len(text)), width)][:rows]


def _wrap(prefix: str, text: str, width: int, rows: int) -> list[str]:
    out, line = [], prefix
    for word in text.split("  "):
        if len(line) + len(word) + 2 > width and line.strip():
            out.append(line)
            line = " " * len(prefix)
        line += word + "  "
    out.append(line)
    return [s.rstrip() for s in out[:rows]]


def _progress(status: dict[str, Any]) -> str:
    """" 36 %" of the running task (status `task_progress`: reference samples done, total), or ""."""
    p = status.get("task_progress")
    if not (status.get("task") and isinstance(p, list) and len(p) == 2 and p[1]):
        return ""
    return f" {100 * p[0] / p[1]:3.0f} %"


def render(view: MonitorView, width: int = 80) -> list[tuple[str, str]]:
    """The frame as (text, style) lines, style "title", "alarm", "warn", a mode's (MODE_STYLES) or "";
    at most MAX_LINES lines, laid out for at least 40 columns (a narrower terminal clips them)."""
    width = max(width, 40)
    s, st = view.sample, view.status or {}
    mode = _mode_name(view)
    task = st.get("task") or "-"
    faults = st.get("faults") or []
    fault_code = (s or {}).get("fault", 0)
    lines: list[tuple[str, str]] = []
    head = f"iTbot monitor  {view.endpoint}"
    lines.append((f"{head:<{width - 26}}{'MODE ' + mode:>26}"[:width], MODE_STYLES.get(mode, "title")))
    stopped = mode in (MODE_NAMES[MODE_FAULT], MODE_NAMES[MODE_ESTOP])
    fault_text = ", ".join(map(str, faults)) if faults else (f"code {fault_code}" if fault_code else "none")
    task_line = f"task {task}{_progress(st)}  controller {st.get('controller', '-')}  faults {fault_text}"
    lines.append((task_line[:width], "alarm" if stopped else ""))
    fault = st.get("fault") if isinstance(st.get("fault"), dict) else {}
    detail = fault.get("message")
    if detail and fault.get("holding"):
        detail += " [STOPPING, then brakes]" if fault.get("category") == 1 else " [HOLDING, torque on]"
    if mode == MODE_NAMES[MODE_ESTOP] and not detail:
        detail = "E-STOP active, torque off"
    lines.append(((f"fault: {detail}" if detail else "-" * width)[:width], "alarm" if detail else ""))
    notice = (st.get("notices") or [None])[0]  # what is happening, and the command out of it
    if isinstance(notice, dict):
        style = {"alarm": "alarm", "warn": "warn"}.get(notice.get("level"), "")
        lines.append((f"now:  {notice.get('what', '')}"[:width], style))
        fix = textwrap.wrap(f"next: {notice.get('fix', '')}", width, subsequent_indent="      ")
        lines.extend((text, style) for text in fix[:2])  # the command must be readable in full
    elif stopped:
        hint = f"to clear: {view.reset_command}"
        lines.extend((text, "alarm") for text in _split(hint, width))
    deg, mm = units.JOINT_ANGLE, units.POSITION
    lines.append((f"{'joint':<8}{'ref ' + deg.unit:>10}{'actual':>10}{'err ' + deg.unit:>10}"
                  f"{'tau ' + units.TORQUE.unit:>10}{'i_ref A':>10}{'i_meas A':>10}", "title"))
    q, q_ref, tau = _pair(s, "q"), _pair(s, "q_ref"), _pair(s, "tau")
    i_ref, i_meas = _pair(s, "i_ref"), _pair(s, "i_meas")
    for j in range(2):
        row = (f"{j + 1:<8}{_num(q_ref[j], deg.scale)}{_num(q[j], deg.scale)}"
               f"{_num(_diff(q_ref[j], q[j]), deg.scale)}{_num(tau[j])}{_num(i_ref[j])}{_num(i_meas[j])}")
        lines.append((row, ""))
    lines.append((f"{'axis':<8}{'ref ' + mm.unit:>10}{'actual':>10}{'err ' + mm.unit:>10}"
                  f"{'force ' + units.FORCE.unit:>10}", "title"))
    x, x_ref, force = _pair(s, "x"), _pair(s, "x_ref"), _pair(s, "force")
    err = [_diff(x_ref[i], x[i]) for i in range(2)]
    for i, name in enumerate(units.AXES):
        row = (f"{name:<8}{_num(x_ref[i], mm.scale)}{_num(x[i], mm.scale)}{_num(err[i], mm.scale)}"
               f"{_num(force[i])}")
        lines.append((row, ""))
    norm = math.hypot(*err) if None not in err else None
    lines.append((f"{'|e|':<8}{'':>20}{_num(norm, mm.scale)}", ""))
    lines.append(("-" * width, ""))
    feedback = _split(view.feedback, width)
    loop_rows = max(1, min(3, MAX_LINES - len(lines) - 4 - len(feedback)))  # 4: telemetry to keys
    lines.extend((text, "") for text in _wrap("loop   ", _loop_text(st.get("loop")), width, loop_rows))
    tele = st.get("telemetry") if isinstance(st.get("telemetry"), dict) else {}
    if view.telemetry_age > STALE_AFTER:
        age = "never" if math.isinf(view.telemetry_age) else f"{view.telemetry_age:.1f} s ago"
        text = f"TELEMETRY DOWN: last message {age}; mode from `status` ({view.status_source})"
        lines.append((text[:width], "warn"))
    else:
        lines.append((f"telemetry  t {_num((s or {}).get('t'), 1, 0)} s  seq {(s or {}).get('seq', '-')}"
                      f"  {view.sample_rate:.0f} samples/s"[:width], ""))
    lines.append((f"gaps {view.gaps} ({view.missing} samples lost here)  publisher dropped "
                  f"{tele.get('dropped_samples', '-')} overrun {tele.get('overrun_samples', '-')}"[:width],
                  "warn" if view.gaps else ""))
    lines.append(("-" * width, ""))
    lines.append((f"{KEYS_HELP:<{width - 16}}{f'refresh {view.frame_rate:4.1f} Hz':>16}"[:width], "title"))
    lines.extend((text, "alarm" if view.alarm else "") for text in feedback)
    return lines


class _Rate:
    """Events per second over the last `window` seconds."""

    def __init__(self, window: float = 1.0) -> None:
        self.window = window
        self.events: deque[tuple[float, int]] = deque()

    def add(self, now: float, n: int = 1) -> None:
        self.events.append((now, n))

    def rate(self, now: float) -> float:
        while self.events and self.events[0][0] < now - self.window:
            self.events.popleft()
        return sum(n for _, n in self.events) / self.window


@dataclass
class MonitorStats:
    """What a monitor session did (printed after the terminal is restored)."""

    frames: int = 0
    seconds: float = 0.0
    estops: int = 0
    samples: int = 0
    keys: list[str] = field(default_factory=list)

    @property
    def refresh_hz(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def _paint(scr: Any, lines: list[tuple[str, str]], styles: dict[str, int]) -> None:
    height, width = scr.getmaxyx()
    scr.erase()
    for row, (text, style) in enumerate(lines[:height]):
        try:
            scr.addnstr(row, 0, text, width - 1, styles.get(style, 0))  # never the last column
        except curses.error:  # writing the bottom-right cell raises; the text is there
            pass
    scr.refresh()


def _handle_key(key: str, client: Client, view: MonitorView, stats: MonitorStats) -> bool:
    """Act on one key; False means quit."""
    if key in (" ", "e", "E"):
        stats.estops += 1
        try:
            client.estop("monitor key")
            view.feedback = f"E-STOP SENT AND ACKNOWLEDGED; clear it with: {view.reset_command}"
            view.alarm = True
        except DaemonError as exc:
            view.feedback = f"E-STOP NOT CONFIRMED ({exc.code}): USE THE HARDWARE E-STOP. {exc.message}"
            view.alarm = True
    elif key in ("s", "S"):
        try:
            view.feedback, view.alarm = f"stop: mode {client.stop().get('mode')}", False
        except DaemonError as exc:
            view.feedback, view.alarm = f"stop refused: {exc}", False
    elif key in ("q", "Q", "\x03"):  # Ctrl-C arrives as a byte when the terminal is raw
        return False
    return True


def _styles() -> dict[str, int]:
    """Curses attributes per line style: ESTOP white on red, FAULT black on yellow, RUNNING green,
    ENABLED cyan where the terminal has colours; reverse video for ESTOP and FAULT where it has not."""
    bold, alarm = curses.A_BOLD, curses.A_REVERSE | curses.A_BOLD
    styles = {"title": bold, "alarm": alarm, "warn": bold, "estop": alarm, "fault": alarm,
              "running": bold, "enabled": bold}
    if not curses.has_colors():
        return styles
    curses.start_color()
    background = -1
    try:
        curses.use_default_colors()
    except curses.error:
        background = curses.COLOR_BLACK
    pairs = {"estop": (curses.COLOR_WHITE, curses.COLOR_RED),
             "fault": (curses.COLOR_BLACK, curses.COLOR_YELLOW),
             "running": (curses.COLOR_GREEN, background), "enabled": (curses.COLOR_CYAN, background)}
    for number, (style, (fg, bg)) in enumerate(pairs.items(), 1):
        curses.init_pair(number, fg, bg)
        styles[style] = curses.color_pair(number) | bold
    return styles


def _session(scr: Any, client: Client, sub: TelemetrySubscriber, rate: float, duration: float | None,
             stats: MonitorStats, reset_command: str) -> None:
    curses.noecho()
    curses.cbreak()
    scr.nodelay(True)
    try:
        curses.curs_set(0)
    except curses.error:
        pass
    styles = _styles()
    view = MonitorView(client.endpoint, reset_command=reset_command)
    poller = zmq.Poller()
    poller.register(sub.socket, zmq.POLLIN)
    poller.register(sys.stdin.fileno(), zmq.POLLIN)
    samples, frames = _Rate(), _Rate()
    start = time.monotonic()
    next_frame, next_status_poll = start, start
    while True:
        now = time.monotonic()
        if duration is not None and now - start >= duration:
            break
        for _ in range(1000):  # drain, bounded so a flood cannot starve the keyboard
            msg = sub.recv(0)
            if msg is None:
                break
            samples.add(now, len(msg.samples))
            stats.samples += len(msg.samples)
            if msg.status is not None:
                view.status, view.status_source = msg.status, "telemetry"
        view.sample = sub.last_sample
        view.telemetry_age = now - sub.last_recv
        if view.telemetry_age > STALE_AFTER and now >= next_status_poll:
            next_status_poll = now + STATUS_POLL_PERIOD
            try:
                view.status = client.call("status", timeout=STATUS_POLL_TIMEOUT)
                view.status_source = "command"
            except DaemonError as exc:
                view.status_source = f"no reply: {exc.code}"
        while (ch := scr.getch()) != -1:
            if ch == curses.KEY_RESIZE:
                continue
            key = chr(ch) if 0 <= ch < 256 else ""
            stats.keys.append(key)
            if not _handle_key(key, client, view, stats):
                return
        now = time.monotonic()
        if now >= next_frame:
            view.gaps, view.missing = sub.tracker.gaps, sub.tracker.missing
            view.sample_rate, view.frame_rate = samples.rate(now), frames.rate(now)
            _paint(scr, render(view, min(scr.getmaxyx()[1] - 1, 100)), styles)  # last column: see _paint
            frames.add(now)
            stats.frames += 1
            next_frame = max(next_frame + 1.0 / rate, now)
        poller.poll(max(0, int((next_frame - time.monotonic()) * 1000)))


def run_monitor(client: Client, sub: TelemetrySubscriber, rate: float = 15.0,
                duration: float | None = None, reset_command: str = "itbot hmi reset") -> MonitorStats:
    """Run the monitor in this terminal until 'q', Ctrl-C or `duration` seconds; the terminal is
    restored in every case (curses.wrapper). `reset_command` is shown after an e-stop or a fault:
    the exact command line that reaches this daemon."""
    stats = MonitorStats()
    start = time.monotonic()
    try:
        curses.wrapper(_session, client, sub, rate, duration, stats, reset_command)
    except KeyboardInterrupt:
        pass
    stats.seconds = time.monotonic() - start
    return stats

