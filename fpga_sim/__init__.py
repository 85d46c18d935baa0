"""FPGA tier emulation: 50 us PI current loop, motor electrics, hall counting and robot physics in
virtual time. Depends on rt_core.params / rt_core.model only."""

from fpga_sim.drive import *  # noqa: F403
from fpga_sim.kernel import ideal_step_period, seed_noise, step_period
