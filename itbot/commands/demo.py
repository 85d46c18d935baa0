"""`itbot demo [--out DIR] [--task simple|repetitive]`: the whole stack in one command (README's first).

Starts the RT daemon on the simulated robot (virtual plant with the patient's interaction model of
the task) as a child process on free loopback ports, connects the HMI, enables, runs the therapy
task, records every sample to MCAP, then stops, disables and shuts the daemon down, and prints the
metrics table and writes the figures. Shutdown runs on success, error and Ctrl-C alike, and leaves
no process behind. `--offline` runs the same task in the offline simulator instead (no daemon).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported lazily at run time: `itbot --help` must stay light
    import threading

    from hmi.client import Client
    from hmi.launch import DaemonProcess

INTERACTION = {"simple": "simple-task", "repetitive": "repetitive-task"}  # model.interaction presets


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run a therapy task through daemon + HMI on the simulated robot; "
                                    "record, print metrics, plot")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="recording, figures, metrics (out/demo)")
    p.add_argument("--task", default="simple", choices=tuple(INTERACTION), help="therapy task (simple)")
    p.add_argument("--param", "-p", action="append", default=[], metavar="NAME=VALUE",
                   help="task parameter, as for `itbot hmi run`")
    p.add_argument("--startup-timeout", type=float, default=300.0, metavar="S",
                   help="seconds to wait for the daemon (the first run compiles; default 300)")
    p.add_argument("--offline", action="store_true",
                   help="no daemon: the task in the offline closed-loop simulator")
    p.set_defaults(handler=run)


def _say(text: str) -> None:
    import sys

    print(text, file=sys.stderr, flush=True)


def _offline(args: argparse.Namespace) -> int:
    from itbot.cli import CliError
    from itbot.commands import sim

    if args.param:
        raise CliError("--param applies to the daemon demo; --offline runs the scenario's own task")

    ns = argparse.Namespace(scenario=f"{args.task}-task", fidelity="full", duration=None, config=None,
                            json=False, plot=args.out)
    return sim.run(ns)


def run(args: argparse.Namespace) -> int:
    if args.offline:
        return _offline(args)
    import signal
    import threading
    import time
    from pathlib import Path

    from hmi.client import Client, DaemonError
    from hmi.launch import DaemonProcess
    from hmi.metrics import format_table
    from hmi.plots import plot_recording
    from hmi.recording import record
    from hmi.tasks import TaskParamError, check_task, parse_assignments, reach_of
    from hmi.telemetry import TelemetrySubscriber
    from itbot.cli import CliError

    out = Path(args.out)
    mcap = out / f"demo-{args.task}.mcap"
    from rt_core.tasks import task_catalog

    try:  # checked against the built-in catalog before anything starts, again by the daemon's
        raw = parse_assignments(args.param)
        params = check_task(task_catalog(), args.task, raw)
    except TaskParamError as exc:
        raise CliError(str(exc)) from None
    daemon = DaemonProcess("virtual", ["--plant-opt", f"interaction={INTERACTION[args.task]}",
                                       "--plant-opt", f"q0={_start_posture(args.task, params)}"],
                           log_path=out / "daemon.log")
    client: Client | None = None
    stop_rec, first_sample = threading.Event(), threading.Event()
    rec_result: dict = {}

    def recorder() -> None:
        """Subscribed before the daemon binds, so the recording starts with its first cycles."""
        try:
            with TelemetrySubscriber(daemon.telemetry_endpoint, rcvhwm=100_000) as sub:
                rec_result["stats"] = record(sub, mcap, stop=stop_rec, first_timeout=None,
                                             on_message=lambda m: m.samples and first_sample.set(),
                                             metadata={"source": "itbot demo", "task": args.task})
        except Exception as exc:  # reported by the main thread
            rec_result["error"] = exc
            first_sample.set()

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # kill or a closed SSH session: shut down as for Ctrl-C

    rec_thread = threading.Thread(target=recorder, name="itbot-demo-recorder")
    final_mode = None
    outer = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        _say(f"[1/5] starting the RT daemon: virtual plant, patient model '{INTERACTION[args.task]}', "
             f"{daemon.command_endpoint} (the first run compiles the Numba kernels, about a minute); "
             f"recording every sample to {mcap}")
        rec_thread.start()
        daemon.start(args.startup_timeout, progress=lambda s: _say(f"      still starting ... {s:.0f} s"))
        client = Client.connect(daemon.command_endpoint, 2.0, telemetry_endpoint=daemon.telemetry_endpoint,
                                name="itbot-demo")
        client.enable()
        if (st := client.wait_mode(("ENABLED",), 5.0)).get("mode") != "ENABLED":
            raise CliError(f"enable did not end in ENABLED: {_status_line(st)}")
        _say(f"[2/5] daemon ready (pid {daemon.pid}); HMI connected, drives enabled (holding)")
        config = client.get_config()
        check_task(config.get("tasks", {}), args.task, raw, reach_of(config))
        if not first_sample.wait(10.0) or "error" in rec_result:
            why = rec_result.get("error", "nothing within 10 s")
            raise CliError(f"no telemetry from {daemon.telemetry_endpoint}: {why}")
        started = client.start(args.task, **params)
        duration = float(started.get("duration") or 0.0)
        _say(f"[3/5] running task '{args.task}' ({duration:.1f} s)")
        t0 = time.monotonic()
        next_note = t0 + 2.0
        while (st := client.status()).get("mode") in ("RUNNING", "STOPPING"):
            if time.monotonic() > t0 + duration + 30.0:
                raise CliError(f"the task did not end within {duration + 30:.0f} s")
            if time.monotonic() >= next_note:
                next_note += 2.0
                _say(f"      {time.monotonic() - t0:5.1f} / {duration:.1f} s")
            time.sleep(0.1)
        final_mode = st.get("mode")
        if final_mode != "ENABLED":
            _say(f"      the task ended in {_status_line(st)}")
        time.sleep(0.3)  # a little of the hold after the task, as in the paper's plots
    except DaemonError as exc:
        raise CliError(f"daemon: {exc}") from None
    except RuntimeError as exc:  # the daemon did not start (its log tail is in the message)
        raise CliError(str(exc)) from None
    finally:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not orphan it
        for sig in outer:
            signal.signal(sig, signal.SIG_IGN)
        try:
            _say("[4/5] shutting down: stop, disable, daemon")
            _shutdown(client, daemon, stop_rec, rec_thread)
        finally:
            signal.signal(signal.SIGINT, previous)
            for sig, handler in outer.items():
                signal.signal(sig, handler)
    if "error" in rec_result:
        raise CliError(f"recording failed: {rec_result['error']}")
    stats = rec_result["stats"]
    try:
        files, metrics = plot_recording(mcap, out, f"demo: {args.task} task")
    except ValueError as exc:
        raise CliError(str(exc)) from None
    _say(f"[5/5] recorded {stats.samples} samples, {len(stats.gaps)} gaps ({stats.missing} lost); "
         f"task ended in mode {final_mode}")
    print(f"task '{args.task}' on the virtual plant (daemon + HMI), {metrics['duration_s']:.1f} s of RUNNING")
    print(format_table(metrics))
    for f in [*files, out / "metrics.json", mcap]:
        print(f"wrote {f}")
    return 0 if final_mode == "ENABLED" else 1


def _start_posture(task: str, params: dict) -> str:
    """The joint angles (TOML array, rad) with the handle at the task's start point (x0, y0): the
    virtual plant starts there, where the patient model's arm rests (vertical mounting: an unpowered
    arm falls until `enable`, which the demo sends as soon as the daemon is ready)."""
    from model.arm import inverse_kinematics
    from rt_core.tasks import TASKS

    spec = TASKS[task].params
    x, y, elbow = (params.get(k, spec[k].default) for k in ("x0", "y0", "elbow"))
    q = inverse_kinematics((float(x), float(y)), int(elbow))
    return f"[{q[0]:.6f}, {q[1]:.6f}]"


def _status_line(st: dict) -> str:
    return f"mode {st.get('mode')}, faults {st.get('faults')}, {(st.get('fault') or {}).get('message', '')}"


def _shutdown(client: Client | None, daemon: DaemonProcess, stop_rec: threading.Event,
              rec_thread: threading.Thread) -> None:
    """Stop the task, disable, end the recording, SIGTERM the daemon and wait; each step best effort
    so that one failing never leaves the daemon running."""
    import time

    from hmi.client import DaemonError

    if client is not None:
        try:
            mode = client.status().get("mode")
            if mode in ("RUNNING", "STOPPING"):
                client.stop()
                for _ in range(100):  # the smooth stop ends in ENABLED
                    if client.status().get("mode") not in ("RUNNING", "STOPPING"):
                        break
                    time.sleep(0.05)
            if client.status().get("mode") == "ENABLED":
                client.disable()
        except DaemonError as exc:
            _say(f"      could not stop/disable cleanly ({exc.code}); the daemon is shut down anyway")
    stop_rec.set()
    if rec_thread.is_alive():
        rec_thread.join(10.0)
    code = daemon.stop()
    if client is not None:
        client.close()
    if code not in (0, None, -15):
        _say(f"      the daemon exited with status {code} (log: {daemon.log_path})")
