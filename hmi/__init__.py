"""Supervisory HMI: client library, CLI, monitor, recording and plots. Depends only on the wire
protocol (rt_core.protocol); never imports numba."""
