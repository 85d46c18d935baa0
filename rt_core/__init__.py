"""RT tier: robot model and parameters, FBC + DFK control step, trajectories, safety, daemon.

Importing this package imports nothing heavy; numba is loaded by the modules that compile kernels.
"""
