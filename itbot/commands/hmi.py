"""`itbot hmi ACTION`: the supervisory client on the command line (docs/HMI.md).

Actions: status [--wait S], tasks, enable [--recovery], disable, run TASK [--param k=v ...] [--wait],
stop, estop, reset [--pose rest], home, move --q|--xy, jog AXIS DELTA, free-drive, teach FILE, gains,
controller, monitor, record FILE [--report DIR], recover FILE [OUT], plot FILE, report FILE,
web (browser dashboard), foxglove
(live view in Foxglove). Options --endpoint, --telemetry-endpoint, --timeout and --json go before or
after the action. Exit status: 0 ok, 1 the daemon refused (error reply) or a waited-for task ended in
FAULT/ESTOP, 2 bad arguments (here or the daemon's BAD_ARGS), 3 no daemon answered / no telemetry, 4 a
local file or port failed (disk full, file too large, unwritable, port taken), 130 Ctrl-C. Nothing
here imports numba.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import threading
from collections.abc import Iterator

from wire.protocol import DEFAULT_COMMAND_ENDPOINT, DEFAULT_TELEMETRY_ENDPOINT  # standard library + msgpack

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_DAEMON, EXIT_IO, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130


def _common_options(p: argparse.ArgumentParser, suppress: bool) -> None:
    """The global options; on the action parsers they default to SUPPRESS so either place works."""

    def default(value: object) -> object:
        return argparse.SUPPRESS if suppress else value

    p.add_argument("--endpoint", default=default(DEFAULT_COMMAND_ENDPOINT), metavar="EP",
                   help=f"daemon command endpoint (default {DEFAULT_COMMAND_ENDPOINT})")
    p.add_argument("--telemetry-endpoint", default=default(DEFAULT_TELEMETRY_ENDPOINT), metavar="EP",
                   help=f"daemon telemetry endpoint (default {DEFAULT_TELEMETRY_ENDPOINT})")
    p.add_argument("--timeout", type=float, default=default(2.0), metavar="S",
                   help="seconds to wait for each reply (default 2)")
    p.add_argument("--json", action="store_true", default=default(False),
                   help="print one JSON object (results and errors) for scripts")
    p.add_argument("--server-key", default=default(None), metavar="FILE",
                   help="CURVE: the daemon's public key file (server.key); needs --client-key")
    p.add_argument("--client-key", default=default(None), metavar="FILE",
                   help="CURVE: this client's secret key file (NAME.key_secret, in the daemon's allow-list)")


def _listen_options(p: argparse.ArgumentParser, port: int, risk: str) -> None:
    """--host (loopback by default), --port, --allow-remote of the actions that serve a port."""
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this computer only)")
    p.add_argument("--port", type=int, default=port, help=f"TCP port (default {port}; 0: any free port)")
    p.add_argument("--allow-remote", action="store_true",
                   help=f"allow a non-loopback --host; {risk}, prefer an SSH tunnel")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hmi", help="supervisory client: status, tasks, monitor, record, plot, web",
                       description="Talk to a running RT daemon (start one with: itbot rt --plant virtual).")
    _common_options(p, suppress=False)
    acts = p.add_subparsers(dest="action", metavar="ACTION", required=True, parser_class=type(p))

    def action(name: str, help: str) -> argparse.ArgumentParser:
        a = acts.add_parser(name, help=help, description=help)
        _common_options(a, suppress=True)
        return a

    st = action("status", "mode, faults, brakes, task and loop statistics, and what to type next")
    st.add_argument("--wait", type=float, metavar="S",
                    help="first wait up to S seconds until the daemon answers and is ready (it may be "
                         "starting and compiling); exit 3 if it is not")
    action("tasks", "the daemon's task catalog: tasks, parameters, units, ranges, defaults")
    en = action("enable", "torque on holding the arm, then the holding brakes open (IDLE -> ENABLED)")
    en.add_argument("--recovery", action="store_true",
                    help="an arm outside its soft limits: enable in recovery mode (only motion back towards "
                         "the range; then: itbot hmi home)")
    action("disable", "disable the drives, torque off (ENABLED -> IDLE)")
    r = action("run", "start a therapy task; parameters are checked before anything moves")
    r.add_argument("task", metavar="TASK", nargs="?", help="task name (see: itbot hmi tasks)")
    r.add_argument("--spec", metavar="FILE", help="a task spec file ({task, params}), e.g. from hmi teach")
    r.add_argument("--param", "-p", action="append", default=[], metavar="NAME=VALUE",
                   help="task parameter, repeatable, e.g. -p move_time=3 -p cycles=5")
    r.add_argument("--wait", action="store_true", help="wait until the task has ended; Ctrl-C stops it")
    add_therapy_options(r, "run the task in this therapy mode (default: the mode in force; a --spec file's "
                        "\"therapy\" map)", ("passive", "assist", "resistive"))
    md = action("mode", "therapy mode: passive tracking, assist-as-needed, resistive, or free (free-drive); "
                        "switches bumplessly, also while a task runs (docs/THERAPY.md)")
    add_therapy_options(md, "the mode", ("passive", "assist", "resistive", "free"), positional=True)
    action("stop", "smooth stop of the running task, then hold (ENABLED)")
    fd = action("free-drive", "free-drive (therapist) mode: the arm follows the hand, gravity compensated")
    fd.add_argument("state", choices=("on", "off"), help="on (from ENABLED) or off (hold where the arm is)")
    te = action("teach", "record a motion guided by hand in free-drive and save it as a replay task spec")
    te.add_argument("file", metavar="FILE", help="the task spec to write (JSON); replay: hmi run --spec FILE")
    te.add_argument("--duration", type=float, default=10.0, metavar="S",
                    help="seconds of teaching (default 10; Ctrl-C ends it earlier)")
    te.add_argument("--sample-time", type=float, default=0.02, metavar="S",
                    help="seconds between the spec's waypoints, 0.005-0.1 (default 0.02)")
    te.add_argument("--plot", metavar="PNG", help="also draw the samples, the replay path and their distance")
    e = action("estop", "emergency stop, accepted in every mode; ESTOP until reset")
    e.add_argument("--reason", metavar="TEXT", help="free text for the daemon's log")
    rs = action("reset", "clear a fault or e-stop once its cause is gone (-> IDLE)")
    rs.add_argument("--pose", choices=("rest",),
                    help="simulated plants only: also put the arm back at its rest pose (IDLE too)")
    hm = action("home", "move to the rest (home) pose, joint space, minimum jerk, limit-checked (ENABLED)")
    hm.add_argument("--speed", type=float, metavar="RAD_S", help="peak joint speed, rad/s (default 0.5)")
    hm.add_argument("--wait", action="store_true", help="wait until the move has ended; Ctrl-C stops it")
    mv = action("move", "move to joint angles (--q, rad) or a handle position (--xy, m: a straight line)")
    to = mv.add_mutually_exclusive_group(required=True)
    to.add_argument("--q", nargs=2, type=float, metavar=("Q1", "Q2"), help="joint angles, rad")
    to.add_argument("--xy", nargs=2, type=float, metavar=("X", "Y"), help="handle position, m, base frame")
    mv.add_argument("--speed", type=float, metavar="S",
                    help="peak speed: rad/s for --q (default 0.5), m/s for --xy (default 0.1)")
    mv.add_argument("--wait", action="store_true", help="wait until the move has ended; Ctrl-C stops it")
    jg = action("jog", "a small relative move: AXIS q1 or q2 by DELTA rad, or x or y by DELTA m")
    jg.add_argument("axis", choices=("q1", "q2", "x", "y"), help="joint (q1, q2) or handle axis (x, y)")
    jg.add_argument("delta", type=float, help="rad for q1/q2 (at most 0.35), m for x/y (at most 0.1)")
    jg.add_argument("--speed", type=float, metavar="S", help="as for move")
    jg.add_argument("--wait", action="store_true", help="wait until the move has ended; Ctrl-C stops it")
    g = action("gains", "set the FBC gains (without options: show the gains in force)")
    g.add_argument("--kp", nargs=2, type=float, metavar=("J1", "J2"), help="proportional gains, 1/s^2")
    g.add_argument("--kd", nargs=2, type=float, metavar=("J1", "J2"), help="derivative gains, 1/s")
    c = action("controller", "choose FBC or FBC + DFK (IDLE or ENABLED)")
    c.add_argument("kind", choices=("fbc", "fbc_dfk"), help="controller kind")
    c.add_argument("--preset", metavar="NAME", help="gains and covariances of a preset (tuned, paper, ...)")
    c.add_argument("--covariances", metavar="NAME", help="DFK covariances of another preset")
    m = action("monitor", "live terminal view; SPACE or e = E-STOP, s = stop task, q = quit")
    m.add_argument("--rate", type=float, default=15.0, metavar="HZ", help="refresh rate, 1-30 (default 15)")
    m.add_argument("--duration", type=float, metavar="S", help="quit after S seconds (default: on q)")
    rec = action("record", "record every telemetry sample to an MCAP file (Ctrl-C ends it cleanly)")
    rec.add_argument("file", metavar="FILE", help="output .mcap file")
    rec.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    rec.add_argument("--flush-interval", type=float, default=0.5, metavar="S",
                     help="seconds between flushes to disk: the most a killed recorder loses (default 0.5)")
    rec.add_argument("--wait", type=float, default=10.0, metavar="S",
                     help="give up (exit 3) if no telemetry arrives within S seconds (default 10)")
    rec.add_argument("--no-compress", action="store_true", help="write uncompressed chunks")
    rec.add_argument("--report", metavar="DIR", help="write the session report of the recording into DIR")
    rc = action("recover", "rewrite a recording cut by a crash (or any MCAP) into an indexed copy")
    rc.add_argument("file", metavar="FILE", help="the .mcap to repair (left unchanged)")
    rc.add_argument("out", metavar="OUT", nargs="?", help="output file (default: FILE-recovered.mcap)")
    fx = action("foxglove", "live telemetry for Foxglove: a WebSocket server (ws://127.0.0.1:8765)")
    _listen_options(fx, 8765, "the stream has no login")
    fx.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    pl = action("plot", "figures (paper Figs 9-12 style) and metrics.json from a recording")
    pl.add_argument("file", metavar="FILE", help="an .mcap recording")
    pl.add_argument("--out", default="out/plot", metavar="DIR", help="output directory (default out/plot)")
    pl.add_argument("--title", help="figure title (default: the file name)")
    rp = action("report", "one-page session report (PNG + Markdown): range of motion, speed, smoothness, "
                          "patient's share of the work, assistance per movement (docs/THERAPY.md)")
    rp.add_argument("file", metavar="FILE", help="an .mcap recording")
    rp.add_argument("--out", default="out/report", metavar="DIR",
                    help="output directory (default out/report)")
    rp.add_argument("--title", help="report title (default: the file name)")
    w = action("web", "browser dashboard: live plots, controls, an always-visible E-STOP (docs/WEB.md)")
    _listen_options(w, 8080, "the dashboard has no login")
    w.add_argument("--rate", type=float, default=50.0, metavar="HZ",
                   help="plot points per second sent to the page, 1-100 (default 50)")
    w.add_argument("--window", type=float, default=15.0, metavar="S",
                   help="seconds of history in the plots, 2-120 (default 15)")
    p.set_defaults(handler=run)


def add_therapy_options(p: argparse.ArgumentParser, help: str, modes: tuple[str, ...],
                     positional: bool = False) -> None:
    """The therapy mode and its settings, for `mode` (positional) and `run` (--mode)."""
    if positional:
        p.add_argument("therapy_mode", metavar="MODE", choices=modes, help=f"{help}: {', '.join(modes)}")
    else:
        p.add_argument("--mode", dest="therapy_mode", choices=modes, help=help)
    p.add_argument("--bound", type=float, metavar="M",
                   help="assist, resistive: handle error bound, m (default [therapy] bound, 0.005)")
    p.add_argument("--damping", type=float, metavar="N_S_M", help="resistive: viscosity at the handle, N s/m")
    p.add_argument("--force", type=float, metavar="N", help="resistive: opposing force at the handle, N")


def therapy_request(args: argparse.Namespace, spec: dict | None = None) -> dict | None:
    """The therapy map of `run` / `mode` from the command line (over a spec file's), None if none."""
    given = {k: getattr(args, k) for k in ("bound", "damping", "force") if getattr(args, k) is not None}
    mode = args.therapy_mode or (spec or {}).get("mode")
    if mode is None:
        if given:
            raise ValueError(f"--{next(iter(given))} needs --mode (assist or resistive)")
        return None
    return {**(spec or {}), "mode": mode, **given}


# --- output helpers -----------------------------------------------------------------------------
def _emit(args: argparse.Namespace, result: object, text: str) -> None:
    import json

    print(json.dumps(result) if args.json else text)


def _fail(args: argparse.Namespace, code: str, message: str, status: int) -> int:
    import json
    import sys

    if args.json:
        print(json.dumps({"ok": False, "error": {"code": code, "message": message}}))
    else:
        print(f"itbot hmi {args.action}: error: {code}: {message}", file=sys.stderr)
    return status


def run(args: argparse.Namespace) -> int:
    """Dispatch one action; every failure becomes a message and an exit status (module docstring)."""
    from hmi.client import DaemonError, NoDaemonError
    from hmi.tasks import TaskParamError

    try:
        if not args.timeout > 0:
            raise ValueError(f"--timeout {args.timeout}: must be > 0 s")
        return ACTIONS[args.action](args)
    except KeyboardInterrupt:
        return _fail(args, "INTERRUPTED", "Ctrl-C", EXIT_INTERRUPTED)
    except NoDaemonError as exc:
        return _fail(args, exc.code, exc.message, EXIT_NO_DAEMON)
    except DaemonError as exc:
        return _fail(args, exc.code, exc.message, EXIT_USAGE if exc.code == "BAD_ARGS" else EXIT_REFUSED)
    except TimeoutError as exc:  # before OSError, its base class
        return _fail(args, "NO_TELEMETRY", str(exc), EXIT_NO_DAEMON)
    except (TaskParamError, ValueError) as exc:
        return _fail(args, "BAD_ARGS", str(exc), EXIT_USAGE)
    except OSError as exc:
        return _fail(args, "IO_ERROR", str(exc), EXIT_IO)


def _command_line(args: argparse.Namespace, action: str) -> str:
    """`itbot hmi ACTION` as the user must type it to reach the same daemon: endpoint and keys."""
    import shlex

    argv = ["itbot", "hmi", action, "--endpoint", args.endpoint]
    if args.server_key:
        argv += ["--server-key", args.server_key, "--client-key", args.client_key]
    return shlex.join(argv)


def _client(args: argparse.Namespace):  # noqa: ANN202 - hmi.client.Client, imported lazily
    from hmi.client import Client

    return Client(args.endpoint, args.timeout, telemetry_endpoint=args.telemetry_endpoint,
                  server_key=args.server_key, client_key=args.client_key)


# --- actions ------------------------------------------------------------------------------------
def _scalars(d: object) -> str:
    """`key value` pairs of the scalar entries of a map (floats to 4 significant digits)."""
    if not isinstance(d, dict):
        return str(d)
    return "  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in d.items()
                     if not isinstance(v, (list, dict)))


def _vec(v: object) -> str:
    """Two numbers as (a, b) with 4 decimals, for the status text."""
    if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)):
        return "-"
    return f"({v[0]:+.4f}, {v[1]:+.4f})"


def _status_text(st: dict) -> str:
    fault = st.get("fault") if isinstance(st.get("fault"), dict) else {}
    progress = f"  progress {st['task_progress']}" if st.get("task_progress") else ""
    lines = [
        f"mode        {st.get('mode')} (code {st.get('mode_code')})",
        f"task        {st.get('task') or '-'}{progress}",
        f"controller  {st.get('controller')} {st.get('controller_label', '')}".rstrip(),
        f"faults      {', '.join(map(str, st.get('faults') or [])) or 'none'}",
    ]
    if fault.get("message"):
        lines.append(f"fault       {fault['message']}")
    brake = st.get("brake") if isinstance(st.get("brake"), dict) else {}
    if brake:
        lines.append(f"brakes      {brake.get('state')}")
    if isinstance(st.get("therapy"), dict):
        lines.append(f"therapy     {therapy_text(st['therapy'])}")
    arm = st.get("arm") if isinstance(st.get("arm"), dict) else {}
    if arm.get("q"):
        where = "inside" if not arm.get("outside") else "OUTSIDE"
        lines.append(f"arm         q {_vec(arm['q'])} rad, handle {_vec(arm.get('x'))} m, {where} the soft "
                     f"limits{'' if arm.get('inside_workspace', True) else ', outside the workspace box'}")
    if st.get("task_phase"):
        lines.append(f"phase       {st['task_phase']}")
    for n in st.get("notices") or []:
        lines.append(f"{'now':<12}{n.get('what')}")
        lines.append(f"{'next':<12}{n.get('fix')}")
    if isinstance(st.get("gains"), dict):
        lines.append(f"gains       kp {st['gains'].get('kp')} 1/s^2  kd {st['gains'].get('kd')} 1/s")
    lines.append(f"loop        {_scalars(st.get('loop'))}")
    if isinstance(st.get("telemetry"), dict):
        lines.append(f"telemetry   {_scalars(st['telemetry'])}")
    return "\n".join(lines)


def _status(args: argparse.Namespace) -> int:
    with _client(args) as c:
        st = _wait_ready(c, args.wait) if getattr(args, "wait", None) else c.status()
    _emit(args, st, _status_text(st))
    return EXIT_OK


def _wait_ready(c, seconds: float) -> dict:  # noqa: ANN001 - hmi.client.Client, imported lazily
    """The first status that says the daemon is ready, polling until `seconds` have passed (a daemon
    still starting does not answer yet: NoDaemonError until it does)."""
    import time

    from hmi.client import NoDaemonError, is_ready

    if not seconds > 0:
        raise ValueError(f"--wait {seconds}: must be > 0 s")
    deadline = time.monotonic() + seconds
    while True:
        try:
            st = c.call("status", timeout=min(c.timeout, max(0.1, deadline - time.monotonic())))
            if is_ready(st):
                return st
        except NoDaemonError:
            pass
        if time.monotonic() >= deadline:
            raise NoDaemonError(c.endpoint, seconds, "status (waiting for the daemon to be ready)")
        time.sleep(0.2)


def _tasks(args: argparse.Namespace) -> int:
    import sys

    from hmi.client import NoDaemonError
    from hmi.tasks import describe

    try:
        with _client(args) as c:
            catalog = c.get_config()["tasks"]
    except NoDaemonError as exc:
        print(f"note: {exc.message}\nnote: showing the built-in catalog (the daemon's may differ)",
              file=sys.stderr)
        from rt_core.tasks import task_catalog  # the offline fallback; this one loads numba

        catalog = task_catalog()
    _emit(args, catalog, describe(catalog))
    return EXIT_OK


def _simple(cmd: str):  # noqa: ANN202 - an action function
    """Actions that send one argument-less command and print the resulting mode."""

    def action(args: argparse.Namespace) -> int:
        with _client(args) as c:
            result = c.call(cmd)
        _emit(args, result, f"{cmd}: mode {result.get('mode')}")
        return EXIT_OK

    return action


def _estop(args: argparse.Namespace) -> int:
    with _client(args) as c:
        result = c.estop(args.reason)
    _emit(args, result, f"E-STOP: mode {result.get('mode')} (clear with: itbot hmi reset)")
    return EXIT_OK


def _run_task(args: argparse.Namespace) -> int:
    from hmi.tasks import check_task, parse_assignments, reach_of
    from hmi.teach import read_spec

    if (args.task is None) == (args.spec is None):
        raise ValueError("give a TASK or --spec FILE (one of them)")
    task, raw, spec_therapy = read_spec(args.spec) if args.spec else (args.task, {}, None)
    raw = {**raw, **parse_assignments(args.param)}
    therapy = therapy_request(args, spec_therapy)
    with _client(args) as c:
        config = c.get_config()
        params = check_task(config.get("tasks", {}), task, raw, reach_of(config))
        return _follow(args, c, task, c.start(task, therapy, **params))


def _mode(args: argparse.Namespace) -> int:
    request = therapy_request(args)
    with _client(args) as c:
        result = c.therapy(**request)
    text = therapy_text(result.get("therapy") or {})
    _emit(args, result, f"therapy mode {text}: mode {result.get('mode')}")
    return EXIT_OK


def therapy_text(th: dict) -> str:
    """`assist, bound 5.0 mm, assistance 0.23`: a therapy status map (docs/PROTOCOL.md) in words."""
    mode = th.get("mode")
    if mode not in ("assist", "resistive"):
        return str(mode)
    resist = f", {th.get('damping_n_s_m')} N s/m, {th.get('force_n')} N" if mode == "resistive" else ""
    return (f"{mode}, bound {1e3 * float(th.get('bound_m') or 0.0):.1f} mm{resist}, assistance "
            f"{float(th.get('assistance') or 0.0):.2f}")


def _free_drive(args: argparse.Namespace) -> int:
    with _client(args) as c:
        result = c.free_drive(args.state == "on")
    _emit(args, result, f"free-drive {args.state}: mode {result.get('mode')}")
    return EXIT_OK


def _teach(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from hmi.teach import TeachError, condition, record_free_drive, spec_of

    if not (args.duration > 0 and 0.005 <= args.sample_time <= 0.1):
        raise ValueError("--duration must be > 0 s and --sample-time in [0.005, 0.1] s")
    out = Path(args.file)
    for where in (out, Path(args.plot or out)):
        if not where.parent.is_dir():
            raise ValueError(f"{where.parent}: no such directory")
    with _client(args) as c, c.subscribe(rcvhwm=100_000) as sub:
        if not args.json:
            print(f"free-drive on: guide the arm by hand for {args.duration:g} s (Ctrl-C ends it)",
                  file=sys.stderr)
        t, q, lost = record_free_drive(c, sub, args.duration)
    try:
        fit = condition(t, q, args.sample_time)
    except TeachError as exc:
        return _fail(args, "TEACH_FAILED", f"{exc}; nothing written", EXIT_REFUSED)
    spec = spec_of(fit, len(t), lost)
    out.write_text(json.dumps(spec))
    if args.plot:
        from hmi.plots import plot_taught

        plot_taught(args.plot, fit.t, fit.measured, fit.path, fit.tolerance, f"taught motion: {out.name}")
    taught = spec["taught"]
    _emit(args, taught | {"file": str(out)},
          f"taught {taught['duration_s']:.1f} s ({taught['samples']} samples, {taught['samples_lost']} "
          f"lost), the path within {max(taught['tolerance_rad']) * 1e3:.3f} mrad of every sample (+"
          f"{taught['outside_tolerance_rad'] * 1e3:.3f}) -> {out}; replay: itbot hmi run --spec {out}")
    return EXIT_OK


def _follow(args: argparse.Namespace, c, name: str, result: dict) -> int:  # noqa: ANN001 - hmi Client
    """After a task or move started: report it, or with --wait wait for its end (Ctrl-C stops it)."""
    import sys

    phases = [p.get("name") for p in result.get("phases") or []]
    approach = ", an approach first" if phases[:1] == ["approach"] else ""
    if not args.wait:
        _emit(args, result, f"started {name}: mode {result.get('mode')}, duration "
                            f"{result.get('duration', 0):.1f} s{approach}")
        return EXIT_OK
    if not args.json:
        print(f"running {name} ({result.get('duration', 0):.1f} s{approach}); Ctrl-C stops it",
              file=sys.stderr)
    try:
        st = c.wait_mode(("IDLE", "ENABLED", "FAULT", "ESTOP"), float(result.get("duration") or 0) + 30.0,
                         poll=0.2)
    except KeyboardInterrupt:
        st = c.stop()
        _emit(args, {"started": result, "final": st, "interrupted": True},
              f"interrupted: {name} stopped, mode {st.get('mode')}")
        return EXIT_INTERRUPTED
    ended_ok = st.get("mode") == "ENABLED"
    _emit(args, {"started": result, "final": st},
          f"{name} ended: mode {st.get('mode')}" + ("" if ended_ok else f", faults {st.get('faults')}"))
    return EXIT_OK if ended_ok else EXIT_REFUSED


def _enable(args: argparse.Namespace) -> int:
    with _client(args) as c:
        result = c.enable(recovery=args.recovery)
    extra = ", recovery mode: only motion back towards the range (then: itbot hmi home)" \
        if result.get("recovery") else ""
    _emit(args, result, f"enable: mode {result.get('mode')}, brakes {result.get('brake')}{extra}")
    return EXIT_OK


def _reset(args: argparse.Namespace) -> int:
    with _client(args) as c:
        result = c.reset(args.pose)
    moved = " (arm repositioned at the rest pose)" if result.get("repositioned") else ""
    _emit(args, result, f"reset: mode {result.get('mode')}{moved}")
    return EXIT_OK


def _home(args: argparse.Namespace) -> int:
    with _client(args) as c:
        return _follow(args, c, "home", c.home(args.speed))


def _move(args: argparse.Namespace) -> int:
    with _client(args) as c:
        return _follow(args, c, "move", c.move(args.q, args.xy, args.speed))


def _jog(args: argparse.Namespace) -> int:
    with _client(args) as c:
        return _follow(args, c, "jog", c.jog(args.axis, args.delta, args.speed))


def _gains(args: argparse.Namespace) -> int:
    with _client(args) as c:
        if args.kp is None and args.kd is None:
            st = c.status()
            gains = {"controller": st.get("controller"), "label": st.get("controller_label"),
                     **(st.get("gains") or {})}
            _emit(args, gains, f"controller {gains['controller']} ({gains['label']})  kp {gains.get('kp')} "
                               f"1/s^2  kd {gains.get('kd')} 1/s")
            return EXIT_OK
        result = c.set_gains(args.kp, args.kd)
    _emit(args, result, f"kp {result.get('kp')} 1/s^2   kd {result.get('kd')} 1/s")
    return EXIT_OK


def _controller(args: argparse.Namespace) -> int:
    with _client(args) as c:
        result = c.set_controller(args.kind, args.preset, args.covariances)
    _emit(args, result, f"controller {result.get('kind')} preset {result.get('preset')}")
    return EXIT_OK


def _monitor(args: argparse.Namespace) -> int:
    import sys

    from hmi.monitor import run_monitor

    if not 1.0 <= args.rate <= 30.0:
        raise ValueError(f"--rate {args.rate}: must be in [1, 30] Hz")
    if not (sys.stdin.isatty() and sys.stdout.isatty()):
        raise ValueError("the monitor needs a terminal (stdin and stdout); "
                         "use `status` or `record` in scripts")
    with _client(args) as c, c.subscribe() as sub:
        stats = run_monitor(c, sub, args.rate, args.duration, reset_command=_command_line(args, "reset"))
    info = {"frames": stats.frames, "seconds": round(stats.seconds, 3),
            "refresh_hz": round(stats.refresh_hz, 2), "estops": stats.estops, "samples": stats.samples,
            "gaps": sub.tracker.gaps, "missing": sub.tracker.missing}
    _emit(args, info, f"monitor: {stats.frames} frames in {stats.seconds:.1f} s ({stats.refresh_hz:.1f} Hz), "
                      f"{stats.samples} samples, {sub.tracker.gaps} gaps, {stats.estops} e-stops sent")
    return EXIT_OK


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event set by Ctrl-C, SIGTERM or SIGHUP (the SSH session closing), so long actions end cleanly."""
    stop = threading.Event()
    ends = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in ends}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _record(args: argparse.Namespace) -> int:
    import sys

    from hmi.client import DaemonError
    from hmi.recording import record

    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration {args.duration}: must be > 0 s")
    with _stop_on_signals() as stop, _client(args) as c:
        try:
            config = c.call("get_config", timeout=min(args.timeout, 1.0))
        except DaemonError as exc:
            config = None
            print(f"note: daemon configuration not attached ({exc.code})", file=sys.stderr)
        meta = {"command_endpoint": args.endpoint, "telemetry_endpoint": args.telemetry_endpoint,
                "recorder": "itbot hmi record"}
        with c.subscribe(rcvhwm=100_000) as sub:
            if not args.json:
                until = f"{args.duration:g} s" if args.duration else "until Ctrl-C"
                print(f"recording {args.telemetry_endpoint} to {args.file} ({until})", file=sys.stderr)
            stats = record(sub, args.file, args.duration, stop=stop, first_timeout=args.wait,
                           flush_interval=args.flush_interval, compress=not args.no_compress,
                           metadata=meta, config=config)
    info = stats.to_json()
    text = (f"recorded {stats.samples} samples (seq {stats.first_seq}..{stats.last_seq}), "
            f"{stats.status} status, {len(stats.gaps)} gaps ({stats.missing} samples lost) "
            f"in {stats.wall_s:.1f} s to {stats.path} ({stats.bytes} bytes)")
    if args.report:
        from hmi.session import from_recording, write_report

        png, md, _ = write_report(from_recording(args.file), args.report)
        info["report"] = [str(png), str(md)]
        text += f"\nwrote {png} and {md}"
    _emit(args, info, text)
    return EXIT_OK


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hmi.session import from_recording, write_report

    if not Path(args.file).is_file():
        raise ValueError(f"{args.file}: no such recording")
    png, md, metrics = write_report(from_recording(args.file, args.title), args.out)
    metrics["report"] = [str(png), str(md)]
    _emit(args, metrics, f"{metrics['movements']} movements, patient's share of the work "
                         f"{metrics['patient_share_pct']:.0f} %, mean SPARC {metrics['sparc_mean']:.2f}\n"
                         f"wrote {png} and {md}")
    return EXIT_OK


def _recover(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hmi.recording import recover

    src = Path(args.file)
    if not src.is_file():
        raise ValueError(f"{src}: no such recording")
    out = Path(args.out) if args.out else src.with_name(f"{src.stem}-recovered.mcap")
    stats = recover(src, out)
    how = (f"the input was cut, its readable part is copied ({stats.cut})" if stats.cut else
           "the input had no torn tail") + ("" if stats.was_indexed else " and no index")
    counts = ", ".join(f"{n} {topic}" for topic, n in stats.messages.items()) or "no messages"
    _emit(args, stats.to_json(), f"wrote {out} ({stats.bytes} bytes, indexed): {counts}, "
                                 f"{stats.metadata} metadata, {stats.attachments} attachments; {how}")
    return EXIT_OK


def _foxglove(args: argparse.Namespace) -> int:
    import json
    import sys

    from hmi.client import curve_options
    from hmi.foxglove import FoxgloveBridge
    from hmi.web.server import is_loopback_host

    if not is_loopback_host(args.host) and not args.allow_remote:
        raise ValueError(f"--host {args.host} is not a loopback address: anyone who can reach it sees the "
                         "telemetry; add --allow-remote to mean it (an SSH tunnel is better)")
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port {args.port}: must be in [0, 65535]")
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration {args.duration}: must be > 0 s")
    if (args.server_key is None) != (args.client_key is None):
        raise ValueError("CURVE needs both --server-key and --client-key")
    sockopts = curve_options(args.server_key, args.client_key) if args.server_key else None
    bridge = FoxgloveBridge(args.telemetry_endpoint, host=args.host, port=args.port, sockopts=sockopts)
    try:
        bridge.start()
    except RuntimeError as exc:  # foxglove-sdk not installed
        raise ValueError(str(exc)) from None
    def announce(url: str) -> None:
        text = (f"foxglove: {url}  (Foxglove: Open connection -> Foxglove WebSocket -> {url}; "
                f"telemetry {args.telemetry_endpoint}; Ctrl-C quits)")
        print(json.dumps({"url": url}) if args.json else text, file=sys.stdout, flush=True)

    with _stop_on_signals() as stop:
        stats = bridge.run(stop, args.duration, on_ready=announce)
    _emit(args, stats.to_json(), f"foxglove: forwarded {stats.samples} samples, {stats.status} status, "
                                 f"{stats.gaps} gaps ({stats.missing} lost) in {stats.seconds:.1f} s")
    return EXIT_OK


def _plot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hmi.metrics import format_table
    from hmi.plots import plot_recording

    if not Path(args.file).is_file():
        raise ValueError(f"{args.file}: no such recording")
    files, metrics = plot_recording(args.file, args.out, args.title)
    metrics["figures"] = [str(f) for f in files]
    _emit(args, metrics, f"{format_table(metrics)}\nwrote {', '.join(metrics['figures'])} and "
                         f"{Path(args.out) / 'metrics.json'}")
    return EXIT_OK


def _web(args: argparse.Namespace) -> int:
    import json
    import sys

    from hmi.client import curve_options
    from hmi.web.server import Dashboard, is_loopback_host, serve

    if (args.server_key is None) != (args.client_key is None):
        raise ValueError("CURVE needs both --server-key and --client-key")
    sockopts = curve_options(args.server_key, args.client_key) if args.server_key else None
    dashboard = Dashboard(args.endpoint, args.telemetry_endpoint, host=args.host, port=args.port,
                          allow_remote=args.allow_remote, rate=args.rate, window=args.window,
                          timeout=args.timeout, sockopts=sockopts)
    if not is_loopback_host(args.host):
        print(f"warning: listening on {args.host}: anyone who can reach this port can move the robot",
              file=sys.stderr)

    def announce(url: str) -> None:
        text = f"dashboard: {url}  (daemon {args.endpoint}; Ctrl-C quits)"
        print(json.dumps({"url": url}) if args.json else text, flush=True)

    return serve(dashboard, announce)


ACTIONS = {"status": _status, "tasks": _tasks, "enable": _enable, "disable": _simple("disable"),
           "run": _run_task, "stop": _simple("stop"), "estop": _estop, "reset": _reset,
           "home": _home, "move": _move, "jog": _jog, "free-drive": _free_drive, "mode": _mode,
           "teach": _teach,
           "gains": _gains, "controller": _controller, "monitor": _monitor, "record": _record,
           "recover": _recover, "plot": _plot, "report": _report, "web": _web, "foxglove": _foxglove}
