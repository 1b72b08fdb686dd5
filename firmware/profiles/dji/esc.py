"""DJI C620 / C610 for one emulated motor driver: an ESC that takes a current and reports its rotor.

In: its current from ``Command_0`` (0x200, ESC ids 1-4) or ``Command_1`` (0x1FF, ids 5-8), bytes
2·((id-1) mod 4), big-endian, DLC 8 (other lengths are counted ``bad_dlc``). The current goes to
the motor directly: the driver runs in torque control without a velocity limit (no velocity loop
in the ESC), clamped to `motor.current_limit_a` (the DBC's range, ±20 A / ±10 A, clamps the wire
first). Any node may command it (a DJI ESC checks nothing): another node sending this ESC's own
feedback id is counted as an id clash, never a fault.

Out: ``Feedback_<id>`` (0x200 + id) every 1 / `drivers.dji.feedback_hz`: the rotor angle (the
motor encoder's count modulo 8192: `motor.encoder_cpr` must be 8192 at the motor), the rotor rpm
(the driver's speed estimate), the torque current (the current sensor) and 25 °C (no thermal
model), all in the motor's direction.

No enable, no state machine, no heartbeat, no watchdog: the ESC is ENABLED from power-up. When
commands stop (not published by DJI, so explicit here): `drivers.dji.on_silence` ``hold`` keeps
the last current, ``zero`` sets it to 0 once no command came for `silence_timeout_s`. An ESC that
starts after time 0 (a reboot: a scenario's ``driver_reset``) boots for `drivers.dji.boot_s`:
it sends nothing and drives nothing meanwhile; ESCs present at time 0 have booted with the robot.
The driver's own monitors stay on (encoder loss, over-current: torque off, as any ESC protects
itself), the driver's other fault classes coast.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

from holocart.bus import djiesc
from holocart.bus.codec import Protocol
from holocart.bus.hostframes import host_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.profiles.dji.units import RotorUnits
from holocart.firmware.runtime.node import Periodic

if TYPE_CHECKING:
    from holocart.firmware.driver.node import MotorDriver

log = logging.getLogger(__name__)

__all__ = ["DjiEscWire", "AMBIENT_C"]

#: the temperature the emulated ESC reports (no thermal model), °C
AMBIENT_C = 25.0


class DjiEscWire:
    """Binds a MotorDriver to the DJI ESC wire as ESC id `driver.node_id` (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        """The ESC frames and the robot's host frames (what the ESC classifies a frame against)."""
        return djiesc.robot_protocol(cfg.drivers.dji.esc, host_protocol(cfg.host_id_base))

    def __init__(self, driver: MotorDriver, cfg: RobotConfig, slot: int):
        self.driver = driver
        d = self.dcfg = cfg.drivers.dji
        self.esc_id = driver.node_id
        self.units = RotorUnits(cfg, slot)
        cmd = djiesc.command_codec(d.esc, self.esc_id)
        self._cmd_i = djiesc.command_slot(d.esc, self.esc_id)
        self._fb = djiesc.feedback_codec(d.esc, self.esc_id)
        self.setpoint_frames: tuple[str, ...] = (cmd.name,)
        driver.handlers[cmd.frame_id] = self._on_command
        driver.tx_ids = frozenset({self._fb.frame_id})
        driver.clash_faults = False
        cpr = cfg.wheel_motor(slot).encoder_cpr
        self._angle_per_count = djiesc.ANGLE_COUNTS / cpr
        #: the counter's reading at power-up: the angle is that plus the counts the driver counted
        self._raw0 = int(driver.port.encoder_count())
        self._silence_s = d.silence_timeout_s if d.on_silence == "zero" else math.inf
        self._last_cmd = -math.inf
        self._boot_end: float | None = None
        self._zeroed = True
        self._fb_vals = [0.0] * len(self._fb.signal_names)
        self._fb_i = tuple(self._fb.signal_names.index(s) for s in ("angle", "speed", "current", "temperature"))
        self._fb_vals[self._fb_i[3]] = AMBIENT_C
        self._power_up()
        driver.periodic.append(Periodic("dji feedback", 1.0 / d.feedback_hz, self._feedback))
        driver.periodic.append(Periodic("dji esc", driver.period_s, self._service))

    def _power_up(self) -> None:
        drv = self.driver
        drv.set_watchdog_timeout(0.0)
        drv.set_control_mode("torque")
        drv.vel_limit_rad_s = math.inf      # torque control without a velocity limit: a current source
        drv.enable()

    def _booting(self, now: float) -> bool:
        end = self._boot_end
        if end is None:                     # the first moment the ESC sees: power-up
            end = self._boot_end = now + self.dcfg.boot_s if now > 0.0 else now
            if now > 0.0 and self.dcfg.boot_s > 0.0:
                log.info("%s: booting until t=%.3f", self.driver.name, end)
        return now + 1e-12 < end

    def on_clear_errors(self) -> None:
        """(A DJI ESC has no clear-errors command.)"""

    # --- in --------------------------------------------------------------------------------------
    def _on_command(self, v: tuple, _t: float) -> None:
        drv = self.driver
        now = drv._now
        if self._booting(now):
            return
        amps = v[self._cmd_i]
        self._last_cmd = now
        self._zeroed = False
        drv.torque_setpoint(self.units.wheel_nm(amps))

    # --- out -------------------------------------------------------------------------------------
    def _service(self, now: float) -> None:
        """Once per tick: commands silent for too long zero the current (on_silence: zero)."""
        if self._booting(now):
            return
        if not self._zeroed and now - self._last_cmd > self._silence_s:
            self._zeroed = True
            self.driver.torque_setpoint(0.0)
            log.info("%s: no command for %.3f s: current 0", self.driver.name, self._silence_s)

    def _feedback(self, now: float) -> None:
        if self._booting(now):
            return
        drv = self.driver
        u = self.units
        i = self._fb_i
        vals = self._fb_vals
        motor_counts = self._raw0 + int(u.sign) * drv.estimator.count
        vals[i[0]] = int(motor_counts * self._angle_per_count) % djiesc.ANGLE_COUNTS
        vals[i[1]] = u.rpm(drv.speed_rad_s)
        vals[i[2]] = u.sign * drv.current_measured_a
        drv.send(self._fb, vals, now)
