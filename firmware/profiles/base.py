"""What a wire profile is, as typed interfaces: one for each side a protocol binds.

A profile's constructor binds it to its node: it fills `node.handlers` (frame id -> handler of the
decoded values), appends its periodic transmits to `node.periodic`, and adds the ids it sends to
`node.tx_ids`. `protocol(cfg)` gives the codecs of its frames (what the node's frame intake
decodes and classifies refused frames against).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import can

from holocart.bus.codec import Protocol as Codecs
from holocart.firmware.config import RobotConfig
from holocart.firmware.controller.lifecycle import DriverCommand

if TYPE_CHECKING:
    from holocart.firmware.controller.node import MotionController
    from holocart.firmware.driver.node import MotorDriver

__all__ = ["DriverWire", "DriverClient", "HostWire"]


class DriverWire(Protocol):
    """An emulated driver's protocol: frames in -> the driver's events, its state -> frames out."""

    setpoint_frames: tuple[str, ...]

    @staticmethod
    def protocol(cfg: RobotConfig) -> Codecs: ...

    def __init__(self, driver: MotorDriver, cfg: RobotConfig, slot: int) -> None: ...

    def on_clear_errors(self) -> None:
        """The driver cleared its errors (counters the protocol reports may restart)."""


class DriverClient(Protocol):
    """The controller's side of the drivers: setpoints and lifecycle commands out, feedback in
    (into `controller.feedback`)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Codecs: ...

    def __init__(self, ctl: MotionController, cfg: RobotConfig) -> None: ...

    def send_setpoints(self, speeds: list[float], torques: list[float], now: float) -> bool:
        """Every wheel's speed (rad/s) and feed-forward torque (N·m) of this tick; False if a frame
        could not be sent."""

    def send_commands(self, commands: list[DriverCommand], now: float) -> None:
        """Tell every driver these lifecycle commands, in order."""

    def on_estop(self, now: float) -> None:
        """The controller latched an e-stop (inside the receive handler): drivers that do not hear
        the host's EStop frame themselves must be stopped by the client."""

    @staticmethod
    def frame_ids(cfg: RobotConfig, what: str, slot: int) -> tuple[int, ...]:
        """The ids of one wheel's frames of a kind ("setpoint", "feedback", "heartbeat"), for
        scenarios that name frames by what they carry."""

    @staticmethod
    def setpoint_messages(cfg: RobotConfig, slots: list[int], speed_rad_s: float) -> list[can.Message]:
        """The frames a rogue node sends to command `speed_rad_s` (and no torque) to these wheels
        (every wheel slot a frame carries gets the speed), in id order."""


class HostWire(Protocol):
    """The controller's host frames: twist, lifecycle commands and e-stop in; state, odometry out."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Codecs: ...

    def __init__(self, ctl: MotionController, cfg: RobotConfig) -> None: ...

    def on_reset(self) -> None:
        """The controller was RESET (the counters it reports restart)."""
