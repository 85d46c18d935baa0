"""Measurement: the Foxglove bridge at 1 kHz beside the RT loop, with and without it, in one run.

`python -m itbot.foxglove_bench --duration 30 [--rounds 1] [-- --priority 80 --cpu 1]` starts `itbot rt`
on the virtual plant (the loop benchmark's relaxed configuration: it must keep running through this
shared machine's stalls), enables it and runs a `repetitive` task for the whole measurement. Each round
has one phase of `--duration` seconds per kind in PHASES: nothing beside the daemon; `itbot hmi
foxglove` as its own process with no WebSocket client; the bridge with a plain WebSocket client
(aiohttp, Foxglove protocol) subscribed to `itbot/state`; and a control process burning the CPU time the
bridge and the client used. Throughout, a separate ZeroMQ subscriber records every sample's `late_us`
(start of the cycle after its deadline), `exec_us` and `period_us`, so the daemon's loop is compared
phase by phase from its own per-cycle figures, side by side in one run; the daemon's `missed` counter is
read at each phase boundary. With the client it reports what the client received: messages, their seq
range and rate (in the daemon's clock, so the rate the daemon published at), `seq` gaps, and the CPU
time of the bridge and of the client.

Prints one JSON object (and a table on stderr). docs/BENCHMARKS.md "Foxglove bridge" has the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from hmi.client import Client
from hmi.launch import DaemonProcess, free_tcp_endpoint
from hmi.telemetry import TelemetrySubscriber
from itbot.loop_benchmark import Q0, bench_config
from wire.worker import start_python

STATE = "itbot/state"
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


class _LoopRecorder(threading.Thread):
    """Every sample's timing figures, tagged with the phase in force when it arrived."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(daemon=True)
        self.endpoint, self.phase, self.stop = endpoint, "", threading.Event()
        self.rows: dict[str, list[tuple[float, float, float]]] = {}
        self.gaps: list[dict[str, Any]] = []  # what this subscriber lost: tells the bridge's own losses apart

    def run(self) -> None:
        with TelemetrySubscriber(self.endpoint, rcvhwm=100_000) as sub:
            while not self.stop.is_set():
                msg = sub.recv(100)
                if msg is None or not self.phase:
                    continue
                rows = self.rows.setdefault(self.phase, [])
                rows.extend((s["late_us"], s["exec_us"], s["period_us"]) for s in msg.samples)
            self.gaps = [{"seq": g.seq, "missing": g.missing} for g in sub.gaps]


async def _websocket_client(url: str, seconds: float) -> dict[str, Any]:
    import aiohttp

    seqs: list[int] = []
    times: list[float] = []
    async with aiohttp.ClientSession() as session, session.ws_connect(url, protocols=SUBPROTOCOLS) as ws:
        channel = None
        while channel is None:
            op = json.loads((await ws.receive(timeout=10)).data)
            if op["op"] == "advertise":
                channel = next((c["id"] for c in op["channels"] if c["topic"] == STATE), None)
        await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel}]}))
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                msg = await ws.receive(timeout=left)
            except TimeoutError:
                break
            if msg.type == aiohttp.WSMsgType.BINARY and msg.data[0] == 0x01:
                sample = json.loads(msg.data[13:])
                seqs.append(sample["seq"])
                times.append(sample["t"])
                struct.unpack_from("<IQ", msg.data, 1)  # the frame must carry id and time stamp
    steps = np.diff(np.array(seqs)) if len(seqs) > 1 else np.array([])
    span = times[-1] - times[0] if len(times) > 1 else float("nan")  # daemon clock
    return {"messages": len(seqs), "first_seq": seqs[0] if seqs else None,
            "last_seq": seqs[-1] if seqs else None, "rate_hz": round((len(seqs) - 1) / span, 1),
            "gaps": int((steps != 1).sum()),
            "missing": int(steps[steps > 1].sum() - (steps > 1).sum())}


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _loop_figures(rows: list[tuple[float, float, float]]) -> dict[str, Any]:
    a = np.array(rows)
    late, execute, period = a[:, 0], a[:, 1], a[:, 2]
    pct = lambda x, q: round(float(np.percentile(x, q)), 1)  # noqa: E731
    return {"cycles": len(a), "late_p50_us": pct(late, 50), "late_p99_us": pct(late, 99),
            "late_max_us": round(float(late.max()), 1), "late_over_1ms": int((late > 1000).sum()),
            "exec_p50_us": pct(execute, 50), "exec_p99_us": pct(execute, 99),
            "period_p99_us": pct(period, 99), "period_max_us": round(float(period.max()), 1)}


PHASES = ("none", "bridge", "bridge+client", "cpu-load")
"""What runs beside the daemon in each phase: nothing; the bridge subscribed to the daemon but with no
WebSocket client (it encodes nothing then); the bridge with a client subscribed to itbot/state (the
measurement); and, as a control, a process that only burns the CPU time the bridge and the client
used in the round's "bridge+client" phase, to tell a coupling through the bridge from plain CPU
competition on the machine."""


def run(duration_s: float, rounds: int, daemon_args: tuple[str, ...] = ()) -> dict[str, Any]:
    """`rounds` x the PHASES, each `duration_s` long, in one daemon run; `daemon_args` are extra
    `itbot rt` arguments (e.g. --priority 80 --cpu 1)."""
    with tempfile.TemporaryDirectory(prefix="itbot-foxglove-bench-") as tmp:
        config = Path(tmp) / "bench.toml"
        config.write_text(bench_config())
        daemon = DaemonProcess("virtual", ["--quiet", "--config", str(config),
                                           "--plant-opt", f"q0=[{Q0[0]}, {Q0[1]}]", *daemon_args])
        daemon.start(progress=lambda s: print(f"daemon starting ({s:.0f} s)", file=sys.stderr))
        recorder = _LoopRecorder(daemon.telemetry_endpoint)
        recorder.start()
        phases: list[dict[str, Any]] = []
        try:
            with Client(daemon.command_endpoint, 10.0, telemetry_endpoint=daemon.telemetry_endpoint) as c:
                c.wait_ready(60)
                c.enable()
                c.wait_mode(("ENABLED",), 10)
                total = len(PHASES) * rounds * (duration_s + 3) + 20
                c.start("repetitive", cycles=int(total // 4) + 2)  # 4 s per cycle: outlasts the run
                time.sleep(2)
                for r in range(rounds):
                    cpu_share = 0.0
                    for kind in PHASES:
                        phase = _phase(c, daemon, recorder, f"{kind} {r + 1}", kind, duration_s, cpu_share)
                        cpu_share = phase.get("helpers_cpu_percent", cpu_share)
                        phases.append(phase)
                mode = c.status()["mode"]
        finally:
            recorder.stop.set()
            recorder.join(3)
            daemon.stop()
    for p in phases:
        p["loop"] = _loop_figures(recorder.rows[p["phase"]])
        p["loop"]["rate_hz"] = round(p["loop"]["cycles"] / p["seconds"], 1)  # samples the daemon published
    keys = ("late_p50_us", "late_p99_us", "exec_p50_us", "exec_p99_us", "period_p99_us", "late_over_1ms")
    base = {k: np.mean([p["loop"][k] for p in phases if p["kind"] == "none"]) for k in keys}
    ratios = {kind: {k: round(float(np.mean([p["loop"][k] for p in phases if p["kind"] == kind])
                                    / max(1e-9, base[k])), 3) for k in keys} for kind in PHASES[1:]}
    return {"duration_s": duration_s, "rounds": rounds, "daemon_args": list(daemon_args),
            "load_average": os.getloadavg(), "mode_at_end": mode, "phases": phases,
            "over_none": ratios, "recorder_gaps": recorder.gaps}


def _burner(percent: float) -> subprocess.Popen:
    """A process that keeps one core busy `percent` % of the time (10 ms duty cycle)."""
    busy = max(0.0, min(100.0, percent)) / 100 * 0.01
    code = ("import time\nwhile True:\n    t = time.perf_counter()\n"
            f"    while time.perf_counter() - t < {busy!r}: pass\n    time.sleep({0.01 - busy!r})\n")
    return start_python(["-c", code])


def _phase(c: Client, daemon: DaemonProcess, recorder: _LoopRecorder, name: str, kind: str,
           seconds: float, cpu_share: float) -> dict[str, Any]:
    missed0 = c.status()["loop"]["missed"]
    result: dict[str, Any] = {"phase": name, "kind": kind}
    helpers: list[subprocess.Popen] = []
    try:
        if kind == "cpu-load":
            helpers.append(_burner(cpu_share))
            result["burner_percent"] = round(cpu_share, 1)
        if kind.startswith("bridge"):
            port = free_tcp_endpoint().rsplit(":", 1)[1]
            helpers.append(start_python(["-m", "itbot", "hmi", "foxglove", "--port", port,
                                         "--telemetry-endpoint", daemon.telemetry_endpoint, "--json"],
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True))
            url = json.loads(helpers[0].stdout.readline())["url"]
        cpu0 = [_cpu_seconds(h.pid) for h in helpers]
        self0, started = time.process_time(), time.monotonic()
        recorder.phase = name
        if kind == "bridge+client":
            result["websocket"] = asyncio.run(_websocket_client(url, seconds))
            client = time.process_time() - self0  # the client runs in this process (the recorder is idle)
        else:
            time.sleep(seconds)
            client = 0.0
        recorder.phase = ""
        result["seconds"] = round(time.monotonic() - started, 3)  # the window the loop figures cover
        used = [_cpu_seconds(h.pid) - c0 for h, c0 in zip(helpers, cpu0, strict=True)]
        if kind.startswith("bridge"):
            result["bridge_cpu_percent"] = round(100 * used[0] / seconds, 1)
        if kind == "bridge+client":
            result["client_cpu_percent"] = round(100 * client / seconds, 1)
            result["helpers_cpu_percent"] = round(100 * (used[0] + client) / seconds, 1)
    finally:
        recorder.phase = ""
        for h in helpers:
            h.send_signal(signal.SIGTERM)
            h.wait(10)
    result["daemon_missed"] = c.status()["loop"]["missed"] - missed0
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0, help="seconds per phase (default 30)")
    p.add_argument("--rounds", type=int, default=1, help="A/B pairs (default 1)")
    p.add_argument("daemon_args", nargs="*", help="after --: extra itbot rt arguments, e.g. --priority 80")
    args = p.parse_args(argv)
    report = run(args.duration, args.rounds, tuple(args.daemon_args))
    print(json.dumps(report))
    for ph in report["phases"]:
        lp, ws = ph["loop"], ph.get("websocket", {})
        print(f"{ph['phase']:16} cycles {lp['cycles']:6} late p50/p99/max "
              f"{lp['late_p50_us']}/{lp['late_p99_us']}/{lp['late_max_us']} us exec p50/p99 "
              f"{lp['exec_p50_us']}/{lp['exec_p99_us']} us missed {ph['daemon_missed']}"
              + (f" | ws {ws['messages']} msgs (seq {ws['first_seq']}..{ws['last_seq']}) {ws['rate_hz']} Hz "
               f"gaps {ws['gaps']} "
                 f"cpu bridge {ph['bridge_cpu_percent']} % client {ph['client_cpu_percent']} %" if ws else "")
              + (f" | burner {ph['burner_percent']} %" if "burner_percent" in ph else ""), file=sys.stderr)
    print(f"over 'none': {report['over_none']}; the ZeroMQ subscriber's own gaps: {report['recorder_gaps']}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
