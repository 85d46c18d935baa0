"""`itbot hmi web` against a real `itbot rt --plant virtual`, driven through headless Chromium.

The web server runs as the user starts it (`python -m itbot hmi web ...`, a subprocess); the page is
driven by Playwright in Debian's /usr/bin/chromium (Playwright's own browser download does not work
here). Without chromium or playwright the browser tests skip and say why; the server API, e-stop
endpoint, no-numba and loopback tests always run. Screenshots of the running dashboard and of a lost
daemon are saved to out/test-artifacts/dashboard.png and dashboard-daemon-lost.png.
"""

from __future__ import annotations

import asyncio
import importlib.util
import itertools
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

pytest.importorskip("aiohttp", reason="the web dashboard needs aiohttp (a dependency in pyproject.toml)")

from test_hmi_e2e import REST_Q0, enabled, latest_sample  # noqa: E402

from hmi.client import Client  # noqa: E402
from hmi.launch import DaemonProcess, free_tcp_endpoint  # noqa: E402
from hmi.web.server import COLUMNS, Decimator, check_host, is_loopback_host, to_point  # noqa: E402
from itbot.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "out" / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
needs_daemon = pytest.mark.skipif(importlib.util.find_spec("rtd.daemon") is None,
                                  reason="the RT daemon is not part of this build")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)
    return value


def api(url: str, path: str, body: object = None, headers: dict | None = None,
        method: str | None = None) -> tuple[int, dict]:
    """(HTTP status, JSON body) of one request; a body means POST as JSON."""
    data = None if body is None else json.dumps(body).encode()
    hdrs = {"Content-Type": "application/json"} if body is not None else {}
    req = urllib.request.Request(url.rstrip("/") + path, data=data, headers={**hdrs, **(headers or {})},
                                 method=method)
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


class WebServer:
    """`python -m itbot hmi web` on a free port, as a user starts it; stopped with SIGTERM."""

    def __init__(self, endpoint: str, telemetry_endpoint: str, log: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        self._log = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "itbot", "hmi", "web", "--port", str(self.port), "--endpoint", endpoint,
             "--telemetry-endpoint", telemetry_endpoint], stdin=subprocess.DEVNULL, stdout=self._log,
            stderr=subprocess.STDOUT, cwd=ROOT)
        self.log = log

        def up() -> bool:
            assert self.proc.poll() is None, log.read_text()
            try:
                return api(self.url, "/api/state")[0] == 200
            except OSError:
                return False

        wait_until(up, 30.0, "the web server")

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(15)
        finally:
            self._log.close()


def start_daemon(where: Path, **endpoints: str) -> DaemonProcess:
    config = where / "rt.toml"  # these tests are about the HMI: a loaded test machine must not trip, and
    # an arm without torque (IDLE, ESTOP) must not fall (docs/STATE_MACHINE.md), so tests can disable it
    config.write_text('[robot]\nmounting = "horizontal"\n\n[safety]\nmissed_deadlines = 1000\n'
                      'watchdog_gap = 2.0\n')
    d = DaemonProcess("virtual", ["--plant-opt", f"q0={REST_Q0}", "--config", str(config), "--quiet"],
                      log_path=where / "daemon.log", **endpoints)
    d.start(300)
    with Client(d.command_endpoint, 2.0) as c:
        c.enable()
    return d


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = start_daemon(tmp_path_factory.mktemp("web-daemon"))
    yield d
    assert d.stop() == 0


@pytest.fixture(scope="module")
def web(daemon, tmp_path_factory):
    server = WebServer(daemon.command_endpoint, daemon.telemetry_endpoint,
                       tmp_path_factory.mktemp("web") / "web.log")
    yield server
    assert server.stop() == 0, server.log.read_text()  # SIGTERM: a clean shutdown


@pytest.fixture
def client(daemon):
    with Client(daemon.command_endpoint, 2.0, telemetry_endpoint=daemon.telemetry_endpoint) as c:
        yield c


def at_rest(c: Client) -> None:
    """ENABLED with the handle at the tasks' start point (0.15, 0.25) m, where the daemon starts it:
    tasks start where the arm is, and one elsewhere can fail for another reason than a test checks."""
    enabled(c)
    x = latest_sample(c)["x"]
    assert math.hypot(x[0] - 0.15, x[1] - 0.25) < 0.01, f"the arm is not at rest: x = {x} m"


# --- without a browser: always run ---------------------------------------------------------------
def test_loopback_only_unless_explicitly_allowed(capsys):
    for host in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"):
        assert is_loopback_host(host)
        check_host(host, allow_remote=False)
    for host in ("0.0.0.0", "::", "", "192.168.1.10", "10.0.0.1", "example.org"):
        assert not is_loopback_host(host)
        with pytest.raises(ValueError, match="not a loopback address"):
            check_host(host, allow_remote=False)
        check_host(host, allow_remote=True)  # the user's explicit choice
    assert main(["hmi", "web", "--host", "0.0.0.0", "--port", str(free_port())]) == 2
    err = capsys.readouterr().err
    assert "not a loopback address" in err and "no login" in err and "--allow-remote" in err
    assert "ssh -L" in err


def test_decimation_and_points():
    dec = Decimator(50.0)
    kept = [i for i in range(1000) if dec.keep(i * 0.001)]  # 1 s at 1 kHz
    assert len(kept) == 50 and kept[:3] == [0, 20, 40]
    assert dec.keep(5.0) and not dec.keep(5.001)  # after a gap: restart, no burst of points
    assert dec.keep(0.5)  # time went back (a daemon restart): restart too
    sample = {"t": 1.5, "seq": 7, "mode": 2, "fault": 0, "q": [0.1, float("nan")], "q_ref": [0.2, 0.3],
              "tau": [1.0, -1.0], "force": [0.5, 0.25]}
    p = dict(zip(COLUMNS, to_point(sample), strict=True))
    assert p["t"] == 1.5 and p["seq"] == 7 and p["mode"] == 2
    assert p["q_ref1"] == pytest.approx(11.459, abs=1e-3) and p["err1"] == pytest.approx(5.7296, abs=1e-4)
    assert p["q2"] is None and p["err2"] is None  # NaN: JSON has none, the page shows a gap
    assert (p["tau1"], p["tau2"], p["fx"], p["fy"]) == (1.0, -1.0, 0.5, 0.25)


def test_web_process_loads_no_numba():
    """The whole `itbot hmi web` process, after serving the page and the state: no numba in it."""
    port = free_port()
    code = f"""
import json, os, signal, sys, threading, time, urllib.request
from itbot.cli import main

def probe():
    for _ in range(400):
        try:
            for path in ("/", "/static/app.js", "/api/state"):
                urllib.request.urlopen("http://127.0.0.1:{port}" + path, timeout=1).read()
            break
        except OSError:
            time.sleep(0.05)
    os.kill(os.getpid(), signal.SIGTERM)

threading.Thread(target=probe, daemon=True).start()
rc = main(["hmi", "web", "--port", "{port}", "--endpoint", "{free_tcp_endpoint()}",
           "--telemetry-endpoint", "{free_tcp_endpoint()}"])
bad = ("numba", "llvmlite", "rt_core.tasks", "rt_core.telemetry", "rtd.daemon")
loaded = [m for m in bad if m in sys.modules]
print(json.dumps({{"rc": rc, "loaded": loaded, "aiohttp": "aiohttp" in sys.modules}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result == {"rc": 0, "loaded": [], "aiohttp": True}


def test_estop_and_commands_without_a_daemon(tmp_path):
    server = WebServer(free_tcp_endpoint(), free_tcp_endpoint(), tmp_path / "web.log")
    try:
        state = wait_until(lambda: (s := api(server.url, "/api/state")[1])["error"] != "not connected yet"
                           and s, 10.0, "the first status poll")
        assert state["connected"] is False and "NO_REPLY" in state["error"]
        status, body = api(server.url, "/api/estop", {})  # always tried, and the answer is honest
        assert status == 503 and body["error"]["code"] == "NO_REPLY"
        assert "not confirmed" in body["error"]["message"] and "hardware e-stop" in body["error"]["message"]
        status, body = api(server.url, "/api/enable", {})  # commands: refused at once
        assert status == 503 and body["error"]["code"] == "NO_DAEMON"
    finally:
        assert server.stop() == 0


# --- against the module's daemon; the e-stop tests have daemons of their own (`fresh`) ---------------
@needs_daemon
def test_api_commands_and_task_checks(web, client):
    at_rest(client)
    state = wait_until(lambda: (s := api(web.url, "/api/state")[1])["status"]["mode"] == "ENABLED" and s,
                       5.0, "the polled status to say ENABLED")  # polled every 0.25 s
    assert state["connected"] and state["error"] is None and state["telemetry"]["samples"] > 0
    before = latest_sample(client)
    refused = [({"move_time": "0.1"}, "BAD_ARGS", "must be in [0.5, 60.0] s"),  # hmi.tasks, in the server
               ({"bogus": "1"}, "BAD_ARGS", "unknown parameter 'bogus'"),
               ({"x1": "0.45", "move_time": "0.5"}, "BAD_ARGS", "joint 1 velocity")]  # the daemon's check
    for params, code, words in refused:
        status, body = api(web.url, "/api/start", {"task": "simple", "params": params})
        assert status == 400 and body["error"]["code"] == code and words in body["error"]["message"], body
    assert api(web.url, "/api/start", {"task": "simple", "params": []})[0] == 400
    st = client.status()
    assert st["mode"] == "ENABLED" and st["task"] is None
    assert latest_sample(client)["q_ref"] == before["q_ref"]  # nothing moved
    status, body = api(web.url, "/api/reset", {})
    assert status == 409 and body["error"]["code"] == "INVALID_STATE"
    status, body = api(web.url, "/api/start", {"task": "simple", "params": {"move_time": "1", "dwell": "0"}})
    assert status == 200 and body["result"]["mode"] == "RUNNING", body
    assert client.status()["mode"] == "RUNNING"
    status, body = api(web.url, "/api/stop", {})
    assert status == 200 and body["result"]["mode"] in ("STOPPING", "ENABLED")
    assert client.wait_mode(("ENABLED",), 10.0)["mode"] == "ENABLED"


@needs_daemon
def test_requests_from_other_sites_are_refused(web, client):
    enabled(client)
    host = f"127.0.0.1:{web.port}"
    for path in ("/api/estop", "/api/disable"):  # a page elsewhere must not drive the robot (CSRF)
        status, body = api(web.url, path, {}, headers={"Origin": "http://evil.example"})
        assert status == 403 and body["error"]["code"] == "FORBIDDEN"
    status, _ = api(web.url, "/api/disable", {}, headers={"Content-Type": "text/plain"})  # a plain form post
    assert status == 415
    status, _ = api(web.url, "/api/state", headers={"Host": f"evil.example:{web.port}"})  # DNS rebinding
    assert status == 403
    status, _ = api(web.url, "/ws", headers={"Origin": "http://evil.example", "Connection": "Upgrade",
                                             "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
                                             "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})
    assert status == 403
    status, _ = api(web.url, "/api/state", headers={"Origin": f"http://{host}"})  # the page itself
    assert status == 200
    assert client.status()["mode"] == "ENABLED"


@needs_daemon
def test_websocket_stream(web, client):
    """What the page receives: hello, catalog, state, history, then frames decimated to 50 Hz of
    daemon time with increasing seq and no gaps."""
    import aiohttp

    enabled(client)

    async def listen() -> tuple[dict, list, dict]:
        kinds: dict[str, dict] = {}  # the first message of each type, in order of arrival
        frames, state = [], {}
        async with aiohttp.ClientSession() as session, session.ws_connect(web.url + "ws") as ws:
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                msg = json.loads((await ws.receive(timeout=5)).data)
                kinds.setdefault(msg["type"], msg)
                if msg["type"] == "state":
                    state = msg
                if msg["type"] == "frame":
                    frames.append(msg)
        return kinds, frames, state

    with ThreadPoolExecutor(1) as pool:  # its own event loop, whatever the browser tests run
        kinds, frames, state = pool.submit(asyncio.run, listen()).result(30)
    assert list(kinds)[:4] == ["hello", "config", "state", "history"]
    assert kinds["hello"]["columns"] == list(COLUMNS) and kinds["hello"]["rate"] == 50.0
    assert "simple" in kinds["config"]["tasks"]["tasks"]
    assert kinds["config"]["reach"] == pytest.approx([0.05, 0.55])
    assert state["connected"] and state["status"]["mode"] == "ENABLED"
    assert kinds["history"]["points"]  # a page that connects sees the recent past at once
    points = [p for f in frames for p in f["points"]]
    seq = [p[1] for p in points]
    t = [p[0] for p in points]
    assert len(frames) > 3 and seq == sorted(seq) and len(set(seq)) == len(seq)
    steps = [b - a for a, b in zip(t, t[1:], strict=False)]
    assert steps and min(steps) > 0  # one point per 20 ms of daemon time (50 Hz); a loaded machine can
    assert statistics.median(steps) == pytest.approx(0.020, abs=5e-4), steps  # stall a cycle or two
    assert state["telemetry"]["gaps"] == 0


# --- in the browser ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"no {CHROMIUM}: install Debian's chromium and chromium-driver (.ci/run does) "
                    "to run the browser tests")
    sync_api = pytest.importorskip("playwright.sync_api", reason="Python playwright is not installed "
                                   "(test dependency; the browser is Debian's chromium)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)  # a fresh temporary profile
        yield b
        b.close()


def open_dashboard(browser, url: str, wait_live: bool = True, viewport: tuple[int, int] = (1600, 1000)):
    page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    page.set_default_timeout(10_000)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.errors = errors
    page.goto(url)
    if wait_live:
        page.wait_for_function("() => window.itbotDash && itbotDash.wsOpen && itbotDash.connected "
                               "&& itbotDash.data.t.length > 5")
    return page


def wait_text(page, selector: str, words: str) -> str:
    """The element's text once it contains `words` (within the page's default timeout)."""
    page.wait_for_function("([sel, words]) => document.querySelector(sel).textContent.includes(words)",
                           arg=[selector, words])
    return page.text_content(selector)


def dash(page, expr: str):
    return page.evaluate(f"() => itbotDash.{expr}")


@needs_daemon
def test_page_plots_update_from_the_daemon(browser, web, client):
    enabled(client)
    page = open_dashboard(browser, web.url)
    try:
        seq0, t0 = int(page.text_content("#seq")), dash(page, "charts[0].u.data[0].at(-1)")
        page.wait_for_function(f"() => +document.querySelector('#seq').textContent > {seq0 + 200}")
        # the newest plotted time advances (the point count stops growing once the window is full)
        page.wait_for_function(f"() => itbotDash.charts.every(c => c.u.data[0].at(-1) > {t0 + 0.2})")
        assert page.text_content("#mode") == "ENABLED"
        assert page.is_hidden("#banner-daemon") and page.is_hidden("#banner-ws")
        assert page.is_hidden("#banner-fault") and page.is_hidden("#banner-telemetry")
        assert page.text_content("#gaps") == "0" and page.text_content("#late-p99").endswith("s")
        assert page.is_enabled("#btn-disable") and page.is_disabled("#btn-enable")
        assert page.errors == []
    finally:
        page.close()


@needs_daemon
def test_refused_task_parameters_show_the_message_and_nothing_moves(browser, web, client):
    at_rest(client)
    page = open_dashboard(browser, web.url)
    try:
        before = latest_sample(client)
        page.select_option("#task-select", "simple")
        for fill, words in (({"move_time": "0.1"}, "must be in [0.5, 60.0] s"),  # hmi.tasks
                            ({"move_time": "0.5", "x1": "0.45"}, "joint 1 velocity")):  # the daemon
            for name, value in fill.items():
                page.fill(f"#param-{name}", value)
            page.click("#btn-run")
            assert "BAD_ARGS" in wait_text(page, "#message", words)
            assert "error" in page.get_attribute("#message", "class")
        st = client.status()
        assert st["mode"] == "ENABLED" and st["task"] is None
        assert latest_sample(client)["q_ref"] == before["q_ref"]
    finally:
        page.close()


RECTS = """() => {
    const box = (e) => { const r = e.getBoundingClientRect();
                         return {top: r.top, bottom: r.bottom, left: r.left, right: r.right}; };
    const all = (sel) => [...document.querySelectorAll(sel)];
    return {boxes: Object.fromEntries(all('#charts .chart, #message, #estop-box').map((e) => [e.id, box(e)])),
            fields: all('header .field').map(box)};
}"""


def overlap(a: dict, b: dict) -> bool:
    return (a["left"] < b["right"] and b["left"] < a["right"]
            and a["top"] < b["bottom"] and b["top"] < a["bottom"])


@needs_daemon
def test_at_1400x900_every_plot_and_the_refusal_are_on_screen(browser, web, client):
    """The layout of a common laptop screen: five plots, the readout and a long refusal all visible
    without scrolling, nothing under the E-STOP; header fields apart; the resting error plot keeps a
    sensible range; the force row has its own headings; the missed counter explains itself."""
    at_rest(client)
    page = open_dashboard(browser, web.url, viewport=(1400, 900))
    try:
        page.select_option("#task-select", "simple")
        page.fill("#param-move_time", "0.5")
        page.fill("#param-x1", "0.45")  # refused by the daemon, with its long message
        page.click("#btn-run")
        message = wait_text(page, "#message", "joint 1 velocity")
        assert "BAD_ARGS" in message
        page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        layout = page.evaluate(RECTS)
        rects = layout["boxes"]
        charts = [k for k in rects if k.startswith("chart-")]
        assert len(charts) == 5
        for key in [*charts, "message"]:
            r = rects[key]
            assert r["top"] >= 0 and r["bottom"] <= 900 and r["left"] >= 0 and r["right"] <= 1400, (key, r)
            assert not overlap(r, rects["estop-box"]), key
        for key in charts:  # the plot itself, not just its frame
            canvas = page.eval_on_selector(f"#{key} canvas", "e => e.getBoundingClientRect().bottom")
            assert canvas <= 900, (key, canvas)
        fields = layout["fields"]  # task, controller, brakes, therapy
        assert len(fields) == 4
        for left, right in itertools.pairwise(fields):  # "task simple 73 %", "controller ..." apart
            assert right["left"] - left["right"] >= 16 or right["top"] >= left["bottom"], (left, right)
        assert page.text_content("#task-name") == "none"
        assert page.text_content("#controller").startswith("fbc")
        assert page.text_content("#therapy") == "passive"  # the daemon's therapy mode (docs/THERAPY.md)
        span = dash(page, "charts[2].u.scales.y.max - itbotDash.charts[2].u.scales.y.min")
        assert 0.4 <= span <= 1.0, span  # at rest: one hall count (0.075 deg) must not fill the plot
        assert dash(page, "charts[2].u.axes[1]._splits.length") >= 2  # more than a lone "0" tick
        head = page.eval_on_selector_all("#now-force-head td", "cells => cells.map(c => c.textContent)")
        assert head[:2] == ["x (N)", "y (N)"]
        assert "1 ms" in page.get_attribute("#missed", "title")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-1400x900.png"))
        assert page.errors == []
    finally:
        page.close()


@needs_daemon
def test_buttons_drive_the_daemon_and_screenshot(browser, web, client):
    at_rest(client)
    page = open_dashboard(browser, web.url)
    try:
        page.select_option("#task-select", "simple")
        page.fill("#param-move_time", "3")  # 6.6 s: still running after a full-page screenshot under load
        page.fill("#param-dwell", "0.3")
        page.click("#btn-run")
        assert client.wait_mode(("RUNNING",), 5.0)["mode"] == "RUNNING", page.text_content("#message")
        page.wait_for_function("() => itbotDash.mode === 'RUNNING'")
        wait_text(page, "#message", "start: mode RUNNING")  # the reply may come after the telemetry's mode
        time.sleep(2.0)  # some motion in the plots
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)
        page.click("#btn-stop")
        assert client.wait_mode(("ENABLED",), 10.0)["mode"] == "ENABLED"
        page.click("#btn-home")  # back to the rest pose
        page.wait_for_function("() => itbotDash.status && itbotDash.status.task === 'home'")
        assert client.wait_mode(("ENABLED",), 15.0)["mode"] == "ENABLED"
        page.click("#btn-disable")  # waits until the page has seen ENABLED and enabled the button
        assert client.wait_mode(("IDLE",), 5.0)["mode"] == "IDLE"
        # the page says what is happening and what to type, as `itbot hmi status` does
        # IDLE comes first with the brakes still engaging (the disable's tail), then they hold the arm
        page.wait_for_function("() => document.querySelector('#notice-what').textContent.startsWith('IDLE')")
        page.wait_for_function("() => document.querySelector('#notice-what').textContent"
                               ".includes('the holding brakes hold the arm')", timeout=5000)
        assert page.text_content("#notice-what").startswith("IDLE")
        assert page.text_content("#notice-fix").startswith("next: itbot hmi enable")
        page.click("#btn-enable")
        assert client.wait_mode(("ENABLED",), 10.0)["mode"] == "ENABLED"
        assert page.errors == []
    finally:
        page.close()


@pytest.fixture
def fresh(tmp_path):
    """A daemon of its own, ENABLED at rest, with its own web server: each e-stop test starts from a
    known state, whatever the one before left."""
    d = start_daemon(tmp_path)
    server = WebServer(d.command_endpoint, d.telemetry_endpoint, tmp_path / "web.log")
    try:
        with Client(d.command_endpoint, 2.0, telemetry_endpoint=d.telemetry_endpoint) as c:
            c.wait_mode(("ENABLED",), 10.0)
            yield server, c
    finally:
        assert server.stop() == 0
        d.stop()


def run_task(c: Client) -> None:
    """A slow task: the e-stop is tested while the robot moves."""
    c.start("simple", move_time=5.0)
    assert c.status()["mode"] == "RUNNING"


@needs_daemon
def test_estop_endpoint(fresh):
    server, client = fresh
    run_task(client)
    status, body = api(server.url, "/api/estop", {})
    assert status == 200 and body["result"]["mode"] == "ESTOP"
    st = client.status()
    assert st["mode"] == "ESTOP" and st["estop"]["reason"] == "web dashboard E-STOP button"


@needs_daemon
def test_estop_button_and_reset(browser, fresh):
    server, client = fresh
    page = open_dashboard(browser, server.url)
    try:
        assert page.is_visible("#estop") and page.is_enabled("#estop")
        assert page.eval_on_selector("#estop", "e => e.getBoundingClientRect().width") >= 150  # large
        assert page.eval_on_selector("#estop-box", "e => getComputedStyle(e).position") == "fixed"
        run_task(client)
        page.wait_for_function("() => itbotDash.mode === 'RUNNING'")
        page.click("#estop")
        assert client.wait_mode(("ESTOP",), 5.0)["mode"] == "ESTOP"
        text = wait_text(page, "#estop-status", "CONFIRMED")
        assert "E-STOP CONFIRMED: mode ESTOP" in text, text
        page.wait_for_function("() => !document.querySelector('#banner-fault').hidden")
        assert "E-STOP ACTIVE" in page.text_content("#banner-fault")
        assert page.is_disabled("#btn-run") and page.is_disabled("#btn-enable")
        deadline = time.monotonic() + 10.0
        while client.status()["mode"] != "IDLE":  # the daemon refuses (REJECTED) while cycles are late
            assert time.monotonic() < deadline, page.text_content("#message")
            page.click("#btn-reset")
            page.wait_for_function("() => !itbotDash.busy")
        page.wait_for_function("() => document.querySelector('#estop-status').textContent === ''")
    finally:
        page.close()


@needs_daemon
def test_estop_works_with_the_websocket_down(browser, fresh):
    server, client = fresh
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    page.set_default_timeout(10_000)
    page.route_web_socket("**/ws", lambda ws: ws.close())  # the live link never comes up
    try:
        page.goto(server.url)
        page.wait_for_function("() => !document.querySelector('#banner-ws').hidden")
        assert page.is_disabled("#btn-enable") and page.is_disabled("#btn-disable")
        assert page.is_disabled("#btn-run") and page.is_enabled("#estop")
        run_task(client)
        page.click("#estop")
        assert client.wait_mode(("ESTOP",), 5.0)["mode"] == "ESTOP"
        assert "E-STOP CONFIRMED" in wait_text(page, "#estop-status", "CONFIRMED")
    finally:
        page.close()


@needs_daemon
def test_lost_daemon_shows_banner_disables_commands_and_reconnects(browser, tmp_path):
    d = start_daemon(tmp_path)
    endpoints = {"command_endpoint": d.command_endpoint, "telemetry_endpoint": d.telemetry_endpoint}
    server = WebServer(d.command_endpoint, d.telemetry_endpoint, tmp_path / "web.log")
    page = None
    try:
        page = open_dashboard(browser, server.url)
        assert page.is_hidden("#banner-daemon") and page.is_enabled("#btn-disable")
        os.killpg(d.pid, signal.SIGKILL)  # its own session: the daemon and nothing else
        d.stop()
        page.wait_for_function("() => !document.querySelector('#banner-daemon').hidden")
        assert "RT DAEMON NOT CONNECTED" in page.text_content("#banner-daemon")
        assert page.text_content("#mode") == "NO DAEMON"
        for button in ("#btn-enable", "#btn-disable", "#btn-stop", "#btn-reset", "#btn-run"):
            assert page.is_disabled(button), button
        assert page.is_enabled("#estop")
        page.click("#estop")  # tried anyway, and the page says it was not confirmed
        assert "USE THE HARDWARE E-STOP" in wait_text(page, "#estop-status", "NOT CONFIRMED")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-daemon-lost.png"))
        assert api(server.url, "/api/enable", {})[0] == 503
        d = start_daemon(tmp_path, **endpoints)  # the same endpoints: the page reconnects by itself
        page.wait_for_function("() => document.querySelector('#banner-daemon').hidden", timeout=20_000)
        page.wait_for_function("() => itbotDash.mode === 'ENABLED'")
        assert page.is_enabled("#btn-disable")
        page.wait_for_function("() => itbotDash.data.t.length > 5")  # plots again, on the new time line
        assert page.errors == []
    finally:
        if page is not None:
            page.close()
        assert server.stop() == 0
        d.stop()


@needs_daemon
def test_the_dashboard_commands_under_the_lease_and_its_estop_needs_none(fresh):
    """Another client holds the lease: the buttons get NOT_CONTROLLER (409), the E-STOP works. Then
    the dashboard takes the lease for its own commands, and the other client is the one refused."""
    from hmi.client import DaemonError

    server, client = fresh
    client.acquire_lease()
    status, body = api(server.url, "/api/disable", {})
    assert status == 409 and body["error"]["code"] == "NOT_CONTROLLER", body
    status, body = api(server.url, "/api/estop", {})
    assert status == 200 and body["result"]["mode"] == "ESTOP"
    assert client.reset()["mode"] == "IDLE"
    client.release_lease()
    client.wait_ready()
    status, body = api(server.url, "/api/enable", {})
    assert status == 200 and body["result"]["mode"] == "ENABLED", body
    assert client.status()["lease"]["holder"].startswith("hmi-web-")
    with pytest.raises(DaemonError) as exc:
        client.disable()
    assert exc.value.code == "NOT_CONTROLLER"
