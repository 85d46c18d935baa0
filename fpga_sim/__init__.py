"""FPGA tier emulation: 50 us PI current loop, motor electrics, hall counting and robot physics in
virtual time. Depends on model.params / model.arm only."""

from fpga_sim import drive as _drive
from fpga_sim.drive import *  # noqa: F403  (layouts DRV_*, X_*, M_*; pack_drive, new_state, ...)
from fpga_sim.kernel import ideal_step_period, seed_noise, sense, step_period

__all__ = [*_drive.__all__, "ideal_step_period", "seed_noise", "sense", "step_period"]
