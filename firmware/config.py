"""The robot description: one YAML file, validated once into frozen typed objects.

Every part (model, controller, drivers, plant, bus) reads the same `RobotConfig`. Units are SI
and carried in the field names (`radius_m`, `mass_kg`); angles people write are in degrees
(`*_deg`) and exposed in radians by properties. Errors are one line:
`configs/x.yaml:14: wheels[2].radius_m: must be > 0, got -0.05`.
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Point = tuple[float, float]


class ConfigError(ValueError):
    """A robot or scenario file is invalid; str() is the one-line message for the user."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --- motor and gearbox ---------------------------------------------------------------------------

class MotorConfig(_Model):
    """DC motor, gearbox and encoder of one wheel (shared defaults, per-wheel overrides)."""

    torque_constant_nm_per_a: PosFloat = 0.0385
    resistance_ohm: PosFloat = 0.6
    supply_voltage_v: PosFloat = 24.0
    current_limit_a: PosFloat = 8.0
    gear_ratio: PosFloat = 19.0
    gear_efficiency: Annotated[float, Field(gt=0, le=1)] = 1.0
    rotor_inertia_kgm2: NonNegFloat = 1.2e-5
    wheel_inertia_kgm2: NonNegFloat = 1.0e-3
    encoder_cpr: Annotated[int, Field(gt=0)] = 4096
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


class MotorOverride(_Model):
    """Per-wheel changes to the shared motor section; unset fields keep the shared value."""

    torque_constant_nm_per_a: PosFloat | None = None
    resistance_ohm: PosFloat | None = None
    supply_voltage_v: PosFloat | None = None
    current_limit_a: PosFloat | None = None
    gear_ratio: PosFloat | None = None
    gear_efficiency: Annotated[float, Field(gt=0, le=1)] | None = None
    rotor_inertia_kgm2: NonNegFloat | None = None
    wheel_inertia_kgm2: NonNegFloat | None = None
    encoder_cpr: Annotated[int, Field(gt=0)] | None = None
    encoder_at: Literal["motor", "wheel"] | None = None


# --- chassis and wheels --------------------------------------------------------------------------

class ChassisConfig(_Model):
    """Rigid chassis: mass, yaw inertia (default ½·M·R², thesis eq. 3.3) and footprint polygon."""

    mass_kg: PosFloat
    yaw_inertia_kgm2: PosFloat | None = None
    footprint_m: list[Point] | None = Field(default=None, min_length=3)


class WheelConfig(_Model):
    """One roller-carrying wheel, in the body frame (REP-103)."""

    name: Annotated[str, Field(min_length=1)]
    position_m: Point
    rolling_direction_deg: float = 0.0
    radius_m: PosFloat
    roller_angle_deg: float = 0.0
    inverted: bool = False
    node_id: Annotated[int, Field(ge=1, le=127)]
    motor: MotorOverride = MotorOverride()

    @field_validator("roller_angle_deg")
    @classmethod
    def _roller_angle(cls, v: float) -> float:
        if not abs(v) < 90.0:
            raise ValueError(f"|roller angle| must be < 90 deg (90 is a plain wheel), got {v:g}")
        return v

    @property
    def beta_rad(self) -> float:
        return math.radians(self.rolling_direction_deg)

    @property
    def delta_rad(self) -> float:
        return math.radians(self.roller_angle_deg)


# --- firmware nodes ------------------------------------------------------------------------------

class ControllerConfig(_Model):
    """Motion controller: loop rate, limits, timeouts, what it publishes."""

    loop_rate_hz: PosFloat = 1000.0
    max_wheel_speed_rad_s: PosFloat = 25.0
    max_linear_speed_m_s: PosFloat = 1.5
    max_angular_speed_rad_s: PosFloat = 4.0
    max_linear_accel_m_s2: PosFloat = 2.0
    max_angular_accel_rad_s2: PosFloat = 8.0
    stop_linear_decel_m_s2: PosFloat = 3.0
    stop_angular_decel_rad_s2: PosFloat = 12.0
    command_timeout_s: PosFloat = 0.25
    feedback_timeout_s: PosFloat = 0.05
    feedforward: bool = True
    auto_enable: bool = False
    odometry_rate_hz: PosFloat = 100.0
    state_rate_hz: PosFloat = 10.0


class StopModes(_Model):
    """How a driver stops its wheel, per fault class.

    ramp: brake along `stop_ramp_rad_s2`, then take the torque off (a stop category 1);
    coast: take the torque off at once (category 0, what ODrive does on every error).
    A failed motor path (over-current, encoder loss) cannot brake under control: it always coasts.
    """

    estop: Literal["ramp", "coast"] = "ramp"
    command: Literal["ramp", "coast"] = "ramp"     # a setpoint out of range, an id clash
    watchdog: Literal["ramp", "coast"] = "ramp"    # no setpoint for watchdog_timeout_s
    loop: Literal["ramp", "coast"] = "ramp"        # the driver's own loop stalled (tick gap)
    hardware: Literal["coast"] = "coast"           # over-current, encoder loss


class DriversConfig(_Model):
    """Motor drivers (one per wheel): velocity loop, watchdog, fault thresholds, transmit rates."""

    loop_rate_hz: PosFloat = 1000.0
    velocity_kp_nm_s_per_rad: NonNegFloat = 0.5
    velocity_ki_nm_per_rad: NonNegFloat = 5.0
    speed_filter_hz: PosFloat = 150.0
    speed_window_s: PosFloat = 0.006
    watchdog_timeout_s: PosFloat = 0.1
    stop_ramp_rad_s2: PosFloat = 200.0
    stop_mode: StopModes = StopModes()
    max_speed_rad_s: PosFloat | None = None   # None: the controller's max_wheel_speed_rad_s
    overcurrent_time_s: PosFloat = 1.0
    encoder_loss_time_s: PosFloat = 0.2
    feedback_rate_hz: PosFloat = 500.0
    heartbeat_rate_hz: PosFloat = 10.0
    auto_enable: bool = False


# --- bus -----------------------------------------------------------------------------------------

class ProtocolConfig(_Model):
    """Wire-protocol choices (the frames themselves live in bus/holocart.dbc)."""

    setpoints: Literal["packed", "per_wheel"] = "packed"
    command_rate_hz: PosFloat = 50.0


class BusConfig(_Model):
    """Which python-can bus to open for real-time runs; lockstep runs use the lockstep bus."""

    interface: Annotated[str, Field(min_length=1)] = "virtual"
    channel: str = "holocart"
    bitrate: Annotated[int, Field(gt=0)] = 1_000_000
    options: dict[str, Any] = Field(default_factory=dict)
    protocol: ProtocolConfig = ProtocolConfig()


# --- plant ---------------------------------------------------------------------------------------

class CircleObstacle(_Model):
    center_m: Point
    radius_m: PosFloat


class Obstacle(_Model):
    """A static obstacle: a convex polygon or a circle (exactly one of the two)."""

    polygon_m: list[Point] | None = Field(default=None, min_length=3)
    circle: CircleObstacle | None = None

    @model_validator(mode="after")
    def _one_shape(self) -> "Obstacle":
        if (self.polygon_m is None) == (self.circle is None):
            raise ValueError("give exactly one of polygon_m or circle")
        return self


class FrictionPatch(_Model):
    """A region of the floor with its own friction (e.g. a low-μ patch for slip scenarios)."""

    polygon_m: list[Point] = Field(min_length=3)
    friction_mu: NonNegFloat


class ArenaConfig(_Model):
    """Walls around the origin (a size_m rectangle; omit for open floor), obstacles, patches."""

    size_m: tuple[PosFloat, PosFloat] | None = (10.0, 10.0)
    obstacles: list[Obstacle] = Field(default_factory=list)
    patches: list[FrictionPatch] = Field(default_factory=list)


class PlantConfig(_Model):
    """The simulated hardware: floor friction, losses, step size, arena, start pose."""

    friction_mu: NonNegFloat = 0.8
    rolling_resistance_m: NonNegFloat = 0.0005
    bearing_friction_nm: NonNegFloat = 0.002
    step_s: PosFloat = 0.0005
    friction_iterations: Annotated[int, Field(ge=1)] = 4
    load_transfer: bool = False
    encoder_noise_counts: NonNegFloat = 0.0
    initial_pose: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="start pose in the world: [x_m, y_m, heading_deg]")
    arena: ArenaConfig = ArenaConfig()


# --- the robot -----------------------------------------------------------------------------------

class RobotConfig(_Model):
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

    # Derived values, computed on demand (configs are frozen, so callers may cache them).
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
        from firmware.kinematics import WheelGeometry

        return [WheelGeometry(x_m=w.position_m[0], y_m=w.position_m[1], beta_rad=w.beta_rad,
                              delta_rad=w.delta_rad, radius_m=w.radius_m) for w in self.wheels]

    def kinematics(self):
        """The firmware's kinematic model of this robot."""
        from firmware.kinematics import Kinematics

        return Kinematics(self.geometry())


class _GeometryError(ValueError):
    """A geometry rule failed; `loc` points at the offending field."""

    def __init__(self, loc: tuple, msg: str):
        super().__init__(msg)
        self.loc = loc


def check_geometry(wheels: list[WheelConfig]) -> None:
    """Reject layouts that cannot drive every body twist, with the reason (model.md, ch. 4)."""
    n = len(wheels)
    if n < 3:
        raise _GeometryError(("wheels",), f"a holonomic robot needs at least 3 wheels, got {n}")
    seen_names: dict[str, int] = {}
    seen_ids: dict[int, int] = {}
    for i, w in enumerate(wheels):
        if w.name in seen_names:
            raise _GeometryError(("wheels", i, "name"),
                                 f"duplicate wheel name '{w.name}' (also wheels[{seen_names[w.name]}])")
        seen_names[w.name] = i
        if w.node_id in seen_ids:
            raise _GeometryError(("wheels", i, "node_id"),
                                 f"duplicate CAN node id {w.node_id} (also wheels[{seen_ids[w.node_id]}])")
        seen_ids[w.node_id] = i
    from bus.dbc import node_ids

    known = node_ids()
    for i, w in enumerate(wheels):
        if w.node_id not in known:
            raise _GeometryError(("wheels", i, "node_id"),
                                 f"node id {w.node_id} has no frames in bus/holocart.dbc "
                                 f"(defined: {known[0]}..{known[-1]})")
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
    from firmware.kinematics import Kinematics, WheelGeometry

    kin = Kinematics([WheelGeometry(x_m=w.position_m[0], y_m=w.position_m[1], beta_rad=w.beta_rad,
                                    delta_rad=w.delta_rad, radius_m=w.radius_m) for w in wheels])
    if kin.rank < 3:
        raise _GeometryError(("wheels",), f"Jacobian rank is {kin.rank} < 3: some body twist cannot be "
                                          "produced by any wheel speeds")


# --- loading and error messages ------------------------------------------------------------------

def _line_map(text: str) -> dict[tuple, int]:
    """YAML path → 1-based line, for keys and sequence items, from the composed node tree."""
    lines: dict[tuple, int] = {}
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return lines

    def walk(node, path):
        lines.setdefault(path, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                key = k.value
                lines[path + (key,)] = k.start_mark.line + 1
                walk(v, path + (key,))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                lines[path + (i,)] = v.start_mark.line + 1
                walk(v, path + (i,))

    if root is not None:
        walk(root, ())
    return lines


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
    "int_type": lambda e: "must be an integer",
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
}


def _model_at(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The pydantic model class that owns the field at loc[:-1] (for 'did you mean')."""
    import typing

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
        text += f", got {err['input']!r}" if isinstance(err["input"], str) else f", got {err['input']}"
    return text


def _clean_loc(loc: tuple) -> tuple:
    """Drop pydantic's union/tagged branch names (e.g. 'tuple[float, float]') from a location."""
    return tuple(p for p in loc if isinstance(p, int) or not any(c in p for c in "[]|,"))


def validate(model: type[BaseModel], data: Any, source: str, text: str = "") -> Any:
    """Validate `data` against `model`, raising ConfigError with 'source:line: path: message'."""
    lines = _line_map(text) if text else {}
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # an unknown key usually explains a "missing" one next to it (a typo): report it first
        err = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        loc = _clean_loc(tuple(err["loc"]))
        cause = err.get("ctx", {}).get("error")
        if isinstance(cause, _GeometryError):
            loc = loc + cause.loc[len(loc):] if loc else cause.loc
            msg = str(cause)
        else:
            msg = _describe(model, {**err, "loc": loc})
        line = None
        for k in range(len(loc), -1, -1):
            if loc[:k] in lines:
                line = lines[loc[:k]]
                break
        where = f"{source}:{line}" if line else source
        raise ConfigError(f"{where}: {format_loc(loc)}: {msg}") from None


def read_yaml(path: str | Path) -> tuple[Any, str]:
    """Read and parse a YAML file safely; ConfigError names the file and line on failure."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise ConfigError(f"{where}: invalid YAML: {problem}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the file must hold a mapping of sections, got {type(data).__name__}")
    return data, text


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...], source: str) -> dict:
    """Apply `section.field=value` overrides (values parsed as YAML) to a loaded mapping.

    Wheel fields are addressed by index: `wheels.0.radius_m=0.06`. The result is validated like
    the file itself, so a bad override fails with the same one-line error.
    """
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item}: expected PATH=VALUE, e.g. controller.loop_rate_hz=100")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise ConfigError(f"--set {item}: the value is not valid YAML") from None
        node: Any = data
        parts = key.strip().split(".")
        for depth, part in enumerate(parts[:-1]):
            nxt = node[int(part)] if isinstance(node, list) and part.isdigit() and int(part) < len(node) \
                else node.setdefault(part, {}) if isinstance(node, dict) else None
            if not isinstance(nxt, (dict, list)):
                raise ConfigError(f"--set {item}: {'.'.join(parts[:depth + 1])} is not a section of {source}")
            node = nxt
        last = parts[-1]
        if isinstance(node, list):
            if not (last.isdigit() and int(last) < len(node)):
                raise ConfigError(f"--set {item}: no item {last} in {'.'.join(parts[:-1])}")
            node[int(last)] = value
        else:
            node[last] = value
    return data


def load_robot(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> RobotConfig:
    """Load and validate a robot YAML file into a frozen RobotConfig, or raise ConfigError.

    `overrides` are `section.field=value` strings applied before validation (the CLI's --set).
    """
    data, text = read_yaml(path)
    if overrides:
        data = apply_overrides(data, overrides, str(path))
    cfg = validate(RobotConfig, data, str(path), text)
    _check_budget(cfg, str(path), text)
    return cfg


def _check_budget(cfg: RobotConfig, source: str, text: str) -> None:
    """Reject a config whose worst-case bus load exceeds 100 % (bus/budget.py computes it)."""
    try:
        from bus.budget import static_budget
    except ImportError:  # bus layer not built yet
        return
    b = static_budget(cfg)
    if b.worst_pct > 100.0:
        line = _line_map(text).get(("bus",), None) if text else None
        where = f"{source}:{line}" if line else source
        raise ConfigError(f"{where}: bus: worst-case load {b.worst_pct:.1f} % > 100 % at "
                          f"{cfg.bus.bitrate} bit/s: lower loop or feedback rates, or use packed setpoints")
