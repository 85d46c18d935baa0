"""FPGA tier emulation: 50 us PI current loop, motor electrics, hall counting and robot physics in
virtual time. Depends on rt_core.params / rt_core.model only."""
