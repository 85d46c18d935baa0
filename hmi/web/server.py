"""`itbot hmi web`: the dashboard server, an aiohttp application in the HMI process (docs/WEB.md).

Page <-> server: static files; one websocket per page that only pushes (decimated telemetry at
`rate` Hz, the daemon's status at 4 Hz, the task catalog); JSON POSTs for the commands. Server <->
daemon: `hmi.client` and `hmi.telemetry` only, so this process never loads numba. Each thread that
talks to the daemon has its own socket, so none waits behind another: the telemetry pump (reads the
whole 1 kHz stream, keeps one sample per 1/rate s), the status poller (liveness, mode, catalog), the
command worker, and the e-stop worker, which does nothing else: a slow or stuck command, a closed
websocket or a poller that believes the daemon is gone never delays an e-stop.

Commands go out under the dashboard's control lease (docs/PROTOCOL.md section 8): acquired (or
renewed) before each command, kept alive by the status poller, which carries the token, and given
back when the dashboard stops. While another client holds the lease the page gets NOT_CONTROLLER;
the e-stop needs no lease.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from aiohttp import WSCloseCode, web

from hmi.client import NO_REPLY, Client, DaemonError
from hmi.tasks import TaskParamError, check_task, reach_of
from hmi.telemetry import TelemetrySubscriber
from hmi.units import JOINT_ANGLE, web_charts
from wire.protocol import DEFAULT_COMMAND_ENDPOINT, DEFAULT_TELEMETRY_ENDPOINT, TOPIC_STATE, ProtocolError
from wire.state import MODE_NAMES

STATIC_DIR = Path(__file__).with_name("static")
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
DEFAULT_RATE = 50.0  # Hz of points sent to the page: smooth plots from a twentieth of the 1 kHz stream
DEFAULT_WINDOW = 15.0  # s of history kept, and sent to a page when it connects
POLL_PERIOD = 0.25  # s between `status` polls: how soon the page sees a lost daemon
POLL_TIMEOUT = 1.0  # s; a loopback status takes well under 1 ms, no reply in 1 s means no daemon
ESTOP_TIMEOUT = 1.0  # s; an e-stop not confirmed by then is reported at once (use the hardware one)
VIEWER_QUEUE = 200  # messages buffered per page (4 s at 50 Hz); a page further behind is disconnected
MAX_BODY = 64 * 1024  # bytes of a request body
COLUMNS = ("t", "seq", "mode", "fault", "q_ref1", "q1", "q_ref2", "q2", "err1", "err2",
           "tau1", "tau2", "fx", "fy", "fpx", "fpy")
# one point, in the display units of hmi.units.web_charts(); fp*: the patient's force, estimated
SIMPLE_COMMANDS = ("enable", "disable", "stop", "reset", "home")
# error code -> HTTP status; the others (INVALID_STATE, NOT_CONTROLLER, ...) are 409
HTTP_STATUS = {"BAD_ARGS": 400, NO_REPLY: 503, "NO_DAEMON": 503, "TIMEOUT": 504, "INTERNAL": 502,
               "BAD_MESSAGE": 502, "RATE_LIMITED": 429, "REVOKED": 403}
Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def is_loopback_host(host: str) -> bool:
    """True for "localhost" and loopback addresses (127.0.0.0/8, ::1; brackets allowed)."""
    host = host.strip().strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_host(host: str, allow_remote: bool) -> None:
    """Refuse to listen beyond loopback unless explicitly allowed, and say why (ValueError)."""
    if not allow_remote and not is_loopback_host(host):
        raise ValueError(
            f"--host {host!r} is not a loopback address. The dashboard has no login: anyone who can reach "
            "it can enable the drives and run tasks on the robot. Keep the default 127.0.0.1 and use an "
            "SSH tunnel from the other computer (ssh -L 8080:127.0.0.1:8080 THIS-HOST), or pass "
            "--allow-remote on a network you trust")


def _plain(value: Any) -> Any:
    """`value` with non-finite floats as None: JSON has no NaN and the page's JSON.parse refuses it."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _dumps(obj: Any) -> str:
    return json.dumps(_plain(obj), allow_nan=False, separators=(",", ":"))


def _num(v: Any, scale: float = 1.0) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return v * scale


def _pair(sample: Mapping[str, Any], key: str) -> list[Any]:
    v = sample.get(key)
    return v if isinstance(v, list) and len(v) == 2 else [None, None]


def to_point(sample: Mapping[str, Any]) -> list[float | int | None]:
    """One telemetry sample as a row of COLUMNS (None where a value is missing or not finite)."""
    q, q_ref, tau, force, patient = (_pair(sample, k) for k in ("q", "q_ref", "tau", "force", "f_patient"))
    ang = [_num(v, JOINT_ANGLE.scale) for v in (q_ref[0], q[0], q_ref[1], q[1])]
    err = [r - a if r is not None and a is not None else None
           for r, a in ((ang[0], ang[1]), (ang[2], ang[3]))]
    ints = [v if isinstance(v, int) and not isinstance(v, bool) else None
            for v in (sample.get("mode"), sample.get("fault"))]
    return [float(sample["t"]), int(sample["seq"]), *ints, *ang, *err,
            _num(tau[0]), _num(tau[1]), _num(force[0]), _num(force[1]), _num(patient[0]), _num(patient[1])]


class Decimator:
    """Keeps one sample per 1/rate s of daemon time (`t`), whatever the batching and the arrival
    jitter, so the page plots an even time grid; after a gap it restarts instead of bursting."""

    def __init__(self, rate: float) -> None:
        self.period = 1.0 / rate
        self.next_t: float | None = None

    def keep(self, t: float) -> bool:
        if self.next_t is None or t < self.next_t - self.period:  # first sample, or time went back
            self.next_t = t
        if t < self.next_t:
            return False
        self.next_t += self.period
        if self.next_t <= t:
            self.next_t = t + self.period
        return True


class TelemetryPump:
    """Thread reading every telemetry sample as it comes (a slow reader loses samples, docs/PROTOCOL.md
    section 4) and keeping the decimated points of the last `window` s, each with an increasing id.
    `epoch` counts daemon restarts (time going back): a restart clears the history, and the page its
    plots."""

    def __init__(self, endpoint: str, rate: float, window: float,
                 sockopts: dict[int, Any] | None = None) -> None:
        self.endpoint = endpoint
        self.sockopts = sockopts
        self.rate = rate
        self.lock = threading.Lock()
        self.points: deque[tuple[int, list]] = deque(maxlen=max(2, round(rate * window)))
        self.last_id = 0
        self.epoch = 0
        self.samples = 0
        self.gaps = 0
        self.missing = 0
        self.bad_messages = 0
        self.last_recv = -math.inf  # time.monotonic()
        self._decimator = Decimator(rate)
        self._last_t: float | None = None
        self._arrivals: deque[tuple[float, int]] = deque()  # (time, samples) over the last second
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="itbot-web-telemetry", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.ident is not None:  # started
            self._thread.join(5.0)

    def _run(self) -> None:
        with TelemetrySubscriber(self.endpoint, (TOPIC_STATE,), rcvhwm=20_000, sockopts=self.sockopts) as sub:
            while not self._stop.is_set():
                try:
                    msg = sub.recv(100)
                except ProtocolError:  # counted in sub.bad_messages; the next message may be fine
                    msg = None
                with self.lock:
                    self.bad_messages = sub.bad_messages
                    if msg is not None and msg.samples:
                        self._take(msg.samples, time.monotonic())
                        self.gaps, self.missing = sub.tracker.gaps, sub.tracker.missing

    def _take(self, samples: list[dict[str, Any]], now: float) -> None:
        self.last_recv = now
        self.samples += len(samples)
        self._arrivals.append((now, len(samples)))
        for s in samples:
            t = float(s["t"])
            if self._last_t is not None and t < self._last_t:  # the daemon restarted: a new time line
                self.epoch += 1
                self.points.clear()
                self._decimator = Decimator(self.rate)
            self._last_t = t
            if self._decimator.keep(t):
                self.last_id += 1
                self.points.append((self.last_id, to_point(s)))

    def since(self, after: int, upto: int | None = None) -> tuple[int, int, list[list]]:
        """(epoch, newest id, the points with after < id <= upto, oldest first)."""
        with self.lock:
            out = []
            for i, p in reversed(self.points):
                if i <= after:
                    break
                if upto is None or i <= upto:
                    out.append(p)
            out.reverse()
            return self.epoch, self.last_id, out

    def info(self, now: float) -> dict[str, Any]:
        """Counters for the page: samples, samples/s, gaps and lost samples, restarts, age (s)."""
        with self.lock:
            while self._arrivals and self._arrivals[0][0] < now - 1.0:
                self._arrivals.popleft()
            age = now - self.last_recv if math.isfinite(self.last_recv) else None
            return {"samples": self.samples, "rate_hz": sum(n for _, n in self._arrivals), "gaps": self.gaps,
                    "missing": self.missing, "restarts": self.epoch, "bad_messages": self.bad_messages,
                    "age_s": age}


class DaemonLink:
    """Thread polling `status` every `period` s on its own socket: whether the daemon answers (the
    page greys its commands while it does not), its mode and statistics, and its configuration (task
    catalog, link lengths), fetched again after a reconnection or a restart (its clock went back), since
    another daemon may differ. Reconnection is automatic: `hmi.client` re-creates its socket after every
    timeout."""

    def __init__(self, endpoint: str, period: float = POLL_PERIOD, timeout: float = POLL_TIMEOUT,
                 sockopts: dict[int, Any] | None = None) -> None:
        self.period = period
        self.client = Client(endpoint, timeout, name=f"hmi-web-status-{os.getpid()}", sockopts=sockopts)
        self.lock = threading.Lock()
        self.connected = False
        self.error: str | None = "not connected yet"
        self.status: dict[str, Any] | None = None
        self.config: dict[str, Any] | None = None
        self.config_version = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="itbot-web-status", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.ident is not None:  # started
            self._thread.join(POLL_TIMEOUT * 2 + 5.0)

    def poke(self) -> None:
        """Poll now (after a command, so the page shows the new mode without waiting)."""
        self._wake.set()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._poll()
                self._wake.wait(self.period)
                self._wake.clear()
        finally:
            self.client.close()

    def _poll(self) -> None:
        try:
            status = self.client.status()
            t, last_t = status.get("t"), (self.status or {}).get("t")
            restarted = isinstance(t, (int, float)) and isinstance(last_t, (int, float)) and t < last_t
            fetch = not self.connected or self.config is None or restarted
            config = self.client.get_config() if fetch else None
        except DaemonError as exc:
            with self.lock:
                self.connected, self.error = False, f"{exc.code}: {exc.message}"
            return
        with self.lock:
            if config is not None:
                self.config = config
                self.config_version += 1
            self.connected, self.error, self.status = True, None, status

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            return {"connected": self.connected, "error": self.error, "status": self.status}


def _reply(status: int, body: Mapping[str, Any]) -> web.Response:
    return web.json_response(body, status=status, dumps=_dumps, headers={"Cache-Control": "no-store"})


def _error(status: int, code: str, message: str) -> web.Response:
    return _reply(status, {"ok": False, "error": {"code": code, "message": message}})


class _Viewer:
    """One connected page: its websocket and the queue of messages still to send to it."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.queue: asyncio.Queue[str] = asyncio.Queue(VIEWER_QUEUE)

    async def send_loop(self) -> None:
        try:
            while True:
                await self.ws.send_str(await self.queue.get())
        except ConnectionError:  # the page went away; its handler sees the close and cleans up
            pass


class Dashboard:
    """The dashboard server: `await start()` (returns the URL), `await stop()`; `serve()` runs one
    until Ctrl-C. Raises ValueError for a non-loopback host without `allow_remote`."""

    def __init__(self, endpoint: str = DEFAULT_COMMAND_ENDPOINT,
                 telemetry_endpoint: str = DEFAULT_TELEMETRY_ENDPOINT, *, host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, allow_remote: bool = False, rate: float = DEFAULT_RATE,
                 window: float = DEFAULT_WINDOW, timeout: float = 2.0,
                 sockopts: dict[int, Any] | None = None) -> None:
        check_host(host, allow_remote)
        if not 1.0 <= rate <= 100.0:
            raise ValueError(f"--rate {rate:g}: must be in [1, 100] Hz")
        if not 2.0 <= window <= 120.0:
            raise ValueError(f"--window {window:g}: must be in [2, 120] s")
        if not 0 <= port <= 65535:
            raise ValueError(f"--port {port}: must be in [0, 65535] (0: any free port)")
        self.endpoint, self.telemetry_endpoint = endpoint, telemetry_endpoint
        self.host, self.port, self.allow_remote = host, port, allow_remote
        self.rate, self.window = rate, window
        self.url: str | None = None
        self.pump = TelemetryPump(telemetry_endpoint, rate, window, sockopts)
        self.link = DaemonLink(endpoint, sockopts=sockopts)
        self._commands = Client(endpoint, timeout, name=f"hmi-web-{os.getpid()}", sockopts=sockopts)
        self._estop = Client(endpoint, ESTOP_TIMEOUT, name=f"hmi-web-estop-{os.getpid()}", sockopts=sockopts)
        self._command_worker = ThreadPoolExecutor(1, thread_name_prefix="itbot-web-command")
        self._estop_worker = ThreadPoolExecutor(1, thread_name_prefix="itbot-web-estop")
        self._estop_pending: asyncio.Future | None = None
        self._viewers: set[_Viewer] = set()
        self._closing: set[asyncio.Task] = set()  # closes of stalled pages, referenced until done
        self._sent_id = 0  # newest point id pushed to the pages
        self._runner: web.AppRunner | None = None
        self._broadcaster: asyncio.Task | None = None
        self._stopped = False

    # --- HTTP ----------------------------------------------------------------------------------
    def make_app(self) -> web.Application:
        """The aiohttp application: page, static files, websocket, state and command endpoints."""
        app = web.Application(middlewares=[self._guard], client_max_size=MAX_BODY)
        app.add_routes([
            web.get("/", self._index),
            web.get("/ws", self._websocket),
            web.get("/api/state", self._state),
            web.post("/api/estop", self._estop_handler),
            web.post("/api/start", self._start_handler),
            web.post("/api/{cmd:" + "|".join(SIMPLE_COMMANDS) + "}", self._simple_handler),
            web.static("/static", STATIC_DIR),
        ])
        return app

    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """Other web sites open in the same browser must neither command the robot (a cross-site POST)
        nor read it through a DNS name pointed at 127.0.0.1 (DNS rebinding)."""
        if not self.allow_remote and not is_loopback_host(request.url.host or ""):
            return _error(403, "FORBIDDEN", f"Host {request.host!r}: this dashboard answers to loopback "
                                            "names only (start it with --allow-remote to change that)")
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            return _error(403, "FORBIDDEN", f"requests from pages of {origin} are not accepted")
        if request.method == "POST" and request.content_type != "application/json":
            return _error(415, "BAD_REQUEST", "commands are JSON: Content-Type must be application/json")
        return await handler(request)

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    async def _state(self, request: web.Request) -> web.Response:
        return _reply(200, self._state_message())

    async def _estop_handler(self, request: web.Request) -> web.Response:
        """The e-stop's own path: straight to the dedicated e-stop connection, whatever the poller
        believes (the daemon accepts estop in every mode). Presses while one is in flight share it."""
        t0 = time.perf_counter()
        if self._estop_pending is None or self._estop_pending.done():
            self._estop_pending = asyncio.get_running_loop().run_in_executor(
                self._estop_worker, self._estop.estop, "web dashboard E-STOP button")
        try:
            result = await asyncio.shield(self._estop_pending)
        except DaemonError as exc:
            return _error(HTTP_STATUS.get(exc.code, 409), exc.code,
                          f"not confirmed by the daemon ({exc.message}); use the hardware e-stop")
        finally:
            self.link.poke()
        return _reply(200, {"ok": True, "cmd": "estop", "result": result,
                            "ms": round((time.perf_counter() - t0) * 1e3, 2)})

    async def _simple_handler(self, request: web.Request) -> web.Response:
        cmd = request.match_info["cmd"]
        if cmd == "home":  # planned in the daemon before it answers: the client's planning timeout
            return await self._command(cmd, self._commands.home)
        return await self._command(cmd, lambda: self._commands.call(cmd))

    async def _start_handler(self, request: web.Request) -> web.Response:
        """Start a task after checking its parameters against the daemon's catalog (hmi.tasks), so
        the therapist gets the catalog's message (name, unit, range) before anything is sent."""
        try:
            text = await request.text()
            body = json.loads(text) if text.strip() else {}
        except (ValueError, RecursionError):
            return _error(400, "BAD_REQUEST", "the body is not valid JSON")
        task = body.get("task") if isinstance(body, dict) else None
        params = body.get("params", {}) if isinstance(body, dict) else None
        if not isinstance(task, str) or not isinstance(params, dict) or set(body) - {"task", "params"}:
            return _error(400, "BAD_REQUEST", 'expected {"task": NAME, "params": {NAME: VALUE, ...}}')
        config = self.link.config
        if not self.link.connected or config is None:
            return self._no_daemon()
        try:
            checked = check_task(config.get("tasks", {}), task, params, reach_of(config))
        except TaskParamError as exc:
            return _error(400, "BAD_ARGS", str(exc))
        return await self._command("start", lambda: self._commands.start(task, **checked))

    def _no_daemon(self) -> web.Response:
        return _error(503, "NO_DAEMON", f"no RT daemon answers at {self.endpoint} ({self.link.error}); "
                                        "commands are disabled until it is back")

    def _as_controller(self, call: Callable[[], Any]) -> Any:
        """Acquire or renew the lease (NOT_CONTROLLER while another client holds it), then `call`;
        the status poller carries the token from then on, which keeps the lease alive."""
        self._commands.acquire_lease()
        self.link.client.lease = self._commands.lease
        return call()

    async def _command(self, cmd: str, call: Callable[[], Any]) -> web.Response:
        """Run one daemon command on the command worker; the daemon's refusal becomes the reply."""
        if not self.link.connected:
            return self._no_daemon()
        try:
            loop = asyncio.get_running_loop()
            result = await loop.run_in_executor(self._command_worker, self._as_controller, call)
        except DaemonError as exc:
            return _error(HTTP_STATUS.get(exc.code, 409), exc.code, exc.message)
        finally:
            self.link.poke()
        return _reply(200, {"ok": True, "cmd": cmd, "result": result})

    # --- websocket -----------------------------------------------------------------------------
    def _state_message(self) -> dict[str, Any]:
        return {"type": "state", "endpoint": self.endpoint, **self.link.snapshot(),
                "telemetry": self.pump.info(time.monotonic())}

    def _config_message(self) -> dict[str, Any]:
        config = self.link.config or {}
        return {"type": "config", "version": self.link.config_version, "tasks": config.get("tasks"),
                "reach": reach_of(config) if config else None}

    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        """Push-only: hello, config, state and the history first, then frames and states."""
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        viewer = _Viewer(ws)
        epoch, _, history = self.pump.since(0, self._sent_id)  # the next broadcast sends the rest
        for msg in ({"type": "hello", "columns": COLUMNS, "charts": web_charts(), "modes": MODE_NAMES,
                     "rate": self.rate, "window": self.window}, self._config_message(), self._state_message(),
                    {"type": "history", "epoch": epoch, "points": history}):
            viewer.queue.put_nowait(_dumps(msg))
        self._viewers.add(viewer)
        sender = asyncio.create_task(viewer.send_loop())
        try:
            async for _ in ws:  # the page sends nothing that acts: commands are POSTs
                pass
        finally:
            self._viewers.discard(viewer)
            sender.cancel()
        return ws

    def _push(self, text: str) -> None:
        for viewer in list(self._viewers):
            try:
                viewer.queue.put_nowait(text)
            except asyncio.QueueFull:  # a stalled page: drop it, it reconnects and gets the history
                self._viewers.discard(viewer)
                close = viewer.ws.close(code=WSCloseCode.TRY_AGAIN_LATER, message=b"too slow")
                task = asyncio.create_task(close)
                self._closing.add(task)
                task.add_done_callback(self._closing.discard)

    async def _broadcast(self) -> None:
        period = 1.0 / self.rate
        next_frame = next_state = time.monotonic()
        config_version = self.link.config_version
        while True:
            next_frame = max(next_frame + period, time.monotonic())  # absolute deadlines: no drift
            await asyncio.sleep(next_frame - time.monotonic())
            epoch, newest, points = self.pump.since(self._sent_id)
            self._sent_id = newest
            if points:
                frame = {"type": "frame", "epoch": epoch, "points": points, "ts": time.time() * 1e3}
                self._push(_dumps(frame))
            if self.link.config_version != config_version:
                config_version = self.link.config_version
                self._push(_dumps(self._config_message()))
            if time.monotonic() >= next_state:
                next_state += POLL_PERIOD
                self._push(_dumps(self._state_message()))

    # --- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> str:
        """Start the threads and listen; returns the dashboard's URL. OSError if the port is taken."""
        self.pump.start()
        self.link.start()
        self._runner = web.AppRunner(self.make_app(), access_log=None, handle_signals=False)
        try:
            await self._runner.setup()
            await web.TCPSite(self._runner, self.host, self.port).start()
        except BaseException:
            await self.stop()
            raise
        port = self._runner.addresses[0][1]
        host = f"[{self.host}]" if ":" in self.host else self.host
        self.url = f"http://{host}:{port}/"
        self._broadcaster = asyncio.create_task(self._broadcast())
        return self.url

    async def stop(self) -> None:
        """Close the pages, stop listening, stop the threads, close the sockets; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        if self._broadcaster is not None:
            self._broadcaster.cancel()
        for viewer in list(self._viewers):
            await viewer.ws.close(code=WSCloseCode.GOING_AWAY, message=b"server shutdown")
        if self._runner is not None:
            await self._runner.cleanup()
        self.pump.stop()
        self.link.stop()
        for worker in (self._command_worker, self._estop_worker):
            worker.shutdown(wait=True, cancel_futures=True)
        self._commands.close()
        self._estop.close()


def serve(dashboard: Dashboard, announce: Callable[[str], None] = print) -> int:
    """Run `dashboard` until Ctrl-C, SIGTERM or SIGHUP (a closed SSH session), then shut it down
    cleanly; `announce(url)` once it listens. Returns 0."""

    async def main() -> None:
        loop = asyncio.get_running_loop()
        done = asyncio.Event()
        ends = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        for s in ends:
            loop.add_signal_handler(s, done.set)
        try:
            announce(await dashboard.start())
            await done.wait()
        finally:
            await dashboard.stop()
            for s in ends:
                loop.remove_signal_handler(s)

    asyncio.run(main())
    return 0
