"""Scenario files: a timeline of twist phases, faults at times, and expectations checked by the bench.

A bench engineer writes one YAML per test case (configs/scenarios/*.yaml). Validation uses the same
one-line `file:line: field: reason` errors as robot configs, and the same bounds: every number is
finite and within a physical range. It refuses anything timed after the scenario's end. A wheel
is named by slot, by name, or by a geometric role (`front_left`, ...) that resolves on any robot,
so that every shipped scenario runs on every shipped robot.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import Field, field_validator, model_validator

from holocart.firmware.config import ConfigError, ConfigModel, FieldError, FromList, line_map, read_yaml, validate

PosFloat = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Time = Annotated[float, Field(ge=0.0, le=100_000.0)]           # s from the start of the run
Span = Annotated[float, Field(gt=0.0, le=100_000.0)]           # s
Speed = Annotated[float, Field(ge=-100.0, le=100.0)]           # m/s or rad/s of a commanded twist
Tolerance = Annotated[float, Field(gt=0.0, le=10_000.0)]
WorldCoord = Annotated[float, Field(ge=-10_000.0, le=10_000.0)]   # m, in the world (arena)

#: times closer than this are the same instant (sums of phase lengths in floating point)
TIME_EPS_S = 1e-9


class Phase(ConfigModel):
    """One segment of the twist stream: hold `twist` (vx, vy, wz) for `for_s` seconds.

    `stream: false` sends nothing during the phase (the twist stream stops, so the controller's
    command timeout must bring the robot to rest).
    """

    name: Annotated[str, Field(min_length=1)]
    for_s: Annotated[float, Field(gt=0.0, le=3600.0)]
    twist: Annotated[tuple[Speed, Speed, Speed], FromList] = (0.0, 0.0, 0.0)
    frame: Literal["body", "field"] = "body"
    stream: bool = True


WheelRef = Union[int, str]
#: frames a scenario names by what they carry; the robot's drivers protocol says which ids they are
FRAME_KINDS = ("setpoint", "feedback", "heartbeat")

_BUS_FAULT = ("for_s", "ids", "frames", "wheels", "probability")
_ON_A_WHEEL = ("wheel", "for_s")
#: event kind -> the fields it takes besides at_s and do (what the bench reads for it): `for_s`
#: only where something ends; bus_off takes a node off the bus whole (no ids, no probability)
EVENT_FIELDS: dict[str, tuple[str, ...]] = {
    "drop": _BUS_FAULT, "delay": _BUS_FAULT + ("delay_s",), "duplicate": _BUS_FAULT, "corrupt": _BUS_FAULT,
    "bus_off": ("for_s",),
    "driver_silent": _ON_A_WHEEL, "driver_reset": ("wheel",), "encoder_dead": _ON_A_WHEEL,
    "encoder_noise": _ON_A_WHEEL, "encoder_missed": _ON_A_WHEEL,
    "friction": ("friction_mu", "for_s"),
    "estop": (), "reset": (), "enable": (), "disable": (),
    "inject": ("frame_id", "data", "setpoint_rad_s", "wheels", "frames", "period_s", "for_s"),
}


class Event(ConfigModel):
    """Something that happens at `at_s`: a fault, a command, or the end of a fault (`for_s`)."""

    at_s: Time
    do: Literal["drop", "delay", "duplicate", "corrupt", "bus_off", "driver_silent", "driver_reset",
                "encoder_dead", "encoder_noise", "encoder_missed", "friction", "estop", "reset",
                "enable", "disable", "inject"]
    for_s: Span | None = None
    ids: list[Annotated[int, Field(ge=0, le=0x7FF)]] | None = Field(default=None, max_length=2048)
    #: frames by what they carry (setpoint, feedback, heartbeat) of `wheels` (default: every
    #: wheel), whatever ids the robot's drivers protocol gives them; joined with `ids`
    frames: list[Literal["setpoint", "feedback", "heartbeat"]] | None = Field(default=None, max_length=3)
    wheels: list[WheelRef] | None = Field(default=None, min_length=1, max_length=64)
    probability: Annotated[float, Field(ge=0, le=1)] = 1.0
    delay_s: Annotated[float, Field(ge=0.0, le=10.0)] = 0.0
    wheel: WheelRef | None = None
    friction_mu: Annotated[float, Field(ge=0.0, le=10.0)] | None = None
    frame_id: Annotated[int, Field(ge=0, le=0x7FF)] | None = None   # inject: a rogue node's frame
    data: str | None = None                                         # inject: payload as hex
    period_s: Span | None = None                                # inject: repeat until for_s ends
    setpoint_rad_s: Annotated[float, Field(ge=-10_000.0, le=10_000.0)] | None = None  # inject: a rogue setpoint

    @field_validator("data")
    @classmethod
    def _hex(cls, v: str | None) -> str | None:
        if v is None:
            return v
        try:
            raw = bytes.fromhex(v.replace(" ", ""))
        except ValueError:
            raise ValueError(f"must be hex bytes like '0102ff', got {v!r}") from None
        if len(raw) > 8:
            raise ValueError(f"a classic CAN frame carries at most 8 bytes, got {len(raw)}")
        return raw.hex()

    @property
    def payload(self) -> bytes:
        """The inject event's data bytes."""
        return bytes.fromhex(self.data or "")

    @model_validator(mode="after")
    def _needs(self) -> "Event":
        if self.do in ("driver_silent", "driver_reset", "encoder_dead", "encoder_noise",
                       "encoder_missed") and self.wheel is None:
            raise ValueError(f"'{self.do}' needs `wheel:` (a name or a slot number)")
        if self.do == "friction" and self.friction_mu is None:
            raise ValueError("'friction' needs `friction_mu:`")
        if self.do == "delay" and self.delay_s <= 0:
            raise ValueError("'delay' needs `delay_s:` > 0")
        if self.do == "inject":
            raw = self.frame_id is not None or self.data is not None
            if raw == (self.setpoint_rad_s is not None) or (raw and (self.frame_id is None or self.data is None)):
                raise ValueError("'inject' needs `frame_id:` and `data:` (hex), or `setpoint_rad_s:` (the setpoint "
                                 "frames of `wheels`, in the robot's protocol)")
            if self.frames is not None and self.frames != ["setpoint"]:
                raise ValueError("'inject' sends setpoint frames only (`setpoint_rad_s:`); leave out `frames:`")
        elif self.setpoint_rad_s is not None:
            raise ValueError("`setpoint_rad_s:` is for 'inject' only")
        if (self.frames is not None or self.wheels is not None) and self.do not in (
                "drop", "delay", "duplicate", "corrupt", "bus_off", "inject"):
            raise ValueError("`frames:` and `wheels:` name frames for the bus faults and 'inject'")
        if self.wheels is not None and self.frames is None and self.do != "inject":
            raise ValueError("`wheels:` says whose `frames:` are meant: give `frames:` too")
        if self.period_s is not None and self.do != "inject":
            raise ValueError("`period_s:` is for 'inject' only")
        return self

    @model_validator(mode="after")
    def _fields_of_kind(self) -> "Event":
        """A field the kind does not read would be ignored silently: refuse it."""
        takes = EVENT_FIELDS[self.do]
        stray = [f for f in type(self).model_fields if f in self.model_fields_set and f not in ("at_s", "do", *takes)]
        if stray:
            names = ", ".join(f"`{f}`" for f in stray)
            raise ValueError(f"{names} {'does' if len(stray) == 1 else 'do'} not apply to `{self.do}` (it takes "
                             + ", ".join(("at_s",) + takes) + ")")
        if self.do == "inject" and self.for_s is not None and self.period_s is None:
            raise ValueError("`for_s:` ends a repeated 'inject': give `period_s:` too (without it, one frame)")
        if self.do == "inject" and self.wheels is not None and self.setpoint_rad_s is None:
            raise ValueError("`wheels:` says whose setpoint frames `setpoint_rad_s:` sends: `frame_id:` sends "
                             "one frame")
        return self


#: expectation kind -> the fields its check reads besides name and at_s
EXPECT_FIELDS: dict[str, tuple[str, ...]] = {
    "pose": ("tolerance_m", "tolerance_deg"), "controller_state": (),
    "wheels_stopped_within_ms": ("after", "wheels", "stop_tolerance_rad_s"),
    "max_twist_error": ("phase", "settle_s"), "max_odometry_error_m": (),
}


class Expectation(ConfigModel):
    """A check at `at_s` (default: the end of the run). Give exactly one kind of check.

    - pose: [x, y, heading_deg] of the ground truth within tolerance_m / tolerance_deg;
    - controller_state: INACTIVE | ACTIVE | FAULT (from the controller itself);
    - wheels_stopped_within_ms: after the event named by `after` (its index in `events`), every
      wheel's true speed is below stop_tolerance_rad_s within this many ms, and stays there
      (`wheels: others`: every wheel but the one that event names, i.e. the wheels whose drivers
      still hold them; a robot with three wheels cannot brake every direction with two);
    - max_twist_error: the phase named `phase` (or every phase) tracks its twist within this
      (m/s, rad/s combined norm) after its settle_s;
    - max_odometry_error_m: odometry vs ground truth at `at_s`.
    """

    name: str | None = None
    at_s: Time | None = None
    pose: Annotated[tuple[WorldCoord, WorldCoord, Annotated[float, Field(ge=-360.0, le=360.0)]], FromList] | None = None
    tolerance_m: Tolerance = 0.05
    tolerance_deg: Annotated[float, Field(gt=0.0, le=360.0)] = 5.0
    controller_state: Literal["INACTIVE", "ACTIVE", "FAULT"] | None = None
    wheels_stopped_within_ms: Annotated[float, Field(gt=0.0, le=1e8)] | None = None
    after: Annotated[int, Field(ge=0)] | None = None
    wheels: Literal["all", "others"] = "all"
    stop_tolerance_rad_s: Tolerance = 0.05
    max_twist_error: Tolerance | None = None
    phase: str | None = None
    settle_s: Time = 0.5
    max_odometry_error_m: Tolerance | None = None

    @model_validator(mode="after")
    def _one(self) -> "Expectation":
        kinds = [k for k in ("pose", "controller_state", "wheels_stopped_within_ms",
                             "max_twist_error", "max_odometry_error_m") if getattr(self, k) is not None]
        if len(kinds) != 1:
            raise ValueError("give exactly one of pose, controller_state, wheels_stopped_within_ms, "
                             f"max_twist_error, max_odometry_error_m (got {', '.join(kinds) or 'none'})")
        if self.wheels_stopped_within_ms is not None and self.after is None:
            raise ValueError("wheels_stopped_within_ms needs `after:` (the index of an event)")
        takes = EXPECT_FIELDS[kinds[0]]
        stray = [f for f in type(self).model_fields
                 if f in self.model_fields_set and f not in ("name", "at_s", kinds[0], *takes)]
        if stray:   # a field the check does not read would be ignored silently
            names = ", ".join(f"`{f}`" for f in stray)
            raise ValueError(f"{names} {'does' if len(stray) == 1 else 'do'} not apply to `{kinds[0]}` (it takes "
                             + ", ".join(("name", "at_s") + takes) + ")")
        return self

    @property
    def kind(self) -> str:
        for k in ("pose", "controller_state", "wheels_stopped_within_ms", "max_twist_error",
                  "max_odometry_error_m"):
            if getattr(self, k) is not None:
                return k
        raise AssertionError  # pragma: no cover - guarded by the validator


class Scenario(ConfigModel):
    """A whole bench run: phases back to back, events at times, expectations."""

    name: Annotated[str, Field(min_length=1)]
    description: str = ""
    enable: bool = True
    phases: list[Phase] = Field(min_length=1, max_length=10_000)
    events: list[Event] = Field(default_factory=list, max_length=10_000)
    expect: list[Expectation] = Field(default_factory=list, max_length=10_000)

    @model_validator(mode="after")
    def _refs(self) -> "Scenario":
        names = [p.name for p in self.phases]
        first: dict[str, int] = {}
        for i, n in enumerate(names):   # expectations and a sweep's columns name a phase by its name
            if n in first:
                raise FieldError(("phases", i, "name"), f"duplicate phase name '{n}' (also phases[{first[n]}])")
            first[n] = i
        for i, e in enumerate(self.expect):
            if e.phase is not None and e.phase not in names:
                raise FieldError(("expect", i, "phase"),
                                  f"no phase named '{e.phase}' (phases: {', '.join(names)})")
            if e.after is not None and e.after >= len(self.events):
                raise FieldError(("expect", i, "after"), f"no event {e.after} (there are {len(self.events)}"
                                  + (f": 0..{len(self.events) - 1})" if self.events else ")"))
            if e.wheels == "others" and (e.after is None or self.events[e.after].wheel is None):
                raise FieldError(("expect", i, "wheels"), "'others' means every wheel but the one event "
                                     "`after` names: that event needs `wheel:`")
        return self

    @model_validator(mode="after")
    def _times(self) -> "Scenario":
        """Nothing may lie after the end: an event there would never happen, an expectation
        there would silently be checked at the end instead."""
        end = self.duration_s
        for i, e in enumerate(self.events):
            if e.at_s >= end - TIME_EPS_S:
                raise FieldError(("events", i, "at_s"), f"{e.at_s:g} s is not before the end of the "
                                     f"scenario ({end:g} s, the sum of the phases' for_s): it would never act")
        for i, x in enumerate(self.expect):
            if x.at_s is not None and x.at_s > end + TIME_EPS_S:
                raise FieldError(("expect", i, "at_s"), f"{x.at_s:g} s is after the end of the scenario "
                                     f"({end:g} s, the sum of the phases' for_s)")
            if x.wheels_stopped_within_ms is not None and x.after is not None and x.after < len(self.events):
                deadline = self.events[x.after].at_s + x.wheels_stopped_within_ms / 1000.0
                if deadline > end + TIME_EPS_S:
                    raise FieldError(("expect", i, "wheels_stopped_within_ms"),
                                         f"the deadline {deadline:g} s (event {x.after} at "
                                         f"{self.events[x.after].at_s:g} s + {x.wheels_stopped_within_ms:g} ms) "
                                         f"is after the end of the scenario ({end:g} s)")
        return self

    @property
    def duration_s(self) -> float:
        return sum(p.for_s for p in self.phases)

    def events_after(self, end_s: float) -> list[int]:
        """Indices of the events a run ending at `end_s` (a shorter --duration) never plays."""
        return [i for i, e in enumerate(self.events) if e.at_s >= end_s - TIME_EPS_S]

    def not_judged(self, i: int, end_s: float) -> str | None:
        """Why expectation `i` cannot be judged by a run ending at `end_s`, or None if it can.

        Beyond such a run: a time after its end; a wheels_stopped check whose event or deadline
        is after its end; a point check "at the end" (pose, controller_state) when the run stops
        before the scenario's end (the end it describes never came). Whole-run checks
        (max_twist_error, max_odometry_error_m) without `at_s` judge what ran."""
        x = self.expect[i]
        if x.at_s is not None and x.at_s > end_s + TIME_EPS_S:
            return f"at {x.at_s:g} s, after the end of this run ({end_s:g} s)"
        if x.at_s is None and x.kind in ("pose", "controller_state") and end_s < self.duration_s - TIME_EPS_S:
            return f"checks the scenario's end ({self.duration_s:g} s); this run ends at {end_s:g} s"
        if x.kind == "wheels_stopped_within_ms":
            assert x.after is not None and x.wheels_stopped_within_ms is not None   # (the validator's)
            ev = self.events[x.after]
            if ev.at_s >= end_s - TIME_EPS_S:
                return f"event {x.after} ({ev.do} at {ev.at_s:g} s) is after the end of this run ({end_s:g} s)"
            deadline = ev.at_s + x.wheels_stopped_within_ms / 1000.0
            if deadline > end_s + TIME_EPS_S:
                return f"its deadline {deadline:g} s is after the end of this run ({end_s:g} s)"
        return None

    def phase_times(self) -> list[tuple[Phase, float, float]]:
        """(phase, start, end) in seconds."""
        out, t = [], 0.0
        for p in self.phases:
            out.append((p, t, t + p.for_s))
            t += p.for_s
        return out


def load_scenario(path: str | Path, robot=None, warnings: list[str] | None = None) -> Scenario:
    """Load and validate a scenario file, or raise ConfigError with a one-line message.

    With `robot` (a RobotConfig), wheel references are checked against its wheels too, and the
    one-line warnings of `twist_warnings` are appended to `warnings` if it is given.
    """
    data, text = read_yaml(path)
    sc = validate(Scenario, data, str(path), text)
    if robot is not None:
        check_wheels(sc, robot, str(path), text)
        if warnings is not None:
            warnings.extend(twist_warnings(sc, robot, str(path), text))
    return sc


#: wheel roles: a direction in the body frame (REP-103: x forward, y left). A role names the
#: wheel whose contact point lies furthest in that direction from the robot's centre (largest
#: projection p · u; a tie goes to the lowest slot), so one scenario runs on any robot.
ROLES: dict[str, tuple[float, float]] = {
    "front": (1.0, 0.0), "rear": (-1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0),
    "front_left": (math.sqrt(0.5), math.sqrt(0.5)), "front_right": (math.sqrt(0.5), -math.sqrt(0.5)),
    "rear_left": (-math.sqrt(0.5), math.sqrt(0.5)), "rear_right": (-math.sqrt(0.5), -math.sqrt(0.5)),
}


def role_slot(role: str, robot) -> int:
    """The slot of the wheel a role names on this robot (see ROLES)."""
    ux, uy = ROLES[role]
    proj = [w.position_m[0] * ux + w.position_m[1] * uy for w in robot.wheels]
    best = max(proj)
    return next(i for i, p in enumerate(proj) if p >= best - 1e-9)


def wheel_slot(ref, robot) -> int | None:
    """Slot of a wheel given by slot number, by name, or by role (a name wins over a role of the
    same spelling), or None if it names no wheel of this robot."""
    names = [w.name for w in robot.wheels]
    if isinstance(ref, int):
        return ref if 0 <= ref < len(names) else None
    if ref in names:
        return names.index(ref)
    if ref in ROLES:
        return role_slot(ref, robot)
    return None


def resolved_roles(sc: Scenario, robot) -> list[str]:
    """One phrase per event whose `wheel:` is a role, not a wheel of this robot: what it chose."""
    names = [w.name for w in robot.wheels]
    out = []
    for i, ev in enumerate(sc.events):
        if isinstance(ev.wheel, str) and ev.wheel not in names and ev.wheel in ROLES:
            k = role_slot(ev.wheel, robot)
            out.append(f"events[{i}] {ev.wheel} = {names[k]} (slot {k})")
    return out


def check_wheels(sc: Scenario, robot, source: str, text: str = "") -> None:
    """Every event's `wheel:` and `wheels:` must name wheels of the robot (by slot, name or role)."""
    lines = line_map(text) if text else {}
    for i, ev in enumerate(sc.events):
        refs = [("wheel", ev.wheel)] if ev.wheel is not None else []
        refs += [(f"wheels[{k}]", w) for k, w in enumerate(ev.wheels or ())]
        for field, ref in refs:
            if wheel_slot(ref, robot) is None:
                line = (lines.get(("events", i, "wheels", int(field[7:-1]))) if field != "wheel" else None) \
                    or lines.get(("events", i, field.split("[")[0])) or lines.get(("events", i))
                where = f"{source}:{line}" if line else source
                raise ConfigError(f"{where}: events[{i}].{field}: no wheel {ref!r} on {robot.name} "
                                  f"(wheels: {', '.join(w.name for w in robot.wheels)}; or a slot "
                                  f"0..{len(robot.wheels) - 1}; or a role: {', '.join(ROLES)})")


def event_slots(ev: Event, robot) -> list[int]:
    """The wheel slots an event's `wheels:` names (every wheel when it names none)."""
    if ev.wheels is None:
        return list(range(len(robot.wheels)))
    out = []
    for ref in ev.wheels:
        k = wheel_slot(ref, robot)
        if k is None:
            raise ConfigError(f"scenario: no wheel {ref!r} on {robot.name}")
        if k not in out:
            out.append(k)
    return out


def fault_ids(ev: Event, robot) -> set[int] | None:
    """The ids a bus fault acts on: `ids`, and the ids the robot's drivers protocol gives the
    `frames` of `wheels` (None: every id). The bench injects by it, the report draws by it."""
    from holocart.firmware.profiles import driver_client

    if not ev.ids and not ev.frames:
        return None
    client = driver_client(robot)
    return set(ev.ids or ()) | {i for what in ev.frames or () for s in event_slots(ev, robot)
                                for i in client.frame_ids(robot, what, s)}


def twist_warnings(sc: Scenario, robot, source: str = "", text: str = "") -> list[str]:
    """One line per phase whose twist the robot cannot follow as written: beyond the wire range
    of TwistCommand (the host saturates it), beyond controller.max_linear_speed_m_s /
    max_angular_speed_rad_s, or needing a wheel faster than max_wheel_speed_rad_s (the
    controller scales it as a whole; field twists: at the worst heading)."""
    from holocart.bus.codec import protocol

    codec = protocol()["TwistCommand"]
    rng = {n: (codec.signal(n).minimum, codec.signal(n).maximum) for n in ("vx", "vy", "wz")}
    cc = robot.controller
    kin = robot.kinematics()
    lines = line_map(text) if text else {}
    out = []
    for i, ph in enumerate(sc.phases):
        if not ph.stream:
            continue
        vx, vy, wz = ph.twist
        why = []
        wire = [n for n, v in zip(("vx", "vy", "wz"), ph.twist) if not rng[n][0] <= v <= rng[n][1]]
        if wire:
            why.append(f"{', '.join(wire)} beyond the wire range of TwistCommand "
                       f"({', '.join(f'{n} {rng[n][0]:g}..{rng[n][1]:g}' for n in wire)}): sent saturated")
            vx, vy, wz = (min(max(v, rng[n][0]), rng[n][1]) for n, v in zip(("vx", "vy", "wz"), (vx, vy, wz)))
        lin = math.hypot(vx, vy)
        if lin > cc.max_linear_speed_m_s + 1e-9:
            why.append(f"speed {lin:.4g} m/s > controller.max_linear_speed_m_s {cc.max_linear_speed_m_s:g}")
        if abs(wz) > cc.max_angular_speed_rad_s + 1e-9:
            why.append(f"|wz| {abs(wz):.4g} rad/s > controller.max_angular_speed_rad_s {cc.max_angular_speed_rad_s:g}")
        if not why:  # within the speed limits: can every wheel follow it?
            headings = [2.0 * math.pi * k / 72 for k in range(72)] if ph.frame == "field" else [0.0]
            need = max(max(abs(s) for s in kin.ik_field(vx, vy, wz, h)) for h in headings)
            if need > cc.max_wheel_speed_rad_s + 1e-9:
                why.append(f"needs a wheel at {need:.4g} rad/s > controller.max_wheel_speed_rad_s "
                           f"{cc.max_wheel_speed_rad_s:g}" + (" (at the worst heading)" if ph.frame == "field" else ""))
        if why:
            line = lines.get(("phases", i, "twist")) or lines.get(("phases", i))
            where = f"{source}:{line}: " if source and line else f"{source}: " if source else ""
            out.append(f"{where}phases[{i}].twist: ({', '.join(f'{v:g}' for v in ph.twist)}) on {robot.name}: "
                       + "; ".join(why) + "; the controller scales it down, keeping its direction")
    return out


def demo() -> Scenario:
    """The built-in demo: what a holonomic robot does, one motion per phase."""
    return Scenario.model_validate({
        "name": "demo",
        "description": "forward, strafe, diagonal, spin in place, arc while turning, field-centric square, stop",
        "phases": [
            {"name": "forward", "for_s": 2.0, "twist": [0.5, 0.0, 0.0]},
            {"name": "strafe_left", "for_s": 2.0, "twist": [0.0, 0.5, 0.0]},
            {"name": "diagonal", "for_s": 2.0, "twist": [-0.35, -0.35, 0.0]},
            {"name": "spin", "for_s": 2.0, "twist": [0.0, 0.0, 1.5]},
            {"name": "arc", "for_s": 3.0, "twist": [0.4, 0.0, 0.6]},
            {"name": "square_east", "for_s": 1.5, "twist": [0.4, 0.0, 0.5], "frame": "field"},
            {"name": "square_north", "for_s": 1.5, "twist": [0.0, 0.4, 0.5], "frame": "field"},
            {"name": "square_west", "for_s": 1.5, "twist": [-0.4, 0.0, 0.5], "frame": "field"},
            {"name": "square_south", "for_s": 1.5, "twist": [0.0, -0.4, 0.5], "frame": "field"},
            {"name": "stop", "for_s": 1.5, "twist": [0.0, 0.0, 0.0]},
        ],
        "expect": [
            {"name": "tracks every phase", "max_twist_error": 0.1, "settle_s": 0.6},
            {"name": "odometry stays close to truth", "max_odometry_error_m": 0.1},
            {"name": "controller still active", "controller_state": "ACTIVE"},
        ],
    })

