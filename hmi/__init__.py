"""Supervisory HMI: client library, CLI, monitor, recording and plots. Depends only on the wire
protocol (wire.protocol); never imports numba."""
