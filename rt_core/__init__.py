"""RT tier: the 1 kHz cycle and what it runs: the FBC + DFK control step (`control`, `dfk`), the
patient-effort estimate (`effort`), therapy modes (`therapy`), trajectories and tasks (`trajectory`,
`tasks`, `reference`), the safety checks and the compiled cycle (`safety`, `cycle`), the telemetry
ring (`telemetry`), loop pacing (`pacer`) and the plant interface (`plant`). No module here imports
zmq or msgpack: the service around the cycle is `rtd`.

Importing this package imports nothing heavy; numba is loaded by the modules that compile kernels.
"""
