"""Wire profiles: how a node's behaviour meets the frames of one protocol.

A node (holocart.firmware.driver / .controller) knows nothing of frame layouts. A profile binds it
to frames: it decodes each frame into an event for the node, encodes the node's outputs, owns the
periodic-transmit table, the acceptance filter and the node's transmit ids, and decides what feeds
a watchdog. One module per protocol and node side; this registry finds them by name
(`drivers.protocol`). Writing a new protocol means adding its modules and a line here.
"""

from __future__ import annotations

from holocart.firmware.config import RobotConfig
from holocart.firmware.profiles.base import DriverClient, DriverWire, HostWire
from holocart.firmware.profiles.dji.client import DjiDriverClient
from holocart.firmware.profiles.dji.esc import DjiEscWire
from holocart.firmware.profiles.holocart.client import HolocartDriverClient
from holocart.firmware.profiles.holocart.driver import HolocartDriverWire
from holocart.firmware.profiles.holocart.host import HolocartHostWire
from holocart.firmware.profiles.cia402.client import Cia402DriverClient
from holocart.firmware.profiles.cia402.driver import Cia402DriverWire
from holocart.firmware.profiles.odrive.client import OdriveDriverClient
from holocart.firmware.profiles.odrive.driver import OdriveDriverWire

__all__ = ["DRIVER_WIRES", "DRIVER_CLIENTS", "driver_wire", "driver_client", "host_wire",
           "DriverWire", "DriverClient", "HostWire"]

#: drivers.protocol -> the emulated driver's profile
DRIVER_WIRES: dict[str, type[DriverWire]] = {"holocart": HolocartDriverWire, "odrive": OdriveDriverWire,
                                             "cia402": Cia402DriverWire, "dji": DjiEscWire}
#: drivers.protocol -> the controller's client for such drivers
DRIVER_CLIENTS: dict[str, type[DriverClient]] = {"holocart": HolocartDriverClient, "odrive": OdriveDriverClient,
                                                 "cia402": Cia402DriverClient, "dji": DjiDriverClient}


def driver_wire(cfg: RobotConfig) -> type[DriverWire]:
    return DRIVER_WIRES[cfg.drivers.protocol]


def driver_client(cfg: RobotConfig) -> type[DriverClient]:
    return DRIVER_CLIENTS[cfg.drivers.protocol]


def host_wire(cfg: RobotConfig) -> type[HostWire]:
    """The controller's host frames (twist, commands, e-stop, state, odometry): holocart's own,
    at `bus.host_id_base` (bus/hostframes.py), whatever the drivers speak."""
    return HolocartHostWire
