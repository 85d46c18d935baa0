"""The iTbot's physical model, shared by every tier below the HMI: parameters with units and sources
(`params`), the 2R arm's kinematics and dynamics (`arm`), the motor and gear actuation (`actuation`),
the patient interaction model (`interaction`) and the one Numba compile helper (`jit`). The FPGA
emulation and the RT tier both build on it; it imports neither, only `wire.layout` (standard
library), with which its packed vectors are declared.

Importing this package imports nothing heavy; numba is loaded by the modules that compile kernels.
"""
