"""Cost of one CAN exchange on python-can's virtual bus, and the bus load of typical setups.

`python -m drivers.can.bench [--cycles N]` opens the `can` plant with the simulated drives (generic
and emulated EPOS4) and the `can-zb12` plant with its simulated I/O (in lockstep: they run inside
the exchange, right after the SYNC), holds the arm with its gravity torque with the garbage
collector frozen as in the RT daemon, and prints p50 / p99 / max of `exchange()` and the part spent
in the simulated devices, then
the computed load of the default frames at typical bit rates and periods. Numbers go to
docs/CAN.md; they depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from drivers import open_plant
from drivers.can.config import MAX_BUS_LOAD, CanConfig, default_can_config, replace_budget
from drivers.can.zb12 import Zb12Config
from model.arm import gravity
from model.params import DEFAULT_PARAMS, with_overrides
from rt_core.pacer import freeze_gc, thaw_gc
from rt_core.plant import new_sensors

SETUPS = (  # (label, plant kind, simulated device, configuration changes)
    ("2 joints, 1 kHz, 1 Mbit/s (default)", "can", True, {}),
    ("+ velocity TPDO, 1 kHz, 1 Mbit/s", "can", True, {"velocity_tpdo": True}),
    ("2 joints, 500 Hz, 500 kbit/s", "can", True, {"period_s": 2e-3, "bitrate": 500_000}),
    ("emulated maxon EPOS4, 1 kHz, 1 Mbit/s", "can", "maxon-epos4", {}),
    ("can-zb12: CiA 401 I/O + 2 CiA 406 encoders, 1 kHz", "can-zb12", True, {}),
)
LOAD_TABLE = ((1_000_000, 1e-3), (800_000, 1e-3), (500_000, 1e-3), (500_000, 2e-3), (250_000, 4e-3))


def measure(kind: str, device: bool | str, changes: dict, cycles: int, channel: str) -> dict[str, float]:
    """Exchange times (us) over `cycles` cycles: total, inside the simulated devices, the rest."""
    cls = Zb12Config if kind == "can-zb12" else CanConfig
    config = default_can_config(cls=cls).with_changes(**changes)
    params = with_overrides(DEFAULT_PARAMS, {"timing": {"rt_dt": config.period_s}})
    plant = open_plant(kind, virtual_drive=device, channel=channel, config=config, params=params,
                       q0=(0.3, 0.5))
    total = np.empty(cycles)
    inside = np.empty(cycles)
    with plant:
        service = plant.virtual_drives.service
        spent = [0.0]

        def timed(wait_sync: float = 0.0) -> None:
            t = time.perf_counter()
            service(wait_sync)
            spent[0] = time.perf_counter() - t

        plant.virtual_drives.service = timed
        s = new_sensors()
        tau = gravity(np.array([0.3, 0.5]), plant.params)
        freeze_gc()
        try:
            for k in range(cycles):
                t = time.perf_counter()
                plant.exchange(tau, s)
                total[k] = time.perf_counter() - t
                inside[k] = spent[0]
        finally:
            thaw_gc()
        timeouts = plant.stats()["timeouts"]
    total *= 1e6
    inside *= 1e6
    return {"p50": float(np.percentile(total, 50)), "p99": float(np.percentile(total, 99)),
            "max": float(total.max()), "drives_p50": float(np.percentile(inside, 50)),
            "rest_p50": float(np.percentile(total - inside, 50)), "timeouts": timeouts,
            "load": 100 * config.bus_budget().load[1]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20_000)
    args = parser.parse_args(argv)
    print("| setup | exchange p50 | p99 | max | simulated drives p50 | plant + bus p50 | timeouts | "
          "worst load |")
    print("|---|---|---|---|---|---|---|---|")
    for i, (label, kind, device, changes) in enumerate(SETUPS):
        r = measure(kind, device, changes, args.cycles, f"bench-{i}")
        print(f"| {label} | {r['p50']:.0f} us | {r['p99']:.0f} us | {r['max']:.0f} us | "
              f"{r['drives_p50']:.0f} us | {r['rest_p50']:.0f} us | {r['timeouts']:.0f} | "
              f"{r['load']:.1f} % |")
    print()
    print("| bit rate | period | bits per cycle, nominal | worst case | load nominal | worst case | "
          "accepted |")
    print("|---|---|---|---|---|---|---|")
    base = default_can_config()
    for bitrate, period in LOAD_TABLE:
        b = replace_budget(base, bitrate, period)
        (nominal, worst), (load_n, load_w) = b.cycle_bits, b.load
        print(f"| {bitrate // 1000} kbit/s | {period * 1e3:g} ms | {nominal} | {worst} | "
              f"{100 * load_n:.1f} % | {100 * load_w:.1f} % | {'yes' if load_w <= MAX_BUS_LOAD else 'no'} |")


if __name__ == "__main__":
    main()
