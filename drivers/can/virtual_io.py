"""The simulated ZB12A8 setup on a python-can bus: a CiA 401 I/O module, two CiA 406 encoder
interfaces and two ZB12A8 amplifiers, with the fpga_sim physics behind them (docs/CAN.md).

The I/O module and the encoders are CiA 301 devices (`virtual_bus.Cia301Device`: SDO rules, PDOs
as the master mapped them, NMT, heartbeat consumer) with our CiA 401 / 406 dictionaries
(devices/cia401_io.eds, devices/cia406_encoder.eds). The amplifier model is the ZB12A8 in current
mode: with its enable on and no fault, the motor current setpoint is the reference voltage times
`[amplifier] reference_gain`, limited by the +-10 V reference range; the current loop itself is the
fpga_sim PI loop (the same emulation the `virtual` plant runs). A fault (a hook: over-current,
over-temperature, ...) drops the current and drives the fault line until the enable is switched
off and on again with the cause gone. The current monitor reads the measured motor current at
`[amplifier] current_monitor_gain`.

At each SYNC: the I/O module latches its RPDO (references, enables), the amplifiers take the new
enables and references for the next period, the TPDOs carry the state at the SYNC (fault lines,
current monitors, hall counts), then the physics advances one RT period. On a lost heartbeat, or
when NMT takes it out of operational (assumption: as a module configured to do so), the I/O module
switches its outputs to the error values of 0x6206/0x6207 and 0x6443/0x6444.
"""

from __future__ import annotations

from collections.abc import Sequence

from drivers.can import cia402 as c4
from drivers.can.virtual_bus import BusDevices, Cia301Device
from drivers.can.zb12 import (
    ENCODER_DICTIONARY,
    IO_DICTIONARY,
    OD_ANALOG_ERROR_MODE,
    OD_ANALOG_ERROR_VALUE,
    OD_ANALOG_IN,
    OD_ANALOG_OUT,
    OD_DIGITAL_ERROR_MODE,
    OD_DIGITAL_ERROR_VALUE,
    OD_DIGITAL_IN,
    OD_DIGITAL_OUT,
    OD_ENCODER_POSITION,
)
from fpga_sim.drive import MEASUREMENT
from model.params import ItbotParams

REFERENCE_RANGE_V = 10.0  # the ZB12A8's analog reference input, +-10 V
EMCY_OUTPUT_ERROR = 0x8130  # heartbeat lost -> outputs to their error values (CiA 301 monitoring code)


class _IoModule(Cia301Device):
    """CiA 401: digital inputs (fault lines), outputs (enables), analog inputs (current monitors),
    outputs (references), and their error values on a failure."""

    DICTIONARY = IO_DICTIONARY
    LIVE = {(OD_DIGITAL_IN, 1): "inputs", (OD_DIGITAL_OUT, 1): "outputs", (OD_ANALOG_IN, 1): "monitor1",
            (OD_ANALOG_IN, 2): "monitor2", (OD_ANALOG_OUT, 1): "reference1", (OD_ANALOG_OUT, 2): "reference2"}

    def __init__(self, owner: BusDevices, node_id: int) -> None:
        super().__init__(owner, node_id)
        self.inputs = self.outputs = 0
        self.monitor1 = self.monitor2 = self.reference1 = self.reference2 = 0

    def write(self, index: int, sub: int, value: int) -> None:
        if (index, sub) in ((OD_DIGITAL_OUT, 1), (OD_ANALOG_OUT, 1), (OD_ANALOG_OUT, 2)):
            setattr(self, self.LIVE[(index, sub)], value)
        else:
            super().write(index, sub, value)

    def outputs_to_error_values(self) -> None:
        mode, value = self.stored(OD_DIGITAL_ERROR_MODE, 1), self.stored(OD_DIGITAL_ERROR_VALUE, 1)
        self.outputs = (self.outputs & ~mode) | (value & mode)
        for ch in (1, 2):
            if self.stored(OD_ANALOG_ERROR_MODE, ch):
                setattr(self, f"reference{ch}", self.stored(OD_ANALOG_ERROR_VALUE, ch))
        self.owner.apply_outputs()  # the enable lines and references are wires: at once, not at a SYNC

    def heartbeat_lost(self) -> None:
        self.outputs_to_error_values()
        self.emergency(EMCY_OUTPUT_ERROR)

    def left_operational(self) -> None:
        self.outputs_to_error_values()


class _Encoder(Cia301Device):
    """CiA 406: the hall edges of one motor counted in 0x6004 (UNSIGNED32, two's complement)."""

    DICTIONARY = ENCODER_DICTIONARY
    LIVE = {(OD_ENCODER_POSITION, 0): "position_value"}

    def __init__(self, owner: BusDevices, node_id: int, increments_per_turn: int) -> None:
        super().__init__(owner, node_id)
        self.position_value = 0
        self.store(0x6001, 0, increments_per_turn)


class _Amplifier:
    """One ZB12A8 in current mode (module doc)."""

    def __init__(self, gain: float) -> None:
        self.gain = gain  # A per V of reference
        self.enabled = False
        self.faulted = False
        self.fault_persists = False
        self.pending_fault = False

    def update(self, enable: bool) -> None:
        """At a SYNC: a pending fault takes, a new enable clears a fault whose cause is gone."""
        if self.pending_fault:
            self.pending_fault, self.faulted = False, True
        if enable and not self.enabled and self.faulted and not self.fault_persists:
            self.faulted = False
        self.enabled = enable

    def current(self, volts: float) -> float:
        if not self.enabled or self.faulted:
            return 0.0
        return max(-REFERENCE_RANGE_V, min(REFERENCE_RANGE_V, volts)) * self.gain


class Zb12Rig(BusDevices):
    """The I/O module (node `io_node`), one encoder per joint (`encoder_nodes`) and the two
    amplifiers, sharing one fpga_sim emulation (module doc)."""

    def __init__(self, encoder_nodes: Sequence[int] = (1, 2), io_node: int = 10,
                 params: ItbotParams | None = None, q0: Sequence[float] = (0.0, 0.0),
                 dq0: Sequence[float] = (0.0, 0.0), interface: str = "virtual", channel: str = "itbot-can",
                 bitrate: int = 1_000_000, counts_per_volt: float = 3276.7) -> None:
        super().__init__(params, q0, dq0, interface, channel, bitrate)
        self.io = _IoModule(self, io_node)
        self.encoders = [_Encoder(self, node, j.halls_per_motor_rev)
                         for node, j in zip(encoder_nodes, self.params.joints, strict=True)]
        for device in (self.io, *self.encoders):
            self.add(device)
        amp = self.params.amplifier
        self.amplifiers = [_Amplifier(amp.reference_gain) for _ in range(2)]
        self._brake_coils = [2 + k for k, j in enumerate(self.params.joints) if j.brake_torque > 0.0]  # bits
        self._volts_per_count = 1.0 / counts_per_volt
        self._monitor_counts_per_amp = counts_per_volt / amp.current_monitor_gain
        self.follow(self.io.stored(c4.OD_SYNC_COB_ID, 0) & 0x7FF)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.syncs += 1
        m = MEASUREMENT.view(self.physics.latch())
        io = self.io
        io.latch_rpdos()
        faults = 0
        for k, (amp, encoder) in enumerate(zip(self.amplifiers, self.encoders, strict=True)):
            encoder.position_value = int(m.count[k]) & 0xFFFFFFFF
            monitor = round(m.i[k] * self._monitor_counts_per_amp)
            setattr(io, f"monitor{k + 1}", max(-32767, min(32767, monitor)))
            faults |= int(amp.faulted) << k
        io.inputs = faults
        for device in (io, *self.encoders):
            device.transmit(self._bus)
        self.apply_outputs()
        self.physics.step()

    def apply_outputs(self) -> None:
        """The amplifiers follow the I/O module's enables and references, the fitted brakes their
        coils (outputs 3 and 4; one brake line in the emulation: open only if every coil is on)."""
        io = self.io
        if self._brake_coils:
            self.emulation.release_brakes(all(io.outputs >> bit & 1 for bit in self._brake_coils))
        for k, amp in enumerate(self.amplifiers):
            amp.update(bool(io.outputs >> k & 1))
            reference = io.reference1 if k == 0 else io.reference2
            self.emulation.i_ref[k] = amp.current(reference * self._volts_per_count)

    # ---- test hooks (take effect at the next SYNC)
    def inject_amplifier_fault(self, joint: int, persistent: bool = False) -> None:
        """Joint's amplifier faults (current off, fault line on); `persistent`: a new enable does
        not clear it until `clear_amplifier_fault`."""
        self.amplifiers[joint].fault_persists = persistent
        self.amplifiers[joint].pending_fault = True

    def clear_amplifier_fault(self, joint: int) -> None:
        """The cause is gone: the next new enable clears the fault."""
        self.amplifiers[joint].fault_persists = False

    def clear_injected(self) -> None:
        """Every injected cause gone: amplifier faults give way to a new enable, heartbeats and
        TPDOs back."""
        for k in (0, 1):
            self.clear_amplifier_fault(k)
        for device in (self.io, *self.encoders):
            device.drop = 0
            if device.heartbeat_stopped:
                self.resume_heartbeat(device)


__all__ = ["REFERENCE_RANGE_V", "Zb12Rig"]
