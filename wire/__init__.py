"""The wire contract between the daemon and its clients: request and reply messages (`protocol`), the
modes and the telemetry sample layout (`state`), task specifications (`taskspec`) and the life cycle
of service threads and `itbot` child processes (`worker`). Standard library and msgpack only, so the
HMI can use it without numpy or numba.
"""
