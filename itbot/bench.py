"""`itbot bench`: the timing benchmarks users run on their own machines.

Each measurement runs side by side with its baseline in the same process and run, and reports
medians and tails (p50 / p99 / max), absolute figures and ratios. Sections:

1. step    — the compiled FBC + DFK step vs the NumPy implementation of the same math;
2. sim     — offline simulation speed, full fidelity (20 kHz FPGA substeps) and ideal, as real-time
             factors;
3. loop    — the daemon's 1 kHz loop vs a naive time.sleep loop, with telemetry streaming, and
             cyclictest (rt-tests, if installed) beside them as the machine's floor;
4. zmq     — command round trip and telemetry throughput against the same daemon (one run gives
             sections 3 and 4);
5. can     — CAN exchange cost on the virtual bus and bus load of the configured drives;
6. startup — time to a daemon answering `status`, cold (empty compile cache) and warm.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import platform
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def percentiles_us(samples_ns: np.ndarray) -> dict[str, float]:
    """p50 / p99 / p99.9 / max of nanosecond samples, in microseconds."""
    s = np.asarray(samples_ns, dtype=float) / 1e3
    return {"p50": float(np.percentile(s, 50)), "p99": float(np.percentile(s, 99)),
            "p99.9": float(np.percentile(s, 99.9)), "max": float(s.max()), "n": int(s.size)}


def machine() -> dict[str, Any]:
    """What the figures were measured on: CPU, cores, kernel, scheduling, software versions."""
    import numba

    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    version = os.uname().version
    if Path("/sys/kernel/realtime").exists() or "PREEMPT_RT" in version:
        preempt = "PREEMPT_RT"
    else:
        preempt = "PREEMPT" if "PREEMPT" in version else "none"
    try:
        fifo_max = os.sched_get_priority_max(os.SCHED_FIFO)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        fifo = f"permitted (max priority {fifo_max})"
    except (PermissionError, OSError) as exc:
        fifo = f"refused ({exc.__class__.__name__})"
    return {"cpu": model, "cores": os.cpu_count(), "kernel": os.uname().release, "preemption": preempt,
            "sched_fifo": fifo, "python": platform.python_version(), "numba": numba.__version__,
            "numpy": np.__version__, "platform": platform.platform()}


def _time_calls(fn: Callable[[], Any], n: int) -> np.ndarray:
    """Per-call wall time (ns) of n calls, each timed on its own."""
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        fn()
        out[k] = clock() - t0
    return out


def bench_step(quick: bool) -> dict[str, Any]:
    """Compiled control_step vs the 8x8 NumPy reference, both called from Python per cycle, on the
    same inputs (the paper's S3 reference, hall-quantized)."""
    from rt_core import control
    from rt_core.reference import ReferenceController, benchmark

    config = control.PRESETS["paper-s3"]
    K = control.pack_controller(config)
    S = control.new_controller_state(config, (0.2, 2.1))
    out = np.zeros(control.O_SIZE)
    q = np.array([0.2, 2.1])
    dq = np.full(2, math.nan)
    ref = np.array([0.2, 2.0, 0.0, 2.1, 0.0, -2.0])
    ctrl = ReferenceController(config, q0=q)
    control.control_step(K, S, q, dq, ref, True, out)  # compile outside the timing
    n = 20_000 if quick else 200_000
    compiled = _time_calls(lambda: control.control_step(K, S, q, dq, ref, True, out), n)
    numpy_ref = _time_calls(lambda: ctrl.step(q, dq, ref), n // 20)
    in_loop = benchmark()["compiled_in_loop_s"] * 1e6
    c, r = percentiles_us(compiled), percentiles_us(numpy_ref)
    return {"compiled_from_python_us": c, "numpy_us": r, "compiled_in_loop_us": in_loop,
            "ratio_p50": r["p50"] / c["p50"]}


def bench_sim(quick: bool) -> dict[str, Any]:
    """Real-time factors of the paper-s3 closed loop (the daemon's RT cycle against the virtual
    plant, docs/ARCHITECTURE.md "One loop"), full and ideal, repeated runs, and where a period's
    time goes (`bench_sim_cost`)."""
    from itbot.scenarios import run_scenario

    duration, repeats = (5.0, 3) if quick else (20.0, 5)
    result: dict[str, Any] = {"cost": bench_sim_cost(20_000 if quick else 100_000)}
    for fidelity in ("full", "ideal"):
        runs = [run_scenario("paper-s3", fidelity, duration)[0] for _ in range(repeats)]
        rtf = [r.rtf for r in runs]
        result[fidelity] = {"rtf_median": float(np.median(rtf)), "rtf_min": float(min(rtf)),
                            "rtf_max": float(max(rtf)), "runs": repeats, "duration_s": duration,
                            "rtf_cpu_median": float(np.median([r.rtf_cpu for r in runs])),
                            "load_average": os.getloadavg()[0]}
    if importlib.util.find_spec("mujoco") is not None:
        pairs = [mujoco_rtf(duration) for _ in range(repeats)]
        rtf, cpu = [w for w, _ in pairs], float(np.median([c for _, c in pairs]))
        result["mujoco"] = {"rtf_median": float(np.median(rtf)), "rtf_min": float(min(rtf)),
                            "rtf_max": float(max(rtf)), "runs": repeats, "duration_s": duration,
                            "full_vs_mujoco": result["full"]["rtf_median"] / float(np.median(rtf)),
                            "rtf_cpu_median": cpu,
                            "full_vs_mujoco_cpu": result["full"]["rtf_cpu_median"] / cpu}
    return result


def bench_sim_cost(periods: int) -> dict[str, float]:
    """Where a simulated period goes (us of the thread's CPU time, full fidelity, a session holding
    after enable): the simulator's loop (`itbot.sim._drive`: plant exchange, then the daemon's RT
    cycle), the plant's compiled exchange alone and the RT cycle alone, each in a compiled loop of
    `periods` periods on the session's own arrays, best of 3, side by side in one run. CPU time, not
    wall: on a shared machine the wall clock mostly measures the wait for a core."""
    from itbot import sim
    from model.params import DEFAULT_PARAMS
    from rt_core import control
    from rt_core import mailbox as MB

    session = sim.open_session(DEFAULT_PARAMS, DEFAULT_PARAMS, control.preset("paper-s3", kind="fbc_dfk"),
                               "full", np.array([0.3, 1.1]), None, None, None)
    session.run(200)
    session.command(MB.CMD_ENABLE)
    session.run(500)  # the brakes open: the hold's steady state
    b = session.b
    plant = session.plant.kernel_args()
    cycle = (b.sens, b.K, b.S, b.S0, b.out, b.active[1], b.staged[1], b.D, b.L, b.K_staged, b.S0_staged,
             b.ring, b.ring_seq, b.row, b.tau, b.E, b.TH)
    sim.repeat_exchange(plant, b.tau, b.sens.copy(), 2)
    sim.repeat_cycle(cycle, 2)
    out = {}
    for name, fn in (("loop_us", lambda: session.run(periods)),
                     ("exchange_us", lambda: sim.repeat_exchange(plant, b.tau, b.sens.copy(), periods)),
                     ("cycle_us", lambda: sim.repeat_cycle(cycle, periods))):
        best = math.inf
        for _ in range(3):
            t0 = time.thread_time()
            fn()
            best = min(best, (time.thread_time() - t0) / periods * 1e6)
        out[name] = best
    return out


def arm_mjcf(params: Any = None) -> str:
    """MJCF of the iTbot arm for MuJoCo, rigid body only: the two links' masses, centres of gravity
    and inertias of model.params, the reflected rotor inertia as each joint's armature, gravity in
    the plane of motion (vertical mounting), no friction, no motors, explicit Euler at fpga_dt."""
    from model.params import DEFAULT_PARAMS

    p = params or DEFAULT_PARAMS
    r, (j1, j2) = p.robot, p.joints
    tiny = 1e-6  # inertia about the link's own axis: MuJoCo needs every principal inertia > 0
    g = r.g if r.mounting == "vertical" else 0.0
    return f"""<mujoco model="itbot">
  <option timestep="{p.timing.fpga_dt!r}" integrator="Euler" gravity="0 {-g!r} 0"/>
  <worldbody>
    <body name="link1">
      <joint name="q1" type="hinge" axis="0 0 1" armature="{j1.reflected_inertia!r}"/>
      <inertial pos="{r.x1!r} 0 0" mass="{r.m1!r}" diaginertia="{tiny} {r.inertia1!r} {r.inertia1!r}"/>
      <body name="link2" pos="{r.l1!r} 0 0">
        <joint name="q2" type="hinge" axis="0 0 1" armature="{j2.reflected_inertia!r}"/>
        <inertial pos="{r.x2!r} 0 0" mass="{r.m2!r}" diaginertia="{tiny} {r.inertia2!r} {r.inertia2!r}"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="q1"/><motor joint="q2"/></actuator>
</mujoco>"""


def mujoco_rtf(duration: float) -> tuple[float, float]:
    """Real-time factors (wall clock, the thread's CPU time) of MuJoCo stepping `arm_mjcf` for
    `duration` s with a constant torque, all steps in one mj_step call (no Python per step): the
    engine's own speed on the same arm."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(arm_mjcf())
    data = mujoco.MjData(model)
    data.qpos[:] = (0.3, 0.5)
    data.ctrl[:] = (0.5, 0.2)
    steps = int(round(duration / model.opt.timestep))
    t0, c0 = time.perf_counter(), time.thread_time()
    mujoco.mj_step(model, data, nstep=steps)
    return duration / (time.perf_counter() - t0), duration / max(time.thread_time() - c0, 1e-9)


def bench_sweep(quick: bool, progress: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """Sweep throughput of one sweep (the issue-16 plant set, paper-s3 and simple-task, tuned DFK)
    on 1 local worker, 2 local workers, a Dask cluster of 2 worker processes on loopback as sweeps
    configure it (itbot.sweep.DASK_QUIET) and the same with Dask's default configuration, side by
    side: runs/s, simulated s/s and CPU time of each (workers started and kernels loaded before the
    clock), the ratios, the load average, and whether all gave identical results."""
    from dataclasses import replace

    from itbot.sweep import DEFAULT_SPEC, TIMING_COLUMNS, Workers, local_dask_cluster

    spec = replace(DEFAULT_SPEC, plants=6 if quick else 100, scenarios=("paper-s3", "simple-task"),
                   controllers=(("fbc_dfk", None),))
    runs = list(range(spec.runs))

    def dask_workers(config: dict[str, Any] | None) -> Callable[[contextlib.ExitStack], Workers]:
        return lambda stack: Workers(client=stack.enter_context(local_dask_cluster(2, config)))

    makers: dict[str, Callable[[contextlib.ExitStack], Workers]] = {
        "local_1": lambda _: Workers(1), "local_2": lambda _: Workers(2)}
    if importlib.util.find_spec("distributed") is not None:
        makers["dask_2"] = dask_workers(None)
        makers["dask_2_defaults"] = dask_workers({})
    result: dict[str, Any] = {"runs": len(runs), "plants": spec.plants, "scenarios": list(spec.scenarios),
                              "load_before": os.getloadavg()}
    rows_of = {}
    for label, make in makers.items():
        progress(f"      {label} ...")
        with contextlib.ExitStack() as stack:
            pool = stack.enter_context(make(stack))
            pool.run(spec, runs[:2])  # start the workers and load the kernels: not timed
            cpu0, t0 = _tree_cpu_s(), time.perf_counter()
            rows = pool.run(spec, runs)
            wall, cpu = time.perf_counter() - t0, _tree_cpu_s() - cpu0
        simulated = sum(r["rtf [-]"] * r["wall [s]"] for r in rows)
        result[label] = {"wall_s": wall, "runs_per_s": len(runs) / wall, "cpu_s": cpu,
                         "simulated_s_per_s": simulated / wall,
                         "rtf_median": float(np.median([r["rtf [-]"] for r in rows]))}
        rows_of[label] = [{k: repr(v) for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
    result["load_after"] = os.getloadavg()
    result["speedup_2_vs_1"] = result["local_2"]["runs_per_s"] / result["local_1"]["runs_per_s"]
    for label in ("dask_2", "dask_2_defaults"):
        if label in result:
            result[f"{label}_vs_local_2"] = result[label]["runs_per_s"] / result["local_2"]["runs_per_s"]
    result["identical_results"] = all(rows == rows_of["local_1"] for rows in rows_of.values())
    return result


def _tree_cpu_s() -> float:
    """CPU time (user + system, s) of this process and every live descendant (worker pools, Dask's
    nannies, workers and scheduler): what a configuration costs in CPU, whatever else the machine runs.
    A process that exits in between is not counted (every pool here outlives its timed batch). NaN
    without psutil (it comes with the `sweep` extra)."""
    try:
        import psutil
    except ImportError:
        return math.nan

    total = 0.0
    me = psutil.Process()
    for proc in [me, *me.children(recursive=True)]:
        with contextlib.suppress(psutil.Error):
            t = proc.cpu_times()
            total += t.user + t.system
    return total


def format_sweep(s: dict[str, Any]) -> str:
    """The sweep-throughput block of the report."""
    names = {"local_1": "1 local worker", "local_2": "2 local workers",
             "dask_2": "Dask, 2 workers on loopback", "dask_2_defaults": "the same, Dask's defaults"}
    load = " / ".join(f"{v:.1f}" for v in s["load_before"])
    lines = [f"sweep throughput: {s['runs']} runs ({s['plants']} plants x {', '.join(s['scenarios'])}, "
             f"tuned DFK, full fidelity); load average before {load} (1 / 5 / 15 min)"]
    for key, label in names.items():
        if key in s:
            v = s[key]
            lines.append(f"   {label:<32}{v['runs_per_s']:8.2f} runs/s {v['simulated_s_per_s']:9.0f} "
                         f"simulated s/s (run RTF median {v['rtf_median']:.0f}x, {v['wall_s']:.1f} s wall, "
                         f"{v['cpu_s']:.1f} s CPU)")
    lines.append(f"   2 vs 1 local workers: {s['speedup_2_vs_1']:.2f}x"
                 + (f"; Dask vs 2 local workers: {s['dask_2_vs_local_2']:.2f}x (Dask's defaults: "
                    f"{s['dask_2_defaults_vs_local_2']:.2f}x)" if "dask_2_vs_local_2" in s
                    else "; Dask not installed (pip install 'itbot-rt[sweep]')"))
    lines.append(f"   identical results everywhere: {s['identical_results']}")
    return "\n".join(lines)


def time_to_status(cache_dir: str | None, timeout_s: float = 300.0) -> float:
    """Seconds from spawning `itbot rt --plant virtual` until its `status` says the RT loop runs
    (the command server answers earlier, while the kernels still compile)."""
    import msgpack
    import zmq

    from hmi.launch import free_tcp_endpoint
    from wire.worker import start_itbot

    cmd_ep, tel_ep = free_tcp_endpoint(), free_tcp_endpoint()
    env = dict(os.environ)
    if cache_dir is not None:
        env["ITBOT_CACHE_DIR"] = cache_dir
    t0 = time.perf_counter()
    proc = start_itbot("rt", ["--plant", "virtual", "--quiet", "--command-endpoint", cmd_ep,
                              "--telemetry-endpoint", tel_ep], env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ctx = zmq.Context.instance()
    try:
        while time.perf_counter() - t0 < timeout_s:
            if proc.poll() is not None:
                raise RuntimeError(f"daemon exited: {proc.stderr.read().decode(errors='replace')[-500:]}")
            sock = ctx.socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.connect(cmd_ep)
            sock.send(msgpack.packb({"cmd": "status", "id": 1}))
            if sock.poll(200):
                reply = msgpack.unpackb(sock.recv(), raw=False)
                sock.close()
                if reply.get("ok") and reply["result"].get("running"):
                    return time.perf_counter() - t0
                time.sleep(0.05)
                continue
            sock.close()
        raise RuntimeError(f"daemon did not answer within {timeout_s} s")
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def bench_startup(quick: bool) -> dict[str, Any]:
    """Warm start (cache present), and cold start with an empty cache unless quick."""
    warm = [time_to_status(None) for _ in range(2)]
    result: dict[str, Any] = {"warm_s": float(min(warm))}
    if quick:
        result["cold_s"] = None
        result["cold_note"] = "skipped with --quick (compiles every kernel: tens of seconds)"
    else:
        with tempfile.TemporaryDirectory() as d:
            result["cold_s"] = time_to_status(d)
    return result


def bench_loop(quick: bool, fifo_permitted: bool, progress: Callable[[str], None]) -> dict[str, Any]:
    """The daemon loop beside the naive loop and cyclictest (itbot.loop_benchmark), plain scheduling
    and, where permitted, SCHED_FIFO priority 80 pinned to the last CPU."""
    from itbot.loop_benchmark import run_loop_benchmark

    duration = 10.0 if quick else 60.0
    common = {"rtt_requests": 200 if quick else 1000, "estop_trials": 3 if quick else 10,
              "progress": progress}
    runs = {"sched_other": run_loop_benchmark(duration, **common)}
    if fifo_permitted:
        cpu = str((os.cpu_count() or 1) - 1)
        fifo_args = ("--priority", "80", "--cpu", cpu)
        runs["sched_fifo"] = run_loop_benchmark(duration, **common, daemon_args=fifo_args)
    return runs


def _exchange_times(plant: Any, cycles: int) -> np.ndarray:
    """Wall time (ns) of each exchange, gravity torque held, GC frozen as in the daemon."""
    from model.arm import gravity
    from rt_core.pacer import freeze_gc, thaw_gc
    from rt_core.plant import new_sensors

    sensors = new_sensors()
    tau = gravity(np.array([0.3, 0.5]), plant.params)
    out = np.empty(cycles, dtype=np.int64)
    freeze_gc()
    try:
        for k in range(cycles):
            t0 = time.perf_counter_ns()
            plant.exchange(tau, sensors)
            out[k] = time.perf_counter_ns() - t0
    finally:
        thaw_gc()
    return out


def bench_can(quick: bool) -> dict[str, Any]:
    """CAN exchange on python-can's virtual bus (simulated CiA 402 drives in lockstep) beside the
    in-process `virtual` plant, and the computed worst-case bus load of the default drives."""
    from drivers import open_plant
    from drivers.can.config import default_can_config

    cycles = 2_000 if quick else 20_000
    with open_plant("can", virtual_drive=True, channel="itbot-bench", q0=(0.3, 0.5)) as plant:
        can_ns = _exchange_times(plant, cycles)
        timeouts = plant.stats()["timeouts"]
    with open_plant("virtual", q0=(0.3, 0.5)) as plant:
        plant.open()
        virtual_ns = _exchange_times(plant, cycles)
    budget = default_can_config().bus_budget()
    c, v = percentiles_us(can_ns), percentiles_us(virtual_ns)
    return {"can_exchange_us": c, "virtual_exchange_us": v, "ratio_p50": c["p50"] / v["p50"],
            "timeouts": timeouts, "bits_per_cycle_worst": budget.cycle_bits[1],
            "bus_load_worst_pct": 100 * budget.load[1]}


# The report's numbered sections, by the run that measures them: one daemon run gives sections 3 and 4.
SECTIONS = {"step": ("RT step (FBC + DFK), per call from Python",),
            "sim": ("simulation speed (paper-s3), real-time factor",),
            "loop": ("1 kHz loop timing and e-stop (daemon, naive loop, cyclictest)",
                     "ZeroMQ command round trip and telemetry"),
            "can": ("CAN exchange on the virtual bus (simulated CiA 402 drives)",),
            "startup": ("start-up to a daemon answering status",)}


def _numbered() -> dict[str, list[tuple[int, str]]]:
    """Each run's sections with their numbers in the report (1-6)."""
    out, n = {}, 0
    for key, titles in SECTIONS.items():
        out[key] = [(n + 1 + k, title) for k, title in enumerate(titles)]
        n += len(titles)
    return out


NUMBERED = _numbered()
SECTION_COUNT = sum(len(titles) for titles in SECTIONS.values())


def heading(key: str, part: int = 0) -> str:
    """A report heading: "3. 1 kHz loop timing and e-stop ..."."""
    number, title = NUMBERED[key][part]
    return f"{number}. {title}"


def progress_line(key: str) -> str:
    """What is printed when a run starts: "[3-4/6] 1 kHz loop ... and ZeroMQ ... ..."."""
    numbers = [n for n, _ in NUMBERED[key]]
    label = f"{numbers[0]}" if len(numbers) == 1 else f"{numbers[0]}-{numbers[-1]}"
    return f"[{label}/{SECTION_COUNT}] {'; '.join(t for _, t in NUMBERED[key])} ..."


def run_all(quick: bool, out_dir: Path | None, progress: Callable[[str], None]) -> dict[str, Any]:
    """Every section in order; returns the report with the headline keys at top level."""
    report: dict[str, Any] = {"machine": machine(), "quick": quick}
    fifo = report["machine"]["sched_fifo"].startswith("permitted")
    runs = (("step", lambda: bench_step(quick)), ("sim", lambda: bench_sim(quick)),
            ("loop", lambda: bench_loop(quick, fifo, progress)), ("can", lambda: bench_can(quick)),
            ("startup", lambda: bench_startup(quick)))
    for key, fn in runs:
        progress(progress_line(key))
        t0 = time.perf_counter()
        report[key] = fn()
        progress(f"      done in {time.perf_counter() - t0:.1f} s")
    loop = report["loop"]["sched_fifo" if "sched_fifo" in report["loop"] else "sched_other"]
    report.update({
        "step_us": report["step"]["compiled_from_python_us"]["p50"],
        "step_numpy_us": report["step"]["numpy_us"]["p50"],
        "sim_rtf_full": report["sim"]["full"]["rtf_median"],
        "sim_rtf_ideal": report["sim"]["ideal"]["rtf_median"],
        "loop_p99_us": loop["daemon"]["lateness_p99_us"],
        "naive_p99_us": loop["naive"]["lateness_p99_us"],
        "cyclictest_p99_us": loop["reference"]["lateness_p99_us"] if loop["reference"] else None,
        "loop_target_attainable": loop["target_attainable"],
        "loop_missed": loop["daemon"]["missed"],
        "estop_cycles_max": max(loop["estop_cycles"]),
        "zmq_rtt_p50_us": 1e3 * loop["rtt"]["status"]["p50_ms"],
        "zmq_rtt_p99_us": 1e3 * loop["rtt"]["status"]["p99_ms"],
        "telemetry_samples_per_s": loop["telemetry"]["received"] / loop["duration_s"],
        "telemetry_drops": loop["telemetry"]["dropped_samples"] + loop["telemetry"]["missing"],
        "can_cycle_p50_us": report["can"]["can_exchange_us"]["p50"],
        "can_cycle_p99_us": report["can"]["can_exchange_us"]["p99"],
        "startup_warm_s": report["startup"]["warm_s"],
        "startup_cold_s": report["startup"]["cold_s"],
    })
    if out_dir is not None:
        report["histogram_png"] = str(plot_lateness(out_dir / "lateness.png", report["loop"]))
    return report


def plot_lateness(path: Path, loop_runs: dict[str, Any]) -> Path:
    """Lateness histograms, daemon vs naive loop (and cyclictest, the machine's floor, where it ran),
    one panel per scheduling policy (log counts)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(loop_runs), figsize=(6 * len(loop_runs), 4), squeeze=False)
    for ax, (policy, run) in zip(axes[0], loop_runs.items(), strict=True):
        for name, label, color in (("daemon", "daemon", "C0"), ("naive", "naive", "C3"),
                                   ("reference", "cyclictest", "C2")):
            s = run.get(name)
            if s is None:
                continue
            h = np.asarray(s["histogram_us"], dtype=float).reshape(-1, 2)
            edges = np.logspace(0, 5, 60)
            counts, _ = np.histogram(np.maximum(h[:, 0], 1.0), bins=edges, weights=h[:, 1])
            ax.stairs(counts, edges, color=color,
                      label=f"{label}: p99 {s['lateness_p99_us']:.0f} us, missed {s['missed']}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wake-up lateness (us)")
        ax.set_ylabel("cycles")
        ax.set_title(f"1 kHz loop, {policy}, {run['duration_s']:g} s")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _row(label: str, p: dict[str, float], unit: str = "us", digits: int = 2) -> str:
    """One table row: label, then p50 / p99 / max with units."""
    return f"   {label:<44}" + "".join(f"{p[k]:10.{digits}f} {unit}" for k in ("p50", "p99", "max"))


def format_report(r: dict[str, Any]) -> str:
    """A readable report: machine, then one block per section with absolute figures and ratios."""
    from itbot.loop_benchmark import format_timing, format_zmq

    m, st, sim, can, up = r["machine"], r["step"], r["sim"], r["can"], r["startup"]
    head = f"   {'':<44}{'p50':>13}{'p99':>13}{'max':>13}"
    lines = [f"itbot bench{' --quick' if r['quick'] else ''}",
             f"machine: {m['cpu']}, {m['cores']} cores, kernel {m['kernel']} ({m['preemption']}), "
             f"SCHED_FIFO {m['sched_fifo']}",
             f"         Python {m['python']}, Numba {m['numba']}, NumPy {m['numpy']}", "",
             heading("step"), head,
             _row("compiled", st["compiled_from_python_us"]),
             _row("NumPy reference (8x8)", st["numpy_us"]),
             f"   ratio at p50: {st['ratio_p50']:.0f}x; inside a compiled loop "
             f"{st['compiled_in_loop_us']:.2f} us", "",
             f"{heading('sim')}: median (min - max)"]
    for fid, label in (("full", "full fidelity (20 kHz FPGA substeps)"), ("ideal", "ideal fidelity")):
        s = sim[fid]
        lines.append(f"   {label:<44}{s['rtf_median']:8.0f}x ({s['rtf_min']:.0f} - {s['rtf_max']:.0f}); "
                     f"in CPU time {s['rtf_cpu_median']:.0f}x (load average {s['load_average']:.1f})")
    c = sim["cost"]
    lines.append(f"   per period, full fidelity, holding, CPU time: simulator loop {c['loop_us']:.2f} us; "
                 f"alone: plant exchange {c['exchange_us']:.2f} us, the daemon's RT cycle "
                 f"{c['cycle_us']:.2f} us")
    if "mujoco" in sim:
        s = sim["mujoco"]
        lines.append(f"   {'MuJoCo, same arm, rigid body, 50 us Euler':<44}{s['rtf_median']:8.0f}x "
                     f"({s['rtf_min']:.0f} - {s['rtf_max']:.0f}); in CPU time {s['rtf_cpu_median']:.0f}x; "
                     f"full fidelity / MuJoCo {s['full_vs_mujoco']:.1f}x (CPU time "
                     f"{s['full_vs_mujoco_cpu']:.1f}x)")
    else:
        lines.append("   MuJoCo comparison: not installed (pip install 'itbot-rt[bench]')")
    for part, fmt in enumerate((format_timing, format_zmq)):
        lines += ["", f"{heading('loop', part)}, per scheduling policy"]
        for policy, run in r["loop"].items():
            lines.append(f"   -- {policy} --")
            lines += ["   " + line for line in fmt(run).splitlines()]
    cold = f"{up['cold_s']:.1f} s" if up["cold_s"] is not None else up.get("cold_note", "skipped")
    lines += ["", heading("can"), head,
              _row("can", can["can_exchange_us"], digits=1),
              _row("virtual (in-process FPGA emulation)", can["virtual_exchange_us"], digits=1),
              f"   ratio at p50 {can['ratio_p50']:.0f}x; timeouts {can['timeouts']}; default drives: "
              f"{can['bits_per_cycle_worst']} bits/cycle worst case,",
              f"   {can['bus_load_worst_pct']:.1f} % of 1 Mbit/s at 1 kHz", "",
              heading("startup"),
              f"   warm (kernels cached) {up['warm_s']:.2f} s; cold (empty cache) {cold}"]
    if "histogram_png" in r:
        lines.append(f"\nlateness histogram: {r['histogram_png']}")
    return "\n".join(lines)
