"""`can` plant: CiA 402 drives (maxon EPOS4, AMC DZCANTE) in cyclic synchronous torque mode.

Setup with canopen (NMT, SDO, PDO mapping, heartbeat, EMCY) from our own EDS (itbot_drive.eds),
the cycle on raw python-can frames (SYNC, one RPDO and one TPDO per joint), and simulated drives
with the fpga_sim physics for tests (`virtual_drive`). Modules: `cia402` (objects, state
machine), `config` (CanConfig, units, bus budget), `plant` (CanPlant), `virtual_drive`
(VirtualDrives, imports numba: loaded only on request), `bench` (cycle cost). docs/CAN.md.
"""
