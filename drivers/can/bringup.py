"""Bring-up tools behind `itbot can scan` and `itbot can check` (docs/CAN.md, "Bring-up").

`scan()` listens for boot-up and heartbeat messages, then asks each candidate node by SDO what it
is (0x1000 device type, 0x1018 identity) and which drive profile matches; it may run simulated
drives on the bus (`virtual`) for a demonstration without hardware. The check and its dry run are
`CanPlant.inspect()`: everything open() checks and plans, nothing written or enabled.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import can
import canopen
from canopen.objectdictionary import ObjectDictionary

from drivers.can import cia402 as c4
from drivers.can.config import CanConfig
from drivers.can.profiles import IDENTITY_OBJECTS, Identity, profile_for
from model.params import ItbotParams
from rt_core.plant import PlantError

NODE_IDS = range(1, 128)


@dataclass(frozen=True)
class ScanEntry:
    """One node found on the bus."""

    node: int
    heard: str  # what its boot-up / heartbeat said ("" if nothing was heard)
    identity: Identity | None  # None: no SDO answer
    profile: str  # the matching drive profile ("" if none)
    error: str = ""  # why the identity could not be read

    def describe(self) -> str:
        heard = self.heard or "not heard"
        if self.identity is None:
            return f"node {self.node:3d}: {heard}; {self.error}"
        match = self.profile or "no profile (not a CiA 402 drive)"
        return f"node {self.node:3d}: {heard}; {self.identity.describe()}; profile {match}"


def scan(config: CanConfig, nodes: Sequence[int] | None = None, listen_s: float = 0.5,
         sdo_timeout_s: float = 0.1, virtual: str | None = None, params: ItbotParams | None = None,
         ) -> list[ScanEntry]:
    """Nodes that answer on the bus: listen `listen_s` for boot-up/heartbeat, then read the identity
    of every node heard plus `nodes` (default: the configured joints' nodes; all of 1-127 with
    `nodes=NODE_IDS`). `virtual`: start simulated drives of that kind on the bus first."""
    try:
        bus = can.Bus(interface=config.interface, channel=config.channel, bitrate=config.bitrate)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise PlantError(f"can scan: cannot open {config.interface} channel {config.channel!r}: {exc}") \
            from None
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.02
    heard: dict[int, str] = {}

    def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
        state = data[0] & 0x7F if data else -1
        heard[can_id - c4.HEARTBEAT_BASE] = c4.NMT_STATE_NAMES.get(state, f"NMT state 0x{state:02X}")

    for node in NODE_IDS:
        network.subscribe(c4.HEARTBEAT_BASE + node, on_heartbeat)
    drives = None
    try:
        network.connect()
        if virtual is not None:
            from drivers.can.virtual_drive import VirtualDrives  # loads numba: only when asked for

            drives = VirtualDrives([j.node_id for j in config.joints], params, interface=config.interface,
                                   channel=config.channel, bitrate=config.bitrate, device=virtual)
            drives.start_thread()
        time.sleep(listen_s)
        candidates = sorted(set(heard) | set(nodes if nodes is not None else
                                                [j.node_id for j in config.joints]))
        return [_probe(network, node, heard.get(node, ""), sdo_timeout_s) for node in candidates]
    finally:
        network.disconnect()
        if drives is not None:
            drives.close()


def _probe(network: canopen.Network, node_id: int, heard: str, timeout_s: float) -> ScanEntry:
    node = network.add_node(node_id, ObjectDictionary())
    node.sdo.RESPONSE_TIMEOUT = timeout_s
    values = []
    try:
        for index, sub in IDENTITY_OBJECTS:
            try:
                values.append(int.from_bytes(node.sdo.upload(index, sub)[:4], "little"))
            except canopen.SdoAbortedError:
                if (index, sub) == (c4.OD_DEVICE_TYPE, 0):
                    raise
                values.append(0)  # an optional 0x1018 sub-index
    except canopen.SdoCommunicationError as exc:
        return ScanEntry(node_id, heard, None, "", f"no SDO answer ({exc})")
    except canopen.SdoAbortedError as exc:
        return ScanEntry(node_id, heard, None, "", f"SDO refused: {exc}")
    finally:
        del network[node_id]
    identity = Identity(*values)
    profile = profile_for(identity)
    return ScanEntry(node_id, heard, identity, profile.name if profile else "")


def format_write(value: int, what: str) -> str:
    """An SDO value as the dry run prints it: hex for COB-IDs and mapping entries, decimal else."""
    return f"0x{value & 0xFFFFFFFF:08X}" if value > 0xFFFF or "COB-ID" in what else str(value)


__all__ = ["NODE_IDS", "ScanEntry", "format_write", "scan"]
