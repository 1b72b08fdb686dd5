"""The robot description: one YAML file, validated once into frozen typed objects.

Every part (model, controller, drivers, plant, bus) reads the same `RobotConfig`. Units are SI
and carried in the field names (`radius_m`, `mass_kg`); angles people write are in degrees
(`*_deg`) and exposed in radians by properties. Every number is finite and within a physical
range (the bounds below); every value has its field's YAML type (no `true` for 1 kg, no "1" for
a node id, no 1 for yes). Errors are one line:
`configs/x.yaml:14: wheels[2].radius_m: must be >= 0.005, got -0.05`.

Files are read defensively: at most MAX_FILE_BYTES, UTF-8 (or UTF-16/32, detected as YAML 1.2
says), nesting at most MAX_DEPTH deep and aliases expanding to at most MAX_NODES nodes,
all checked on the event stream before any tree is built; a key written twice in one mapping
is refused (PyYAML would keep the last silently).
"""

from __future__ import annotations

import codecs
import difflib
import functools
import math
import re
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator, model_validator

from holocart.bus.budget import static_budget
from holocart.bus.dbc import node_ids
from holocart.firmware.errors import ConfigError
from holocart.firmware.model.kinematics import Kinematics, WheelGeometry

PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]


def Bounded(*, gt: float | None = None, ge: float | None = None, le: float | None = None,
            lt: float | None = None, kind: type = float) -> Any:
    """A number within physical bounds (and finite: the models refuse NaN and infinity)."""
    return Annotated[kind, Field(gt=gt, ge=ge, le=le, lt=lt)]


# Bounds shared by several fields (SI). Generous for any cart a person builds, tight enough that
# no derived quantity (periods, squares, 1/x) overflows or divides by ~0.
Length = Annotated[float, Field(ge=-100.0, le=100.0)]            # a coordinate in the body frame, m
WorldLength = Annotated[float, Field(ge=-10_000.0, le=10_000.0)]  # a coordinate in the world (arena), m
Angle = Annotated[float, Field(ge=-360.0, le=360.0)]             # deg
Rate = Annotated[float, Field(ge=0.1, le=10_000.0)]              # a loop or transmit rate, Hz
Timeout = Annotated[float, Field(ge=1e-3, le=3600.0)]            # s
#: on a tuple field: the list YAML writes is taken as the tuple (its items stay strict)
FromList = Strict(False)
Point = Annotated[tuple[Length, Length], FromList]
WorldPoint = Annotated[tuple[WorldLength, WorldLength], FromList]


class ConfigModel(BaseModel):
    """The base of every file model (robots, scenarios, sweeps): unknown keys are errors, values
    are frozen once loaded, and every number is finite. Strict: a value must have its field's
    type (a float takes an int, nothing takes a bool or a string for a number, a bool takes only
    true or false), where pydantic's lax mode would turn `true` into 1 and "1" into 1."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class FieldError(ValueError):
    """A rule across fields failed; `loc` (relative to the model that raised it) names the field
    to report, so the message carries its line."""

    def __init__(self, loc: tuple, msg: str):
        super().__init__(msg)
        self.loc = loc


# --- motor and gearbox ---------------------------------------------------------------------------

TorqueConstant = Annotated[float, Field(ge=1e-4, le=10.0)]     # N·m/A
Resistance = Annotated[float, Field(ge=1e-4, le=1000.0)]        # ohm
Voltage = Annotated[float, Field(ge=0.1, le=1000.0)]            # V
Current = Annotated[float, Field(ge=1e-3, le=1000.0)]           # A
GearRatio = Annotated[float, Field(ge=0.1, le=1000.0)]
Efficiency = Annotated[float, Field(ge=0.01, le=1.0)]
RotorInertia = Annotated[float, Field(ge=0.0, le=1.0)]          # kg·m², at the motor shaft
WheelInertia = Annotated[float, Field(ge=0.0, le=100.0)]        # kg·m²
EncoderCpr = Annotated[int, Field(ge=1, le=1_000_000)]

class MotorConfig(ConfigModel):
    """DC motor, gearbox and encoder of one wheel (shared defaults, per-wheel overrides)."""

    torque_constant_nm_per_a: TorqueConstant = 0.0385
    resistance_ohm: Resistance = 0.6
    supply_voltage_v: Voltage = 24.0
    current_limit_a: Current = 8.0
    gear_ratio: GearRatio = 19.0
    gear_efficiency: Efficiency = 1.0
    rotor_inertia_kgm2: RotorInertia = 1.2e-5
    wheel_inertia_kgm2: WheelInertia = 1.0e-3
    encoder_cpr: EncoderCpr = 4096
    encoder_at: Literal["motor", "wheel"] = "motor"

    @property
    def inertia_at_wheel_kgm2(self) -> float:
        """Wheel inertia plus the rotor's, reflected through the gearbox (× ratio²)."""
        return self.wheel_inertia_kgm2 + self.rotor_inertia_kgm2 * self.gear_ratio**2

    @property
    def counts_per_wheel_rev(self) -> int:
        """Encoder counts for one revolution of the wheel."""
        if self.encoder_at == "motor":
            return int(round(self.encoder_cpr * self.gear_ratio))
        return self.encoder_cpr

    @property
    def free_speed_rad_s(self) -> float:
        """No-load wheel speed at the supply voltage (back-EMF = supply)."""
        return self.supply_voltage_v / self.torque_constant_nm_per_a / self.gear_ratio

    @property
    def peak_torque_nm(self) -> float:
        """Wheel torque at the current limit."""
        return (self.torque_constant_nm_per_a * self.current_limit_a * self.gear_ratio
                * self.gear_efficiency)


class MotorOverride(ConfigModel):
    """Per-wheel changes to the shared motor section; unset fields keep the shared value."""

    torque_constant_nm_per_a: TorqueConstant | None = None
    resistance_ohm: Resistance | None = None
    supply_voltage_v: Voltage | None = None
    current_limit_a: Current | None = None
    gear_ratio: GearRatio | None = None
    gear_efficiency: Efficiency | None = None
    rotor_inertia_kgm2: RotorInertia | None = None
    wheel_inertia_kgm2: WheelInertia | None = None
    encoder_cpr: EncoderCpr | None = None
    encoder_at: Literal["motor", "wheel"] | None = None


# --- chassis and wheels --------------------------------------------------------------------------

class ChassisConfig(ConfigModel):
    """Rigid chassis: mass, yaw inertia (default ½·M·R², thesis eq. 3.3) and footprint polygon."""

    mass_kg: Annotated[float, Field(ge=0.1, le=10_000.0)]
    yaw_inertia_kgm2: Annotated[float, Field(ge=1e-4, le=100_000.0)] | None = None
    footprint_m: list[Point] | None = Field(default=None, min_length=3, max_length=1000)

    @field_validator("footprint_m")
    @classmethod
    def _convex(cls, fp: list | None) -> list | None:
        """The plant collides the chassis as a convex polygon (pymunk takes the hull of any other):
        a concave, self-intersecting or flat footprint would silently be another shape."""
        if fp is not None and not convex_polygon(fp):
            raise ValueError("must be a convex polygon, its corners in order around it (the chassis "
                             "collides as one); got a concave, self-intersecting or flat one")
        return fp


def convex_polygon(points) -> bool:
    """Corners in order around a convex polygon of non-zero area: every turn the same way, and
    once around in all (a star turns the same way but twice around)."""
    sign = 0
    turn = 0.0
    for i in range(len(points)):
        (ax, ay), (bx, by), (cx, cy) = points[i - 2], points[i - 1], points[i]
        ux, uy, vx, vy = bx - ax, by - ay, cx - bx, cy - by
        cross = ux * vy - uy * vx
        if cross:
            s = 1 if cross > 0 else -1
            if sign and s != sign:
                return False
            sign = s
        turn += math.atan2(cross, ux * vx + uy * vy)
    return sign != 0 and abs(abs(turn) - 2.0 * math.pi) < 1e-6


MAX_ROLLER_ANGLE_DEG = 85.0
MAX_CONDITION = 1e4   # of the Jacobian: beyond, a twist needs wheel speeds 10^4 x those of another


class WheelConfig(ConfigModel):
    """One roller-carrying wheel, in the body frame (REP-103)."""

    name: Annotated[str, Field(min_length=1)]
    position_m: Annotated[tuple[Annotated[float, Field(ge=-10.0, le=10.0)], Annotated[float, Field(ge=-10.0, le=10.0)]],
                          FromList]
    rolling_direction_deg: Angle = 0.0
    radius_m: Annotated[float, Field(ge=0.005, le=2.0)]
    roller_angle_deg: float = 0.0
    inverted: bool = False
    node_id: Annotated[int, Field(ge=0, le=127)]   # which ids a protocol has is checked per protocol
    channel: Annotated[int, Field(ge=1, le=2)] = 1   # the axis of a multi-axis CANopen node (cia402)
    motor: MotorOverride = MotorOverride()

    @field_validator("roller_angle_deg")
    @classmethod
    def _roller_angle(cls, v: float) -> float:
        # the wheel drives along its roller axis with 1 / cos(delta): near 90 deg (a plain wheel)
        # that factor explodes and the Jacobian with it
        if not abs(v) <= MAX_ROLLER_ANGLE_DEG:
            raise ValueError(f"|roller angle| must be <= {MAX_ROLLER_ANGLE_DEG:g} deg (90 is a plain wheel, "
                             f"which cannot drive along its roller axis), got {v:.10g}")
        return v

    @property
    def beta_rad(self) -> float:
        return math.radians(self.rolling_direction_deg)

    @property
    def delta_rad(self) -> float:
        return math.radians(self.roller_angle_deg)


# --- firmware nodes ------------------------------------------------------------------------------

class ControllerModel(ConfigModel):
    """The rigid-body model behind the controller's feed-forward. Each value omitted is the
    robot's own (chassis, motor, plant): set one to give the controller a model that disagrees
    with the plant, as a real robot's model does."""

    mass_kg: Annotated[float, Field(ge=0.1, le=10_000.0)] | None = None
    yaw_inertia_kgm2: Annotated[float, Field(gt=0.0, le=1e5)] | None = None
    rolling_resistance_m: Annotated[float, Field(ge=0.0, le=1.0)] | None = None   # η
    wheel_inertia_kgm2: Annotated[float, Field(ge=0.0, le=100.0)] | None = None    # at the wheel, rotor reflected included


class ControllerConfig(ConfigModel):
    """Motion controller: loop rate, limits, timeouts, what it publishes, its model."""

    loop_rate_hz: Rate = 1000.0
    max_wheel_speed_rad_s: Annotated[float, Field(gt=0.0, le=1000.0)] = 25.0
    max_linear_speed_m_s: Annotated[float, Field(gt=0.0, le=100.0)] = 1.5
    max_angular_speed_rad_s: Annotated[float, Field(gt=0.0, le=100.0)] = 4.0
    max_linear_accel_m_s2: Annotated[float, Field(ge=1e-3, le=1000.0)] = 2.0
    max_angular_accel_rad_s2: Annotated[float, Field(ge=1e-3, le=10_000.0)] = 8.0
    stop_linear_decel_m_s2: Annotated[float, Field(ge=1e-3, le=1000.0)] = 3.0
    stop_angular_decel_rad_s2: Annotated[float, Field(ge=1e-3, le=10_000.0)] = 12.0
    command_timeout_s: Timeout = 0.25
    feedback_timeout_s: Timeout = 0.05
    feedforward: bool = True
    auto_enable: bool = False
    odometry_rate_hz: Rate = 100.0
    state_rate_hz: Rate = 10.0
    model: ControllerModel = ControllerModel()


class StopModes(ConfigModel):
    """How a driver stops its wheel, per fault class.

    ramp: brake along `stop_ramp_rad_s2`, then take the torque off (a stop category 1);
    coast: take the torque off at once (category 0, what ODrive does on every error).
    A failed motor path (over-current, encoder loss) cannot brake under control: it always coasts.
    A class left out takes its protocol's default (STOP_MODE_DEFAULTS): holocart's drivers ramp,
    an emulated ODrive coasts, as the real one disarms on every error.
    """

    estop: Literal["ramp", "coast"] = "ramp"
    command: Literal["ramp", "coast"] = "ramp"     # a setpoint out of range, an id clash
    watchdog: Literal["ramp", "coast"] = "ramp"    # no setpoint for watchdog_timeout_s
    loop: Literal["ramp", "coast"] = "ramp"        # the driver's own loop stalled (tick gap)
    hardware: Literal["coast"] = "coast"           # over-current, encoder loss


#: drivers.protocol -> the stop mode of every class the file leaves out (see StopModes)
STOP_MODE_DEFAULTS: dict[str, dict[str, str]] = {
    "holocart": {"estop": "ramp", "command": "ramp", "watchdog": "ramp", "loop": "ramp"},
    "odrive": {"estop": "coast", "command": "coast", "watchdog": "coast", "loop": "coast"},
    "cia402": {"estop": "ramp", "command": "ramp", "watchdog": "ramp", "loop": "ramp"},
    "dji": {"estop": "coast", "command": "coast", "watchdog": "coast", "loop": "coast"},
}

Period_ms = Annotated[int, Field(ge=0, le=65_535)]     # a cyclic message period in ms, 0 = off
Byte = Annotated[int, Field(ge=0, le=255)]


class OdriveConfig(ConfigModel):
    """The emulated ODrive axes (drivers.protocol odrive), and what the controller expects of real
    ones: the firmware line, the cyclic messages (`<axis>.config.can.*_msg_rate_ms`), the watchdog,
    the unit the axis counts in and the serial numbers it reports."""

    firmware: Literal["0.5", "0.6"] = "0.6"     # 0.6 = ODrive Pro / S1 / Micro (0.6.10 DBC); 0.5 = v3.x
    heartbeat_ms: Period_ms = 100
    encoder_ms: Period_ms = 10
    iq_ms: Period_ms = 0
    torques_ms: Period_ms = 0                   # 0.6 only (ros_odrive's /controller_status needs it)
    error_ms: Period_ms = 0                     # 0.6: Get_Error; 0.5: motor, encoder, controller errors
    temperature_ms: Period_ms = 0               # 0.6 only
    bus_voltage_ms: Period_ms = 0
    watchdog_timeout_s: Annotated[float, Field(ge=0.0, le=3600.0)] = 0.0   # 0 = off (ODrive's default)
    startup_closed_loop: bool = False           # startup_closed_loop_control: armed at boot
    unit: Literal["motor_turns", "wheel_turns"] = "motor_turns"   # what Input_Vel / Pos_Estimate count
    serial_base: Annotated[int, Field(ge=0, le=(1 << 48) - 64)] = 0x3A0000000000  # serial = base + node id
    calibration_s: Annotated[float, Field(ge=0.0, le=60.0)] = 2.0   # a requested calibration runs this long
    vel_ramp_rate: Annotated[float, Field(gt=0.0, le=1e6)] = 1.0    # VEL_RAMP input mode, unit/s² (ODrive's default)
    hw_version: Annotated[tuple[Byte, Byte, Byte], FromList] = (4, 4, 58)   # Get_Version: ODrive Pro 58 V
    estop_ramp: bool = True   # the controller's e-stop: brake along drivers.stop_ramp_rad_s2, then Estop
    #: the controller's ENABLE gives each axis this long to report CLOSED_LOOP_CONTROL in its
    #: heartbeat (then DRIVER_DISABLED); at least 3 heartbeat periods are always given
    arm_timeout_s: Annotated[float, Field(ge=0.0, le=60.0)] = 1.0

    @field_validator("firmware", mode="before")
    @classmethod
    def _firmware_number(cls, v: Any) -> Any:
        # `firmware: 0.6` unquoted in YAML, or --set drivers.odrive.firmware=0.5, is a float
        return {0.5: "0.5", 0.6: "0.6"}.get(v, v) if isinstance(v, float) else v

    @model_validator(mode="after")
    def _firmware_frames(self) -> "OdriveConfig":
        if self.firmware == "0.5":
            for name in ("torques_ms", "temperature_ms"):
                if getattr(self, name):
                    raise FieldError((name,), "firmware 0.5 has no such message (Get_Torques and "
                                              "Get_Temperature are 0.6 frames): must be 0")
        return self


#: the holocart checkout (configs/ lives there)
REPO_ROOT = Path(__file__).resolve().parent.parent
#: channels per node -> holocart's minimal EDS
SHIPPED_EDS = {1: REPO_ROOT / "configs" / "eds" / "holocart402.eds", 2: REPO_ROOT / "configs" / "eds" / "holocart402_dual.eds"}
#: CiA 402 modes of operation holocart's emulated drive implements (0x6060 values)
CIA402_MODES = {"profile_velocity": 3, "cyclic_sync_velocity": 9}


class Cia402Config(ConfigModel):
    """CANopen CiA 402 drives (drivers.protocol cia402): the EDS the emulated drive is built from
    (the user's own drive's, or holocart's minimal one), what the controller's master configures
    (operation mode, heartbeats, SYNC period) and how device units relate to the wheel."""

    #: the drive's EDS; relative paths are looked up from the working directory, then from the
    #: holocart checkout (configs/eds/...). None: holocart's minimal EDS for channels_per_node.
    eds: Annotated[str, Field(min_length=1)] | None = None
    mode: Literal["profile_velocity", "cyclic_sync_velocity"] = "profile_velocity"
    #: device velocity units per wheel rad/s (0x60FF, 0x606C); None: encoder increments per second
    velocity_units_per_rad_s: Annotated[float, Field(gt=0.0, le=1e9)] | None = None
    #: device position units per wheel rad (0x6064); None: encoder increments
    position_units_per_rad: Annotated[float, Field(gt=0.0, le=1e9)] | None = None
    quick_stop_option: Annotated[int, Field(ge=0, le=6)] = 2        # 0x605A: 0, 1, 2, 5 or 6
    abort_connection_option: Annotated[int, Field(ge=0, le=3)] = 3  # 0x6007: the reaction to a lost master heartbeat
    channels_per_node: Annotated[int, Field(ge=1, le=2)] = 1        # 2: ZLAC8015D-style dual-axis nodes
    sync_period_ms: Annotated[float, Field(ge=0.5, le=1000.0)] = 10.0   # the master's SYNC (and RPDO) period
    heartbeat_ms: Annotated[int, Field(ge=1, le=65_535)] = 100           # the drives' 0x1017
    master_node_id: Annotated[int, Field(ge=1, le=127)] = 127            # the controller's heartbeat 0x700 + id
    master_heartbeat_ms: Annotated[int, Field(ge=0, le=65_535)] = 100    # 0 = the master sends none
    #: written into each drive's 0x1016 (the master's heartbeat it watches); 0 = not monitored
    heartbeat_consumer_ms: Annotated[int, Field(ge=0, le=65_535)] = 300
    boot_timeout_s: Annotated[float, Field(ge=0.01, le=60.0)] = 1.0      # boot-up / SDO answer wait, then retry

    @property
    def mode_code(self) -> int:
        return CIA402_MODES[self.mode]

    def eds_path(self) -> Path:
        """The EDS file: `eds` as given (absolute, or from the working directory, else from the
        holocart checkout), or holocart's minimal one for `channels_per_node`."""
        if self.eds is None:
            return SHIPPED_EDS[self.channels_per_node]
        p = Path(self.eds)
        if p.is_absolute() or p.exists():
            return p
        shipped = REPO_ROOT / p
        return shipped if shipped.exists() else p

    @field_validator("quick_stop_option")
    @classmethod
    def _qs_option(cls, v: int) -> int:
        if v not in (0, 1, 2, 5, 6):
            raise ValueError(f"must be 0 (coast), 1 / 2 (ramp, then switch on disabled) or 5 / 6 (ramp, then "
                             f"stay in quick stop active), got {v}")
        return v

    @model_validator(mode="after")
    def _heartbeats(self) -> "Cia402Config":
        if self.heartbeat_consumer_ms and self.heartbeat_consumer_ms <= self.master_heartbeat_ms:
            raise FieldError(("heartbeat_consumer_ms",), f"must be longer than master_heartbeat_ms "
                             f"{self.master_heartbeat_ms} (or 0: not monitored), got {self.heartbeat_consumer_ms}")
        if self.heartbeat_consumer_ms and not self.master_heartbeat_ms:
            raise FieldError(("heartbeat_consumer_ms",), "must be 0 when the master sends no heartbeat "
                             "(master_heartbeat_ms 0)")
        return self

class DjiConfig(ConfigModel):
    """DJI RoboMaster C620 / C610 ESCs (drivers.protocol dji): the emulated ESCs, and the velocity
    loop the controller closes around them (an ESC takes a current; it has no velocity loop)."""

    esc: Literal["c620", "c610"] = "c620"       # c620: 16384 = 20 A (M3508); c610: 10000 = 10 A (M2006)
    feedback_hz: Rate = 1000.0                  # Feedback_n (0x200 + id) rate; DJI's ESCs send 1 kHz
    #: the gearbox the controller converts rotor angles and speeds with (the chassis code's
    #: constant, e.g. "3591/187" for the M3508 P19); None: motor.gear_ratio, the plant's
    gear_ratio: Annotated[float, Field(ge=0.1, le=1000.0)] | None = None
    #: what an emulated ESC does when command frames stop (DJI does not publish it: not verified):
    #: hold the last current, or zero it once no command came for silence_timeout_s
    on_silence: Literal["hold", "zero"] = "zero"
    silence_timeout_s: Timeout = 0.1
    #: an ESC started after time 0 (a reboot) sends nothing and drives nothing for this long
    boot_s: Annotated[float, Field(ge=0.0, le=60.0)] = 0.2
    #: the controller's velocity PI per wheel (rotor speed -> current), at the wheel
    velocity_kp_nm_s_per_rad: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.8
    velocity_ki_nm_per_rad: Annotated[float, Field(ge=0.0, le=100_000.0)] = 8.0
    #: e-stop: the controller brakes every wheel along drivers.stop_ramp_rad_s2, then sends zero
    #: currents (true), or zero currents at once (false: the wheels coast)
    estop_ramp: bool = True

    @field_validator("gear_ratio", mode="before")
    @classmethod
    def _fraction(cls, v: Any) -> Any:
        # "3591/187": the M3508's ratio as DJI gives it
        if isinstance(v, str) and v.count("/") == 1:
            a, b = v.split("/")
            try:
                return float(a) / float(b)
            except (ValueError, ZeroDivisionError):
                raise ValueError(f"a ratio N/D of two numbers, got {v!r}") from None
        return v


class DriversConfig(ConfigModel):
    """Motor drivers (one per wheel): velocity loop, watchdog, fault thresholds, transmit rates."""

    protocol: Literal["holocart", "odrive", "cia402", "dji"] = "holocart"   # the wire the drivers (and the controller) speak
    loop_rate_hz: Rate = 1000.0
    velocity_kp_nm_s_per_rad: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.5
    velocity_ki_nm_per_rad: Annotated[float, Field(ge=0.0, le=100_000.0)] = 5.0
    speed_filter_hz: Annotated[float, Field(ge=0.1, le=100_000.0)] = 150.0
    speed_window_s: Annotated[float, Field(ge=1e-4, le=1.0)] = 0.006
    watchdog_timeout_s: Timeout = 0.1
    stop_ramp_rad_s2: Annotated[float, Field(ge=0.1, le=1e6)] = 200.0
    stop_mode: StopModes = StopModes()
    max_speed_rad_s: Annotated[float, Field(gt=0.0, le=10_000.0)] | None = None   # None: the controller's max_wheel_speed_rad_s
    overcurrent_time_s: Timeout = 1.0
    encoder_loss_time_s: Timeout = 0.2
    feedback_rate_hz: Rate = 500.0
    heartbeat_rate_hz: Rate = 10.0
    auto_enable: bool = False
    odrive: OdriveConfig = OdriveConfig()   # drivers.protocol odrive only
    cia402: Cia402Config = Cia402Config()   # drivers.protocol cia402 only
    dji: DjiConfig = DjiConfig()            # drivers.protocol dji only

    @model_validator(mode="before")
    @classmethod
    def _protocol_stop_modes(cls, data: Any) -> Any:
        """Stop-mode classes the file leaves out take the protocol's defaults."""
        if not isinstance(data, dict):
            return data
        proto = data.get("protocol", "holocart")
        modes = data.get("stop_mode", {})
        if proto in STOP_MODE_DEFAULTS and isinstance(modes, dict):
            data = {**data, "stop_mode": {**STOP_MODE_DEFAULTS[proto], **modes}}
        return data


# --- bus -----------------------------------------------------------------------------------------

#: the highest host id in holocart.dbc is OdomTwist 0x302: a base keeps every host id in 11 bits
MAX_HOST_ID_BASE = 0x7FF - 0x302
#: drivers.protocol -> where the host frames go when bus.host_id_base is not given. holocart: where
#: holocart.dbc puts them. odrive: base 0x4C0, i.e. EStop 0x4C0, TwistCommand / ControllerCommand
#: 0x5C0 / 0x5C1, ControllerState / OdomPose / OdomTwist 0x7C0..0x7C2: the blocks of ODrive node ids
#: 38, 46 and 62, which robots numbering their axes from 0 do not reach, clear of the broadcast
#: block 0x7E0..0x7FF. A robot using one of those node ids sets another base (`holocart check`
#: and loading the config refuse a collision).
#: cia402: base 0x07C, i.e. EStop 0x07C (free in CANopen's predefined connection set, above SYNC in
#: priority), TwistCommand / ControllerCommand 0x17C / 0x17D (free: TIME is 0x100, TPDO1s start at
#: 0x181), ControllerState / OdomPose / OdomTwist 0x37C..0x37E (RPDO2 of node ids 124..126 only).
#: dji: 0 (0x1FF..0x208 are clear of holocart.dbc's ids)
HOST_ID_BASE_DEFAULT = {"holocart": 0, "odrive": 0x4C0, "cia402": 0x07C, "dji": 0}

class ProtocolConfig(ConfigModel):
    """Wire-protocol choices (the frames themselves live in bus/holocart.dbc)."""

    setpoints: Literal["packed", "per_wheel"] = "packed"
    command_rate_hz: Rate = 50.0


class BusConfig(ConfigModel):
    """Which python-can bus to open for real-time runs; lockstep runs use the lockstep bus."""

    interface: Annotated[str, Field(min_length=1)] = "virtual"
    channel: str = "holocart"
    bitrate: Annotated[int, Field(ge=MIN_BITRATE, le=MAX_BITRATE)] = 1_000_000
    options: dict[str, Any] = Field(default_factory=dict)
    protocol: ProtocolConfig = ProtocolConfig()
    #: the host frames (EStop, TwistCommand, ControllerCommand, ControllerState, OdomPose, OdomTwist)
    #: move to base + their holocart.dbc id; None: the protocol's default (HOST_ID_BASE_DEFAULT)
    host_id_base: Annotated[int, Field(ge=0, le=MAX_HOST_ID_BASE)] | None = None

    @field_validator("options")
    @classmethod
    def _options(cls, v: dict[str, Any]) -> dict[str, Any]:
        for key, val in v.items():
            if not (isinstance(key, str) and key.isidentifier()):
                raise FieldError((key,), "must be a python-can keyword argument name")
            if key in RESERVED_BUS_KWARGS:
                raise FieldError((key,), RESERVED_BUS_KWARGS[key])
            bad = _non_finite(val)
            if bad is not None:
                raise FieldError((key,) + bad[0], f"must be a finite number, got {bad[1]}")
        return v


MIN_BITRATE, MAX_BITRATE = 5_000, 10_000_000

#: keyword arguments a bus spec or `bus.options` may not give, and why
RESERVED_BUS_KWARGS = {
    "interface": "is set by bus.interface (or the spec's INTERFACE)",
    "channel": "is set by bus.channel (or the spec's :CHANNEL)",
    "bitrate": "is set by bus.bitrate",
    "clock": "cannot be set: the lockstep bus takes its clock from the command that runs it",
    "ignore_config": "cannot be set: holocart resolves the bus settings itself",
    "config_context": "cannot be set: holocart resolves the bus settings itself",
}


def _non_finite(value: Any, _depth: int = 0) -> tuple[tuple, float] | None:
    """(path, value) of the first NaN or infinity inside plain data, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else ((), value)
    if _depth > MAX_DEPTH:
        return None
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for k, v in items:
        bad = _non_finite(v, _depth + 1)
        if bad is not None:
            return (k,) + bad[0], bad[1]
    return None


# --- plant ---------------------------------------------------------------------------------------

class CircleObstacle(ConfigModel):
    center_m: WorldPoint
    radius_m: Annotated[float, Field(gt=0.0, le=10_000.0)]


class Obstacle(ConfigModel):
    """A static obstacle: a convex polygon or a circle (exactly one of the two)."""

    polygon_m: list[WorldPoint] | None = Field(default=None, min_length=3, max_length=1000)
    circle: CircleObstacle | None = None

    @model_validator(mode="after")
    def _one_shape(self) -> "Obstacle":
        if (self.polygon_m is None) == (self.circle is None):
            raise ValueError("give exactly one of polygon_m or circle")
        return self


Friction = Annotated[float, Field(ge=0.0, le=10.0)]


class FrictionPatch(ConfigModel):
    """A region of the floor with its own friction (e.g. a low-μ patch for slip scenarios)."""

    polygon_m: list[WorldPoint] = Field(min_length=3, max_length=1000)
    friction_mu: Friction


class ArenaConfig(ConfigModel):
    """Walls around the origin (a size_m rectangle; omit for open floor), obstacles, patches."""

    size_m: Annotated[tuple[Annotated[float, Field(ge=0.1, le=20_000.0)], Annotated[float, Field(ge=0.1, le=20_000.0)]],
                      FromList] | None = (10.0, 10.0)
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=1000)
    patches: list[FrictionPatch] = Field(default_factory=list, max_length=1000)


MIN_PLANT_STEP_S = 1e-5   # 100 000 steps per simulated second already


class PlantConfig(ConfigModel):
    """The simulated hardware: floor friction, losses, step size, arena, start pose."""

    friction_mu: Friction = 0.8
    rolling_resistance_m: Annotated[float, Field(ge=0.0, le=0.1)] = 0.0005
    bearing_friction_nm: Annotated[float, Field(ge=0.0, le=100.0)] = 0.002
    step_s: Annotated[float, Field(ge=MIN_PLANT_STEP_S, le=0.01)] = 0.001   # <= the driver period (checked)
    friction_iterations: Annotated[int, Field(ge=1, le=100)] = 4
    load_transfer: bool = False
    encoder_noise_counts: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.0
    initial_pose: Annotated[tuple[WorldLength, WorldLength, Angle], FromList] = Field(
        default=(0.0, 0.0, 0.0), description="start pose in the world: [x_m, y_m, heading_deg]")
    arena: ArenaConfig = ArenaConfig()


# --- the robot -----------------------------------------------------------------------------------

class RobotConfig(ConfigModel):
    """A whole robot: chassis, wheels, shared motor, firmware nodes, bus and plant."""

    name: Annotated[str, Field(min_length=1)]
    description: str = ""
    chassis: ChassisConfig
    motor: MotorConfig = MotorConfig()
    wheels: list[WheelConfig]
    controller: ControllerConfig = ControllerConfig()
    drivers: DriversConfig = DriversConfig()
    bus: BusConfig = BusConfig()
    plant: PlantConfig = PlantConfig()

    @model_validator(mode="after")
    def _geometry(self) -> "RobotConfig":
        check_geometry(self.wheels)
        return self

    @model_validator(mode="after")
    def _node_ids(self) -> "RobotConfig":
        check_node_ids(self.wheels, self.drivers.protocol)
        if self.drivers.protocol == "cia402":
            check_cia402_nodes(self.wheels, self.drivers.cia402)
            eds = self.drivers.cia402.eds_path()
            if not eds.is_file():
                why = f"{eds} is a directory, not an EDS file" if eds.is_dir() else f"no such EDS file: {eds}"
                raise FieldError(("drivers", "cia402", "eds"), why)
        else:
            for i, w in enumerate(self.wheels):
                if w.channel != 1:
                    raise _GeometryError(("wheels", i, "channel"), f"channel {w.channel}: only CANopen (drivers."
                                         "protocol cia402) nodes have more than one axis")
        return self

    @model_validator(mode="after")
    def _odrive_feedback(self) -> "RobotConfig":
        # the controller supervises ODrive axes by their cyclic heartbeat and encoder estimates
        if self.drivers.protocol != "odrive":
            return self
        o = self.drivers.odrive
        for name in ("heartbeat_ms", "encoder_ms"):
            if getattr(o, name) <= 0:
                raise FieldError(("drivers", "odrive", name), "must be > 0: the controller supervises the axes by "
                                 "their heartbeat and reads their encoder estimates")
        if o.encoder_ms / 1000.0 >= self.controller.feedback_timeout_s:
            raise FieldError(("controller", "feedback_timeout_s"),
                             f"must be longer than the axes' encoder period (drivers.odrive.encoder_ms "
                             f"{o.encoder_ms}), got {self.controller.feedback_timeout_s:g}")
        return self

    @model_validator(mode="after")
    def _dji(self) -> "RobotConfig":
        if self.drivers.protocol == "dji":
            check_dji(self)
        return self

    @model_validator(mode="after")
    def _start_inside(self) -> "RobotConfig":
        """The robot starts inside the arena's walls (outside them it could never reach the floor
        its scenario is about)."""
        size = self.plant.arena.size_m
        x, y, _ = self.plant.initial_pose
        if size is not None and (abs(x) >= size[0] / 2.0 or abs(y) >= size[1] / 2.0):
            raise FieldError(("plant", "initial_pose"),
                             f"({x:g}, {y:g}) m is outside the arena's walls (plant.arena.size_m "
                             f"{size[0]:g} x {size[1]:g} m around the origin)")
        return self

    @model_validator(mode="after")
    def _plant_step(self) -> "RobotConfig":
        # the drivers sample the plant once per period: a longer step holds the wheel speeds
        # still over several driver ticks and the velocity loops go unstable
        step = self.plant.step_s
        period = 1.0 / self.drivers.loop_rate_hz
        if step > period * (1 + 1e-9):
            raise FieldError(("plant", "step_s"),
                              f"must be <= the driver period {period * 1e3:g} ms (drivers.loop_rate_hz "
                              f"{self.drivers.loop_rate_hz:g}), got {step:g}")
        # A wheel that slips is braked by its motor's back-EMF, b = eta (Kt G)^2 / R, integrated
        # explicitly per plant step: stable only while b * step < 2 J (J: wheel + reflected rotor).
        for i, w in enumerate(self.wheels):
            m = self.wheel_motor(i)
            j = m.inertia_at_wheel_kgm2
            where = ("wheels", i, "motor") if w.motor.model_dump(exclude_none=True) else ("motor",)
            if j <= 0.0:
                raise FieldError(where, f"wheel {w.name} has no inertia (wheel_inertia_kgm2 and "
                                         "rotor_inertia_kgm2 both 0): a massless wheel cannot be simulated")
            b = m.gear_efficiency * (m.torque_constant_nm_per_a * m.gear_ratio) ** 2 / m.resistance_ohm
            if b * step > 2.0 * j:
                raise FieldError(("plant", "step_s"),
                                  f"must be <= {2 * j / b:.3g} s for wheel {w.name}'s motor (twice its time "
                                  f"constant J·R/(η·(Kt·G)²); longer steps make the plant diverge), got {step:g}")
        return self

    # Derived values, computed on demand (configs are frozen, so callers may cache them).
    @property
    def host_id_base(self) -> int:
        """Where the host frames are: bus.host_id_base, or the drivers protocol's default."""
        b = self.bus.host_id_base
        return HOST_ID_BASE_DEFAULT[self.drivers.protocol] if b is None else b

    def wheel_motor(self, i: int) -> MotorConfig:
        """The effective motor of wheel i: the shared section with the wheel's overrides."""
        over = self.wheels[i].motor.model_dump(exclude_none=True)
        return self.motor.model_copy(update=over) if over else self.motor

    @property
    def yaw_inertia_kgm2(self) -> float:
        """Configured yaw inertia, or ½·M·R² with R the largest |p_i| (thesis eq. 3.3)."""
        if self.chassis.yaw_inertia_kgm2 is not None:
            return self.chassis.yaw_inertia_kgm2
        r = max(math.hypot(*w.position_m) for w in self.wheels)
        return 0.5 * self.chassis.mass_kg * r * r

    def geometry(self):
        """The wheels as firmware.kinematics.WheelGeometry, in config order (slot order)."""

        return [WheelGeometry(x_m=w.position_m[0], y_m=w.position_m[1], beta_rad=w.beta_rad,
                              delta_rad=w.delta_rad, radius_m=w.radius_m) for w in self.wheels]

    def kinematics(self):
        """The firmware's kinematic model of this robot."""

        return Kinematics(self.geometry())


class _GeometryError(FieldError):
    """A geometry rule failed; `loc` points at the offending field."""


#: ODrive CAN Simple node ids (0x3F is the broadcast / unaddressed node)
ODRIVE_NODE_IDS = range(0, 0x3F)


#: CANopen node ids
CANOPEN_NODE_IDS = range(1, 128)


def check_cia402_nodes(wheels: list[WheelConfig], c: Cia402Config) -> None:
    """CANopen node ids 1..127, channels within channels_per_node, every channel of a node used
    at most once, the master's node id not a drive's."""
    for i, w in enumerate(wheels):
        if w.channel > c.channels_per_node:
            raise _GeometryError(("wheels", i, "channel"), f"channel {w.channel}: the drives have "
                                 f"{c.channels_per_node} channel(s) per node (drivers.cia402.channels_per_node)")
        if w.node_id == c.master_node_id:
            raise _GeometryError(("wheels", i, "node_id"), f"node id {w.node_id} is the master's "
                                 "(drivers.cia402.master_node_id): its heartbeats would clash")


def dji_top_rotor_rev_s(cfg: RobotConfig, slot: int) -> float:
    """The fastest a wheel's rotor turns (rev/s): the larger of its motor's free speed and the
    controller's wheel-speed limit, through the gearbox."""
    m = cfg.wheel_motor(slot)
    return max(m.free_speed_rad_s, cfg.controller.max_wheel_speed_rad_s) * m.gear_ratio / (2.0 * math.pi)


def check_dji(cfg: RobotConfig) -> None:
    """What DJI ESCs need: the rotor's 13-bit angle as the encoder, the feedback within the ESC's
    loop rate, and less than half a rotor turn between two feedback frames at the top speed
    (the host unwraps multi-turn positions from the angle alone)."""
    d = cfg.drivers
    for i, w in enumerate(cfg.wheels):
        m = cfg.wheel_motor(i)
        if m.encoder_cpr != 8192 or m.encoder_at != "motor":
            where = ("wheels", i, "motor") if w.motor.model_dump(exclude_none=True) else ("motor",)
            raise FieldError(where, f"a DJI ESC reports the rotor angle in 13 bits: encoder_cpr must be 8192 "
                                    f"at the motor, got {m.encoder_cpr} at the {m.encoder_at}")
    if d.dji.feedback_hz > d.loop_rate_hz * (1 + 1e-9):
        raise FieldError(("drivers", "dji", "feedback_hz"),
                         f"must be <= drivers.loop_rate_hz {d.loop_rate_hz:g} (the ESC sends from its loop), "
                         f"got {d.dji.feedback_hz:g}")
    slot = max(range(len(cfg.wheels)), key=lambda s: dji_top_rotor_rev_s(cfg, s))
    top = dji_top_rotor_rev_s(cfg, slot)
    need = 2.0 * top
    if not d.dji.feedback_hz > need:
        raise FieldError(("drivers", "dji", "feedback_hz"),
                         f"{d.dji.feedback_hz:g} Hz cannot unwrap the rotor angle: wheel {cfg.wheels[slot].name}'s "
                         f"rotor turns up to {top:.1f} rev/s ({top * 60:.0f} rpm), {top / d.dji.feedback_hz:.2f} turns "
                         f"between frames; needs > {need:.0f} Hz (less than half a turn)")


def check_node_ids(wheels: list[WheelConfig], protocol: str) -> None:
    """Every wheel's node id must have frames in the drivers' protocol: holocart.dbc's per-node
    frames (1..8), ODrive's 0..62, CANopen's 1..127, DJI ESC ids 1..8."""
    if protocol == "cia402":
        for i, w in enumerate(wheels):
            if w.node_id not in CANOPEN_NODE_IDS:
                raise _GeometryError(("wheels", i, "node_id"),
                                     f"node id {w.node_id} is not a CANopen node id (1..127)")
        return
    if protocol == "dji":
        for i, w in enumerate(wheels):
            if not 1 <= w.node_id <= 8:
                raise _GeometryError(("wheels", i, "node_id"),
                                     f"node id {w.node_id} is not a DJI ESC id (1..8, set with the ESC's button)")
        return
    if protocol == "odrive":
        for i, w in enumerate(wheels):
            if w.node_id not in ODRIVE_NODE_IDS:
                raise _GeometryError(("wheels", i, "node_id"),
                                     f"node id {w.node_id} is not an ODrive node id (0..62; 63 is the broadcast id)")
        return
    known = node_ids()
    for i, w in enumerate(wheels):
        if w.node_id not in known:
            raise _GeometryError(("wheels", i, "node_id"),
                                 f"node id {w.node_id} has no frames in bus/holocart.dbc "
                                 f"(defined: {known[0]}..{known[-1]})")


def check_geometry(wheels: list[WheelConfig]) -> None:
    """Reject layouts that cannot drive every body twist, with the reason (model.md, ch. 4)."""
    n = len(wheels)
    if n < 3:
        raise _GeometryError(("wheels",), f"a holonomic robot needs at least 3 wheels, got {n}")
    seen_names: dict[str, int] = {}
    seen_ids: dict[tuple[int, int], int] = {}
    for i, w in enumerate(wheels):
        if w.name in seen_names:
            raise _GeometryError(("wheels", i, "name"),
                                 f"duplicate wheel name '{w.name}' (also wheels[{seen_names[w.name]}])")
        seen_names[w.name] = i
        key = (w.node_id, w.channel)
        if key in seen_ids:
            raise _GeometryError(("wheels", i, "node_id"),
                                 f"duplicate CAN node id {w.node_id}" + (f" channel {w.channel}" if w.channel != 1 else "")
                                 + f" (also wheels[{seen_ids[key]}])")
        seen_ids[key] = i

    axes = [(math.cos(w.beta_rad + w.delta_rad), math.sin(w.beta_rad + w.delta_rad)) for w in wheels]
    if all(abs(axes[0][0] * a[1] - axes[0][1] * a[0]) < 1e-9 for a in axes[1:]):
        raise _GeometryError(("wheels",), "all roller axes are parallel: no wheel can push across them")
    p0 = wheels[0].position_m
    far = max(wheels, key=lambda w: math.dist(w.position_m, p0)).position_m
    d = (far[0] - p0[0], far[1] - p0[1])
    span = math.hypot(*d)
    if span < 1e-9 or all(abs(d[0] * (w.position_m[1] - p0[1]) - d[1] * (w.position_m[0] - p0[0]))
                          < 1e-9 * span for w in wheels):
        raise _GeometryError(("wheels",), "contact points are collinear: the robot cannot be steered in yaw")

    try:
        kin = Kinematics([WheelGeometry(x_m=w.position_m[0], y_m=w.position_m[1], beta_rad=w.beta_rad,
                                        delta_rad=w.delta_rad, radius_m=w.radius_m) for w in wheels])
    except ValueError as exc:  # the field bounds keep this out of reach; never a traceback
        raise _GeometryError(("wheels",), str(exc)) from None
    if kin.rank < 3:
        raise _GeometryError(("wheels",), f"Jacobian rank is {kin.rank} < 3: some body twist cannot be "
                                          "produced by any wheel speeds")
    if not kin.condition <= MAX_CONDITION:
        raise _GeometryError(("wheels",), f"Jacobian condition number {kin.condition:.3g} > {MAX_CONDITION:g}: "
                                          "the layout is nearly degenerate (some twist needs huge wheel speeds)")


# --- loading and error messages ------------------------------------------------------------------

MAX_FILE_BYTES = 1 << 20   # a robot config is a few kB; an arena with many obstacles some 100 kB
MAX_DEPTH = 32             # nested collections (a config needs 6)
MAX_NODES = 100_000        # nodes once every alias is expanded (a config has a few hundred)

_BOMS = ((codecs.BOM_UTF32_LE, "utf-32"), (codecs.BOM_UTF32_BE, "utf-32"), (codecs.BOM_UTF8, "utf-8-sig"),
         (codecs.BOM_UTF16_LE, "utf-16"), (codecs.BOM_UTF16_BE, "utf-16"))


def _encoding(raw: bytes) -> str:
    """The encoding YAML 1.2 (section 5.2) detects: a byte-order mark, else the pattern of zero
    bytes around the first character (a YAML file starts with an ASCII character), else UTF-8."""
    bom = next((e for b, e in _BOMS if raw.startswith(b)), None)
    if bom:
        return bom
    head = raw[:4]
    if len(head) == 4 and head[:3] == b"\0\0\0" and head[3]:
        return "utf-32-be"
    if len(head) == 4 and head[0] and head[1:] == b"\0\0\0":
        return "utf-32-le"
    if len(head) >= 2 and not head[0] and head[1]:
        return "utf-16-be"
    if len(head) >= 2 and head[0] and not head[1]:
        return "utf-16-le"
    return "utf-8"


def _decode(raw: bytes, source: str) -> str:
    """The text of a file: UTF-8, or UTF-16/32 (with a byte-order mark or detected as YAML does)."""
    enc = _encoding(raw)
    try:
        return raw.decode(enc)
    except UnicodeDecodeError as exc:
        before = raw[:exc.start].decode(enc, errors="replace")
        line = before.count("\n") + 1
        col = len(before) - (before.rfind("\n") + 1) + 1
        if enc == "utf-8":
            raise ConfigError(f"{source}:{line}: not UTF-8 text: byte 0x{raw[exc.start]:02x} at column {col} "
                              "(save the file as UTF-8)") from None
        raise ConfigError(f"{source}:{line}: not {enc.upper()} text (as its first bytes say): "
                          f"{exc.reason} at column {col}") from None


def _yaml_error(exc: yaml.YAMLError, source: str, text: str) -> ConfigError:
    """One line for a YAML error: where (the problem's line) and what."""
    if isinstance(exc, yaml.reader.ReaderError):
        pos = exc.position if isinstance(exc.position, int) else 0
        line = text.count("\n", 0, pos) + 1
        what = f"character U+{exc.character:04X}" if isinstance(exc.character, int) else "a character"
        hint = " (a binary file?)" if exc.character == 0 else ""
        return ConfigError(f"{source}:{line}: invalid YAML: {what} is not allowed in a YAML file{hint}")
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).strip().splitlines()[0]
    context = getattr(exc, "context", None)
    if context and problem.startswith("but "):  # "expected a single document ..., but found another"
        problem = f"{context}, {problem}"
    where = f"{source}:{mark.line + 1}" if mark else source
    return ConfigError(f"{where}: invalid YAML: {problem}")


class YamlLoader(yaml.SafeLoader):
    """What every holocart file and --set value is read with: PyYAML's safe loader, reading `1e-3`
    and `1.0e6` as numbers as YAML 1.2 does (YAML 1.1 wants `1.0e-3` and `1.0e+6`; PyYAML makes
    the others strings, which the strict models would refuse as numbers). "1e-3" quoted is text."""


YamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"), list("-+.0123456789"))


def _event_loader():
    return getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser: ~20x faster here


def _check_structure(text: str, source: str) -> None:
    """Refuse nesting deeper than MAX_DEPTH and aliases expanding past MAX_NODES (alias bombs).

    Works on the parser's event stream, which builds no tree and never recurses: each anchor's
    expanded size and height are known when its node ends, so an alias costs O(1) and the loader
    refuses at the first event past a bound, before anything is expanded. libyaml's parser does
    the scan when it is there (fast); anything it rejects is scanned again by PyYAML's own, so
    the message is the same either way.
    """
    loader = _event_loader()
    try:
        _scan(text, source, loader)
    except yaml.YAMLError as exc:
        if loader is yaml.SafeLoader:
            raise _yaml_error(exc, source, text) from None
        try:
            _scan(text, source, yaml.SafeLoader)
        except yaml.YAMLError as exc2:
            raise _yaml_error(exc2, source, text) from None
        raise _yaml_error(exc, source, text) from None


def _scan(text: str, source: str, loader) -> None:
    anchors: dict[str, tuple[int, int]] = {}   # anchor -> (expanded nodes, collection height)
    stack: list[list] = []                      # open collections: [anchor, nodes, height]
    total = 0

    def where(ev) -> str:
        return f"{source}:{ev.start_mark.line + 1}" if ev.start_mark else source

    for ev in yaml.parse(text, Loader=loader):
        if isinstance(ev, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
            stack.append([ev.anchor, 1, 1])
            total += 1
            if len(stack) > MAX_DEPTH:
                raise ConfigError(f"{where(ev)}: nested more than {MAX_DEPTH} levels deep")
            continue
        if isinstance(ev, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
            anchor, n, h = stack.pop()
            if anchor is not None:
                anchors[anchor] = (n, h)
            if stack:
                stack[-1][1] += n
                stack[-1][2] = max(stack[-1][2], h + 1)
            continue
        if isinstance(ev, yaml.ScalarEvent):
            n, h = 1, 0
            if ev.anchor is not None:
                anchors[ev.anchor] = (1, 0)
        elif isinstance(ev, yaml.AliasEvent):
            if ev.anchor not in anchors:
                if any(f[0] == ev.anchor for f in stack):
                    raise ConfigError(f"{where(ev)}: alias *{ev.anchor} is inside the node it names "
                                      "(a recursive structure)")
                continue  # undefined: the composer reports it
            n, h = anchors[ev.anchor]
            if len(stack) + h > MAX_DEPTH:
                raise ConfigError(f"{where(ev)}: alias *{ev.anchor} nests the file more than {MAX_DEPTH} "
                                  "levels deep")
        else:
            continue
        total += n
        if stack:
            stack[-1][1] += n
            stack[-1][2] = max(stack[-1][2], h + 1)
        if total > MAX_NODES:
            raise ConfigError(f"{where(ev)}: the file expands to more than {MAX_NODES} values "
                              "(aliases repeated over and over?)")


def _refuse_duplicate_keys(root, source: str) -> None:
    """PyYAML keeps the last of two equal keys silently: a setting written twice would lose one.
    Walks the composed nodes (before merge keys are applied), each node once however many aliases
    name it."""
    todo = [root] if root is not None else []
    seen: set[int] = set()
    while todo:
        node = todo.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            keys: dict[str, int] = {}
            for k, v in node.value:
                if isinstance(k, yaml.ScalarNode):
                    if k.value in keys:
                        raise ConfigError(f"{source}:{k.start_mark.line + 1}: duplicate key '{k.value}' (also "
                                          f"line {keys[k.value]}): each key may appear once")
                    keys[k.value] = k.start_mark.line + 1
                todo.append(v)
        elif isinstance(node, yaml.SequenceNode):
            todo.extend(node.value)


def _compose(text: str, source: str) -> tuple[Any, Any]:
    """(data, root node) of one YAML document, after _check_structure bounded it and
    _refuse_duplicate_keys found every key once."""
    _check_structure(text, source)
    loader = YamlLoader(text)
    try:
        node = loader.get_single_node()
        _refuse_duplicate_keys(node, source)
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, source, text) from None
    finally:
        loader.dispose()
    return data, node


def set_value(raw: str) -> Any:
    """The value of a `--set PATH=VALUE` as --set reads it (the loader and checks of every file);
    ConfigError for text that is not one valid YAML value."""
    return _compose(raw, "")[0]


def _lines_of(root) -> dict[tuple, int]:
    """YAML path -> 1-based line, for keys and sequence items. A node reached again through an
    alias is not walked again: the map grows with the file, not with what aliases expand to."""
    lines: dict[tuple, int] = {}
    seen: set[int] = set()
    todo: list[tuple[Any, tuple]] = [(root, ())] if root is not None else []
    while todo:
        node, path = todo.pop()
        lines.setdefault(path, node.start_mark.line + 1)
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                key = k.value if isinstance(k, yaml.ScalarNode) else None
                if key is None:
                    continue
                lines.setdefault(path + (key,), k.start_mark.line + 1)
                todo.append((v, path + (key,)))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                lines.setdefault(path + (i,), v.start_mark.line + 1)
                todo.append((v, path + (i,)))
    return lines


@functools.lru_cache(maxsize=8)
def line_map(text: str) -> dict[tuple, int]:
    """YAML path -> 1-based line, for keys and sequence items (read only: it is cached)."""
    try:
        _check_structure(text, "")
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except (yaml.YAMLError, ConfigError):
        return {}
    return _lines_of(root)


def format_loc(loc: tuple) -> str:
    """('wheels', 2, 'radius_m') → 'wheels[2].radius_m'."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


_MESSAGES = {
    "greater_than": lambda e: f"must be > {e['ctx']['gt']:g}",
    "greater_than_equal": lambda e: f"must be >= {e['ctx']['ge']:g}",
    "less_than": lambda e: f"must be < {e['ctx']['lt']:g}",
    "less_than_equal": lambda e: f"must be <= {e['ctx']['le']:g}",
    "missing": lambda e: ("required field is missing" if not isinstance(e["loc"][-1], int)
                          else f"too few items (item {e['loc'][-1]} is missing)"),
    "float_parsing": lambda e: "must be a number",
    "float_type": lambda e: "must be a number",
    "int_parsing": lambda e: "must be an integer",
    "int_type": lambda e: ("must be a finite number" if isinstance(e["input"], float) and not math.isfinite(e["input"])
                           else "must be an integer"),
    "int_from_float": lambda e: "must be an integer",
    "bool_parsing": lambda e: "must be true or false",
    "bool_type": lambda e: "must be true or false",
    "string_type": lambda e: "must be a string",
    "list_type": lambda e: "must be a list",
    "tuple_type": lambda e: "must be a list",
    "dict_type": lambda e: "must be a mapping",
    "model_type": lambda e: "must be a mapping",
    "too_short": lambda e: f"needs at least {e['ctx'].get('min_length')} items",
    "too_long": lambda e: f"takes at most {e['ctx'].get('max_length')} items",
    "literal_error": lambda e: f"must be one of {e['ctx']['expected']}",
    "string_too_short": lambda e: "must not be empty",
    "finite_number": lambda e: "must be a finite number",
}


def _model_at(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The pydantic model class that owns the field at loc[:-1] (for 'did you mean')."""

    cur: Any = model
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        if not (isinstance(cur, type) and issubclass(cur, BaseModel)) or part not in cur.model_fields:
            return None
        ann = cur.model_fields[part].annotation
        # unwrap Optional / list / Annotated to the model class inside
        stack = [ann]
        cur = None
        while stack:
            t = stack.pop()
            if isinstance(t, type) and issubclass(t, BaseModel):
                cur = t
                break
            stack.extend(typing.get_args(t))
        if cur is None:
            return None
    return cur if isinstance(cur, type) and issubclass(cur, BaseModel) else None


def _describe(model: type[BaseModel], err: dict) -> str:
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.endswith("]")))
    kind = err["type"]
    if kind == "extra_forbidden":
        key = loc[-1] if loc else "?"
        owner = _model_at(model, loc)
        hint = ""
        if owner is not None:
            close = difflib.get_close_matches(str(key), list(owner.model_fields), n=1, cutoff=0.75)
            if close:
                hint = f" (did you mean '{close[0]}'?)"
        return f"unknown key '{key}'{hint}"
    if kind == "value_error":
        msg = str(err.get("ctx", {}).get("error", err["msg"]))
        return msg
    text = _MESSAGES.get(kind, lambda e: e["msg"][0].lower() + e["msg"][1:])(err)
    if kind != "missing" and "input" in err and not isinstance(err["input"], (dict, list)):
        v = err["input"]
        got = repr(v) if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else str(v)   # YAML's true
        text += f", got {got if len(got) <= 60 else got[:57] + '...'}"
    return text


_UNION_TAGS = {"int", "str", "float", "bool"}


def _clean_loc(loc: tuple) -> tuple:
    """Drop pydantic's union/tagged branch names (e.g. 'tuple[float, float]', 'int') from a location."""
    return tuple(p for p in loc if isinstance(p, int)
                 or not (any(c in p for c in "[]|,") or p in _UNION_TAGS))


def validate(model: type[BaseModel], data: Any, source: str, text: str = "",
             overrides: dict[tuple, str] | None = None) -> Any:
    """Validate `data` against `model`, raising ConfigError with 'source:line: path: message'.

    `overrides` maps the paths that --set changed to their --set text: an error in one of them
    names the --set instead of the file line that no longer holds the value.
    """
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # an unknown key usually explains a "missing" one next to it (a typo): report it first
        err = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        loc = _clean_loc(tuple(err["loc"]))
        cause = err.get("ctx", {}).get("error")
        if isinstance(cause, FieldError):
            loc = loc + tuple(cause.loc)
            msg = str(cause)
        else:
            msg = _describe(model, {**err, "loc": loc})
        raise ConfigError(f"{where_is(loc, source, text, overrides)}: {format_loc(loc)}: {msg}") from None


def where_is(loc: tuple, source: str, text: str = "", overrides: dict[tuple, str] | None = None) -> str:
    """'file:line' of the field at loc (or its nearest enclosing key), or 'file: --set ...'."""
    lines = line_map(text) if text else {}
    for path, item in (overrides or {}).items():
        # the field was set there, or the --set made the key that is wrong (the file has no such key)
        if loc[:len(path)] == path or (path[:len(loc)] == loc and loc and loc not in lines):
            return f"{source}: --set {item}"
    line = next((lines[loc[:k]] for k in range(len(loc), -1, -1) if loc[:k] in lines), None)
    where = f"{source}:{line}" if line else source
    changed = next((item for path, item in (overrides or {}).items() if path[:len(loc)] == loc), None)
    return where + (f" (after --set {changed})" if changed else "")


def read_yaml(path: str | Path) -> tuple[Any, str]:
    """Read and parse a YAML file safely; ConfigError names the file and line on failure.

    Refused, each in one line: unreadable files, more than MAX_FILE_BYTES, text that is not
    UTF-8 (or UTF-16/32 with a byte-order mark), invalid YAML, nesting deeper than MAX_DEPTH,
    aliases expanding past MAX_NODES, a key written twice in one mapping, and anything but a
    mapping at the top.
    """
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_FILE_BYTES // 1024} KiB, too big for a holocart file")
    text = _decode(raw, str(path))
    data, _ = _compose(text, str(path))
    if data is None:
        raise ConfigError(f"{path}: the file is empty: it must hold a mapping of sections")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the file must hold a mapping of sections, got {type(data).__name__}")
    return data, text


def _unshare(value: Any) -> Any:
    """A copy of plain YAML data in which no dict or list is shared (aliases make shared ones):
    an override then changes the one place it names. Bounded by _check_structure."""
    if isinstance(value, dict):
        return {k: _unshare(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_unshare(v) for v in value]
    return value


MAX_SET_DEPTH = 16


def parse_overrides(data: dict, overrides: list[str] | tuple[str, ...], source: str
                    ) -> tuple[dict, dict[tuple, str]]:
    """Apply `section.field=value` overrides (values parsed as YAML) to a loaded mapping.

    Returns the new data and {path: the --set text} of what changed (for error messages).
    Each malformed override is a one-line ConfigError naming it.
    """
    data = _unshare(data)
    changed: dict[tuple, str] = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{source}: --set {item}: expected PATH=VALUE, e.g. controller.loop_rate_hz=100")
        parts = [p.strip() for p in key.strip().split(".")]
        if any(not p for p in parts):
            raise ConfigError(f"{source}: --set {item}: empty name in the path (use section.field, or "
                              "wheels.0.field)")
        if len(parts) > MAX_SET_DEPTH:
            raise ConfigError(f"{source}: --set {item}: path deeper than {MAX_SET_DEPTH} names")
        try:
            value = set_value(raw)
        except ConfigError as exc:
            reason = str(exc).split(": ", 1)[-1].removeprefix("invalid YAML: ")
            raise ConfigError(f"{source}: --set {item}: the value is not valid YAML: {reason}") from None
        node: Any = data
        path: list = []
        for depth, part in enumerate(parts):
            here = ".".join(parts[:depth]) or source
            last = depth == len(parts) - 1
            if isinstance(node, list):
                if not (part.isdigit() and int(part) < len(node)):
                    items = f"0..{len(node) - 1}" if node else "none"
                    raise ConfigError(f"{source}: --set {item}: {here} is a list: no item {part!r} (items: {items})")
                index: Any = int(part)
            elif isinstance(node, dict):
                index = part
            else:
                raise ConfigError(f"{source}: --set {item}: {here} is a value ({node!r}), not a section")
            path.append(index)
            if last:
                node[index] = value
            else:
                if isinstance(node, dict) and index not in node:
                    node[index] = {}
                node = node[index]
        changed[tuple(path)] = item
    return data, changed


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...], source: str) -> dict:
    """Apply `section.field=value` overrides (values parsed as YAML) to a loaded mapping.

    Wheel fields are addressed by index: `wheels.0.radius_m=0.06`. The result is validated like
    the file itself, so a bad override fails with the same one-line error.
    """
    return parse_overrides(data, overrides, source)[0]


def load_robot(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> RobotConfig:
    """Load and validate a robot YAML file into a frozen RobotConfig, or raise ConfigError.

    `overrides` are `section.field=value` strings applied before validation (the CLI's --set).
    """
    data, text = read_yaml(path)
    changed: dict[tuple, str] = {}
    if overrides:
        data, changed = parse_overrides(data, overrides, str(path))
    cfg = validate(RobotConfig, data, str(path), text, changed)
    _check_ids(cfg, str(path), text, changed)
    _check_budget(cfg, str(path), text)
    return cfg


def _check_ids(cfg: RobotConfig, source: str, text: str, changed: dict[tuple, str]) -> None:
    """Reject a config in which two parties claim one CAN id (bus/idmap.py lists who claims what):
    a host frame inside a driver's frames or an ODrive node's block, or in a reserved range."""
    from holocart.bus.idmap import id_map

    clash = id_map(cfg).collisions
    if clash:
        c = clash[0]
        loc = c.loc
        raise ConfigError(f"{where_is(loc, source, text, changed)}: {format_loc(loc)}: {c.text}")


def _check_budget(cfg: RobotConfig, source: str, text: str) -> None:
    """Reject a config whose worst-case bus load exceeds 100 % (bus/budget.py computes it)."""
    b = static_budget(cfg)
    if b.worst_pct > 100.0:
        line = line_map(text).get(("bus",), None) if text else None
        where = f"{source}:{line}" if line else source
        if cfg.drivers.protocol == "odrive":
            from holocart.bus.budget import WARN_PCT, odrive_advice

            raise ConfigError(f"{where}: bus: worst-case load {b.worst_pct:.1f} % > 100 % at "
                              f"{cfg.bus.bitrate} bit/s: {odrive_advice(b, WARN_PCT)}")
        raise ConfigError(f"{where}: bus: worst-case load {b.worst_pct:.1f} % > 100 % at "
                          f"{cfg.bus.bitrate} bit/s: " + ("lengthen drivers.cia402.sync_period_ms" if cfg.drivers.protocol == "cia402"
                                                   else "lower loop or feedback rates, or use packed setpoints"))
