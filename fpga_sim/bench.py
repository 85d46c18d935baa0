"""Cost of one emulated RT period, measured the way the offline simulator uses it (docs/FPGA.md).

`python -m fpga_sim.bench` runs `step_period` (and `ideal_step_period`) inside one compiled loop
under a stand-in PD controller, so the plant sees realistic speeds, currents and voltages, and
prints nanoseconds per period and per substep, plus the cost of one call from Python.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from fpga_sim.drive import DRV_NSUB, M_DQ1, M_Q1, M_SIZE, X_NSTEP, new_state, pack_drive
from fpga_sim.kernel import ideal_step_period, step_period
from model.actuation import pack_actuation, torque_to_current_k
from model.arm import pack_model
from model.jit import njit


@njit
def _closed_loop(D: np.ndarray, P: np.ndarray, A: np.ndarray, X: np.ndarray, periods: int,
                 ideal: bool, push: float, i_ref: np.ndarray, tau: np.ndarray, tau_dist: np.ndarray,
                 f_ext: np.ndarray, meas: np.ndarray) -> float:
    """PD tracking of q_ref = (0.5 sin t, 0.8 cos t) on the true state (a cost stand-in for the
    RT controller, which uses the counts), the handle pushed with `push` N along x; returns the
    final joint-1 error (keeps the loop live). The other arrays are the period's scratch, zeroed
    (kernels do not allocate: model.jit)."""
    f_ext[0] = push
    meas[M_Q1] = X[0]
    meas[M_Q1 + 1] = X[1]
    e1 = 0.0
    for k in range(periods):
        t = k * 1e-3
        e1 = 0.5 * math.sin(t) - meas[M_Q1]
        e2 = 0.8 * math.cos(t) - meas[M_Q1 + 1]
        tau[0] = 400.0 * e1 + 40.0 * (0.5 * math.cos(t) - meas[M_DQ1])
        tau[1] = 100.0 * e2 + 10.0 * (-0.8 * math.sin(t) - meas[M_DQ1 + 1])
        if ideal:
            ideal_step_period(P, X, tau, tau_dist, f_ext, meas)
        else:
            i_ref[0], i_ref[1] = torque_to_current_k(A, tau[0], tau[1])
            step_period(D, P, X, i_ref, tau_dist, f_ext, meas)
    return e1


def measure(periods: int = 200_000, repeats: int = 5) -> dict[str, float]:
    """Best-of-`repeats` nanoseconds per period for both fidelities, with and without a push on
    the handle (J^T f costs four more trig calls per evaluation), and one Python-side call."""
    D = pack_drive()
    P = pack_model(include_rotor=True)
    A = pack_actuation()
    nsub = int(D[DRV_NSUB])
    out = {}
    for name, ideal, push in (("full", False, 0.0), ("full_pushed", False, 5.0),
                              ("ideal", True, 0.0), ("ideal_pushed", True, 5.0)):
        def scratch() -> tuple[np.ndarray, ...]:
            return np.zeros(2), np.zeros(2), np.zeros((nsub, 2)), np.zeros(2), np.zeros(M_SIZE)

        _closed_loop(D, P, A, new_state(q0=(0.0, 0.8)), 10, ideal, push, *scratch())  # compile / load
        best = math.inf
        for _ in range(repeats):
            X = new_state(q0=(0.0, 0.8))
            arrays = scratch()
            t0 = time.perf_counter()
            _closed_loop(D, P, A, X, periods, ideal, push, *arrays)
            best = min(best, (time.perf_counter() - t0) / periods)
            if X[X_NSTEP] != periods * nsub:
                # Numba's cache does not notice edits to called functions in other files.
                raise RuntimeError("stale Numba cache: delete fpga_sim/__pycache__ and rerun")
        out[f"{name}_ns_per_period"] = best * 1e9
        out[f"{name}_ns_per_substep"] = best * 1e9 / nsub
    X = new_state(q0=(0.0, 0.8))
    args = (D, P, X, np.zeros(2), np.zeros((nsub, 2)), np.zeros(2), np.zeros(M_SIZE))
    step_period(*args)
    calls = 20_000
    t0 = time.perf_counter()
    for _ in range(calls):
        step_period(*args)
    out["full_us_per_python_call"] = (time.perf_counter() - t0) / calls * 1e6
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--periods", type=int, default=200_000, help="periods per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs; the best is reported")
    args = parser.parse_args()
    r = measure(args.periods, args.repeats)
    for case in ("full", "full_pushed", "ideal", "ideal_pushed"):
        per = r[f"{case}_ns_per_period"]
        print(f"{case:12s}: {per:7.0f} ns/period  {r[f'{case}_ns_per_substep']:5.1f} ns/substep  "
              f"{1e6 / per:6.0f}x real time (plant alone)")
    print(f"full        : {r['full_us_per_python_call']:.2f} us per step_period call from Python")


if __name__ == "__main__":
    main()
