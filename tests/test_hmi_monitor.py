"""The monitor in a pseudo-terminal (stdlib pty, 80x24): renders mode and values, 'q' quits and
restores the terminal, the e-stop key sends estop even with the telemetry stream down."""

from __future__ import annotations

import fcntl
import math
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time

import pytest
from test_hmi_client import FakeDaemon

from hmi.monitor import MonitorView, render
from wire import state as S

CSI = re.compile(r"\x1b\[([?0-9;]*)([@-~])")


class Screen:
    """Just enough of a VT100 (and of xterm, for the colour test) to know what is on the screen:
    curses redraws only what changed, so the raw byte stream does not hold the screen's text."""

    def __init__(self, rows: int = 24, cols: int = 80) -> None:
        self.h, self.w = rows, cols
        self.cells = [[" "] * cols for _ in range(rows)]
        self.y = self.x = 0

    def feed(self, text: str) -> None:
        i = 0
        self.last = getattr(self, "last", " ")
        while i < len(text):
            ch = text[i]
            m = CSI.match(text, i) if ch == "\x1b" else None
            if m:
                self._csi(m.group(1), m.group(2))
                i = m.end()
                continue
            if ch == "\x1b":  # ESC ( B and friends: charset selection, keypad modes, save/restore
                i += 3 if text[i + 1:i + 2] in ("(", ")") else 2
                continue
            if ch == "\r":
                self.x = 0
            elif ch == "\n":
                self.y = min(self.y + 1, self.h - 1)
            elif ch == "\b":
                self.x = max(0, self.x - 1)
            elif ch >= " ":
                if self.x >= self.w:
                    self.x, self.y = 0, min(self.y + 1, self.h - 1)
                self.cells[self.y][self.x] = ch
                self.x += 1
                self.last = ch
            i += 1

    def _csi(self, params: str, final: str) -> None:
        if params.startswith("?"):
            return  # private modes (cursor visibility, keypad)
        n = [int(p) if p else 0 for p in params.split(";")] if params else []
        first = n[0] if n else 0
        if final in "Hf":
            self.y = min(self.h - 1, max(1, first) - 1)
            self.x = min(self.w - 1, max(1, n[1] if len(n) > 1 else 1) - 1)
        elif final in "ABCD":
            step = max(1, first)
            dy, dx = {"A": (-step, 0), "B": (step, 0), "C": (0, step), "D": (0, -step)}[final]
            self.y = min(self.h - 1, max(0, self.y + dy))
            self.x = min(self.w - 1, max(0, self.x + dx))
        elif final == "G":  # xterm's cursor column / row absolute, erase and repeat characters
            self.x = min(self.w - 1, max(1, first) - 1)
        elif final == "d":
            self.y = min(self.h - 1, max(1, first) - 1)
        elif final == "X":
            end = min(self.w, self.x + max(1, first))
            self.cells[self.y][self.x:end] = [" "] * (end - self.x)
        elif final == "b":
            self.feed(self.last * max(1, first))
        elif final == "K":
            lo, hi = {0: (self.x, self.w), 1: (0, self.x + 1), 2: (0, self.w)}[first]
            self.cells[self.y][lo:hi] = [" "] * (hi - lo)
        elif final == "J":
            rows = {0: range(self.y + 1, self.h), 1: range(0, self.y), 2: range(self.h)}[first]
            if first == 0:
                self._csi("0", "K")
            for r in rows:
                self.cells[r] = [" "] * self.w

    def text(self) -> str:
        return "\n".join("".join(r) for r in self.cells)


def _controlling_tty() -> None:
    """In the child: a new session whose controlling terminal is the pty, so Ctrl-C is SIGINT."""
    os.setsid()
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


class PtyMonitor:
    """`itbot hmi monitor` on the slave side of a pty of 80x24 (TERM=vt100)."""

    def __init__(self, endpoint: str, telemetry_endpoint: str, *extra: str, term: str = "vt100") -> None:
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
        self.tty_before = termios.tcgetattr(slave)
        env = {**os.environ, "TERM": term, "LINES": "24", "COLUMNS": "80"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "itbot", "hmi", "--endpoint", endpoint, "--telemetry-endpoint",
             telemetry_endpoint, "monitor", "--rate", "20", *extra],
            stdin=slave, stdout=slave, stderr=slave, env=env, preexec_fn=_controlling_tty)
        self.slave = slave
        self.screen = Screen()
        self.raw = ""

    def read(self, timeout: float = 0.1) -> None:
        while select.select([self.master], [], [], timeout)[0]:
            try:
                chunk = os.read(self.master, 65536).decode(errors="replace")
            except OSError:  # the child closed the pty
                return
            if not chunk:
                return
            self.raw += chunk
            self.screen.feed(chunk)
            timeout = 0.0

    def pump(self, seconds: float) -> None:
        """Keep reading (and emulating) for `seconds`."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.read(0.05)

    def wait_for(self, needle: str, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while needle not in self.screen.text():
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.read(0.2)
                raise AssertionError(f"{needle!r} never shown; screen:\n{self.screen.text()}")
            self.read(0.1)

    def key(self, k: str) -> None:
        os.write(self.master, k.encode())

    def close(self) -> int:
        try:
            deadline = time.monotonic() + 10
            while self.proc.poll() is None and time.monotonic() < deadline:
                self.read(0.1)  # keep draining: a full pty would block the child
            rc = self.proc.wait(0.1)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(5)
            self.read(0.1)
            self.tty_after = termios.tcgetattr(self.slave)
            os.close(self.slave)
            os.close(self.master)
        return rc


@pytest.fixture
def fake():
    d = FakeDaemon()
    yield d
    d.close()


def test_monitor_renders_mode_values_and_quits_on_q(fake):
    fake.mode = S.MODE_ENABLED
    mon = PtyMonitor(fake.endpoint, fake.telemetry_endpoint)
    try:
        mon.wait_for("MODE ENABLED")
        mon.wait_for("refresh")
        for label in ("ref deg", "err mm", "tau N m", "E-STOP", "gaps 0", "late_max_us 12.5"):
            mon.wait_for(label)
        mon.wait_for(f"{math.degrees(fake.q[0] - 0.001):.3f}")  # joint 1 actual angle in degrees
        mon.pump(1.5)  # let it refresh for a while
        mon.key("q")
    finally:
        rc = mon.close()
    assert rc == 0
    assert "estop" not in fake.cmds()
    lflag = termios.ICANON | termios.ECHO
    assert mon.tty_after[3] & lflag == mon.tty_before[3] & lflag == lflag  # terminal restored
    m = re.search(r"monitor: (\d+) frames in ([\d.]+) s \(([\d.]+) Hz\)", mon.raw)
    assert m and int(m.group(1)) >= 5 and float(m.group(3)) <= 21.0, mon.raw[-500:]  # never above --rate
    print(m.group(0))


def test_estop_key_works_with_the_telemetry_stream_down():
    fake = FakeDaemon(telemetry=False, task_duration=600)
    fake.mode, fake.task_t0 = S.MODE_RUNNING, time.monotonic()
    mon = PtyMonitor(fake.endpoint, fake.telemetry_endpoint)
    try:
        mon.wait_for("TELEMETRY DOWN")
        mon.wait_for("MODE RUNNING")  # from the `status` command instead
        mon.key(" ")
        mon.wait_for("E-STOP SENT AND ACKNOWLEDGED")
        assert fake.mode == S.MODE_ESTOP and fake.cmds().count("estop") == 1
        mon.key("\x03")  # Ctrl-C quits cleanly too
    finally:
        rc = mon.close()
        fake.close()
    assert rc == 0
    assert next(r for r in fake.requests if r.cmd == "estop").args == {"reason": "monitor key"}


def test_render_fits_80x24_and_shows_errors_in_deg_and_mm():
    sample = {"t": 1.0, "seq": 1000, "mode": S.MODE_FAULT, "q": [0.1, 0.2],
              "q_ref": [0.1 + math.radians(0.25), 0.2], "tau": [1.5, -0.25], "x": [0.3, 0.25],
              "x_ref": [0.302, 0.25], "force": [3.0, 0.0], "fault": 3}
    status = {"mode": "FAULT", "faults": ["TRACKING"]}
    view = MonitorView("tcp://127.0.0.1:5555", sample=sample, status=status, telemetry_age=0.05, gaps=2,
                       missing=7)
    lines = render(view)
    text = "\n".join(t for t, _ in lines)
    assert len(lines) <= 24 and all(len(t) <= 80 for t, _ in lines)
    assert "MODE FAULT" in text and "TRACKING" in text and "gaps 2 (7 samples lost here)" in text
    assert "     0.250" in next(t for t, _ in lines if t.startswith("1 "))  # joint 1 error, degrees
    assert "     2.000" in next(t for t, _ in lines if t.startswith("x "))  # x error, mm
    assert lines[1][1] == "alarm" and lines[-1][0] == ""
    assert render(MonitorView("x"), width=20)  # a tiny terminal clips, never crashes


def test_render_says_what_is_happening_and_the_command_that_gets_out_of_it():
    """The daemon's notices (rtd.guidance, as `status` carries them): an IDLE arm outside its soft
    limits, and a recovery in progress."""
    from rtd.guidance import notices

    outside = {"mode": "IDLE", "brake": {"state": "engaged"}, "estimator_ready": True,
               "arm": {"q": [1.75, 1.0], "x": [0.1, 0.2], "inside_workspace": True,
                       "outside": [{"joint": 1, "value": 1.75, "limit": 1.5335}]}}
    status = {**outside, "notices": notices(outside, " --endpoint tcp://10.0.0.2:5555", True)}
    lines = render(MonitorView("x", status=status), width=100)
    now = next(t for t, _ in lines if t.startswith("now:"))
    i = next(k for k, (t, _) in enumerate(lines) if t.startswith("next:"))
    fix = " ".join(t.strip() for t, _ in lines[i:i + 2])  # wrapped onto two lines, never cut
    assert "joint 1 at +1.7500 rad, beyond its soft limit +1.5335 rad: enable is refused" in now
    assert fix == ("next: itbot hmi enable --recovery --endpoint tcp://10.0.0.2:5555, then itbot hmi home "
                   "--endpoint tcp://10.0.0.2:5555 (simulation: itbot hmi reset --pose rest --endpoint "
                   "tcp://10.0.0.2:5555)") and lines[i][1] == "warn"
    recovering = {**outside, "mode": "ENABLED", "recovery": {"active": True}}
    view = MonitorView("x", status={**recovering, "notices": notices(recovering)})
    text = "\n".join(t for t, _ in render(view, width=100))
    assert "recovery mode, motion back only" in text and "next: itbot hmi home" in text


def test_render_says_when_a_fault_holds_the_arm_with_torque_on():
    fault = {"code": "HEARTBEAT_LOST", "message": "HEARTBEAT_LOST: no heartbeat for 0.501 s", "holding": True}
    status = {"mode": "FAULT", "faults": ["HEARTBEAT_LOST"], "fault": fault}
    def text(status):
        return "\n".join(t for t, _ in render(MonitorView("x", status=status), width=100))

    held = text(status)
    assert "fault: HEARTBEAT_LOST: no heartbeat for 0.501 s [HOLDING, torque on]" in held
    dropped = text({**status, "fault": {**fault, "holding": False}})
    assert "HEARTBEAT_LOST: no heartbeat" in dropped and "HOLDING" not in dropped


def test_render_shows_task_progress_a_mode_colour_and_the_exact_reset_command():
    running = {"mode": "RUNNING", "task": "simple", "task_progress": [1650, 4600], "controller": "fbc_dfk"}
    lines = render(MonitorView("tcp://10.0.0.5:6000", status=running))
    assert "task simple  36 %" in lines[1][0] and lines[0][1] == "running"
    reset = "itbot hmi reset --endpoint tcp://10.0.0.5:6000"
    estopped = MonitorView("tcp://10.0.0.5:6000", status={"mode": "ESTOP", "faults": []}, reset_command=reset)
    lines = render(estopped)
    assert lines[0][1] == "estop" and "MODE ESTOP" in lines[0][0]
    assert lines[2] == ("fault: E-STOP active, torque off", "alarm")
    assert lines[3] == (f"to clear: {reset}", "alarm")  # whole, at 80 columns
    assert len(lines) <= 24 and all(len(t) <= 80 for t, _ in lines)
    assert render(MonitorView("x", status={"mode": "FAULT"}))[0][1] == "fault"


def test_estop_in_a_colour_terminal_is_red_and_names_the_endpoint(fake):
    fake.mode = S.MODE_ENABLED
    mon = PtyMonitor(fake.endpoint, fake.telemetry_endpoint, term="xterm-256color")
    try:
        mon.wait_for("MODE ENABLED")
        before = len(mon.raw)
        mon.key("e")
        mon.wait_for("E-STOP SENT AND ACKNOWLEDGED")
        mon.wait_for(f"to clear: itbot hmi reset --endpoint {fake.endpoint}")  # the exact command
        mon.wait_for("MODE ESTOP")
        mon.key("q")
    finally:
        rc = mon.close()
    assert rc == 0 and fake.mode == S.MODE_ESTOP
    assert re.search(r"\x1b\[[0-9;]*41m", mon.raw[before:]), "no red background after the e-stop"


def test_the_reset_hint_repeats_the_monitors_endpoint_and_keys():
    import argparse

    from itbot.commands.hmi import _command_line

    plain = argparse.Namespace(endpoint="tcp://127.0.0.1:6001", server_key=None, client_key=None)
    assert _command_line(plain, "reset") == "itbot hmi reset --endpoint tcp://127.0.0.1:6001"
    curve = argparse.Namespace(endpoint="tcp://robot:5555", server_key="keys/server.key",
                               client_key="my keys/hmi.key_secret")
    assert _command_line(curve, "reset") == ("itbot hmi reset --endpoint tcp://robot:5555 --server-key "
                                             "keys/server.key --client-key 'my keys/hmi.key_secret'")
