"""Scenario files: a timeline of twist phases, faults at times, and expectations checked by the bench.

A bench engineer writes one YAML per test case (configs/scenarios/*.yaml). Validation uses the same
one-line `file:line: field: reason` errors as robot configs, and the same bounds: every number is
finite and within a physical range.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import Field, model_validator

from firmware.config import Bounded, _FieldError, _Model, read_yaml, validate

PosFloat = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Time = Bounded(ge=0.0, le=100_000.0)           # s from the start of the run
Span = Bounded(gt=0.0, le=100_000.0)           # s
Speed = Bounded(ge=-100.0, le=100.0)           # m/s or rad/s of a commanded twist
Tolerance = Bounded(gt=0.0, le=10_000.0)


class Phase(_Model):
    """One segment of the twist stream: hold `twist` (vx, vy, wz) for `for_s` seconds.

    `stream: false` sends nothing during the phase (the twist stream stops, so the controller's
    command timeout must bring the robot to rest).
    """

    name: Annotated[str, Field(min_length=1)]
    for_s: Bounded(gt=0.0, le=3600.0)
    twist: tuple[Speed, Speed, Speed] = (0.0, 0.0, 0.0)
    frame: Literal["body", "field"] = "body"
    stream: bool = True


WheelRef = Union[int, str]


class Event(_Model):
    """Something that happens at `at_s`: a fault, a command, or the end of a fault (`for_s`)."""

    at_s: Time
    do: Literal["drop", "delay", "duplicate", "corrupt", "bus_off", "driver_silent", "driver_reset",
                "encoder_dead", "encoder_noise", "encoder_missed", "friction", "estop", "reset",
                "enable", "disable"]
    for_s: Span | None = None
    ids: list[Annotated[int, Field(ge=0, le=0x7FF)]] | None = Field(default=None, max_length=2048)
    probability: Annotated[float, Field(ge=0, le=1)] = 1.0
    delay_s: Bounded(ge=0.0, le=10.0) = 0.0
    wheel: WheelRef | None = None
    friction_mu: Bounded(ge=0.0, le=10.0) | None = None

    @model_validator(mode="after")
    def _needs(self) -> "Event":
        if self.do in ("driver_silent", "driver_reset", "encoder_dead", "encoder_noise",
                       "encoder_missed") and self.wheel is None:
            raise ValueError(f"'{self.do}' needs `wheel:` (a name or a slot number)")
        if self.do == "friction" and self.friction_mu is None:
            raise ValueError("'friction' needs `friction_mu:`")
        if self.do == "delay" and self.delay_s <= 0:
            raise ValueError("'delay' needs `delay_s:` > 0")
        return self


class Expectation(_Model):
    """A check at `at_s` (default: the end of the run). Give exactly one kind of check.

    - pose: [x, y, heading_deg] of the ground truth within tolerance_m / tolerance_deg;
    - controller_state: INACTIVE | ACTIVE | FAULT (from the controller itself);
    - wheels_stopped_within_ms: after the event named by `after` (its index in `events`), every
      wheel's true speed is below stop_tolerance_rad_s within this many ms, and stays there;
    - max_twist_error: the phase named `phase` (or every phase) tracks its twist within this
      (m/s, rad/s combined norm) after its settle_s;
    - max_odometry_error_m: odometry vs ground truth at `at_s`.
    """

    name: str | None = None
    at_s: Time | None = None
    pose: tuple[Bounded(ge=-10_000.0, le=10_000.0), Bounded(ge=-10_000.0, le=10_000.0),
                Bounded(ge=-360.0, le=360.0)] | None = None
    tolerance_m: Tolerance = 0.05
    tolerance_deg: Bounded(gt=0.0, le=360.0) = 5.0
    controller_state: Literal["INACTIVE", "ACTIVE", "FAULT"] | None = None
    wheels_stopped_within_ms: Bounded(gt=0.0, le=1e8) | None = None
    after: Annotated[int, Field(ge=0)] | None = None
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
        return self

    @property
    def kind(self) -> str:
        for k in ("pose", "controller_state", "wheels_stopped_within_ms", "max_twist_error",
                  "max_odometry_error_m"):
            if getattr(self, k) is not None:
                return k
        raise AssertionError  # pragma: no cover - guarded by the validator


class Scenario(_Model):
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
        for i, e in enumerate(self.expect):
            if e.phase is not None and e.phase not in names:
                raise _FieldError(("expect", i, "phase"),
                                  f"no phase named '{e.phase}' (phases: {', '.join(names)})")
            if e.after is not None and e.after >= len(self.events):
                raise _FieldError(("expect", i, "after"), f"no event {e.after} (there are {len(self.events)}"
                                  + (f": 0..{len(self.events) - 1})" if self.events else ")"))
        return self

    @property
    def duration_s(self) -> float:
        return sum(p.for_s for p in self.phases)

    def phase_times(self) -> list[tuple[Phase, float, float]]:
        """(phase, start, end) in seconds."""
        out, t = [], 0.0
        for p in self.phases:
            out.append((p, t, t + p.for_s))
            t += p.for_s
        return out


def load_scenario(path: str | Path, robot=None) -> Scenario:
    """Load and validate a scenario file, or raise ConfigError with a one-line message.

    With `robot` (a RobotConfig), wheel references are checked against its wheels too.
    """
    data, text = read_yaml(path)
    sc = validate(Scenario, data, str(path), text)
    if robot is not None:
        check_wheels(sc, robot, str(path), text)
    return sc


def wheel_slot(ref, robot) -> int | None:
    """Slot of a wheel given by name or slot number, or None if the robot has no such wheel."""
    names = [w.name for w in robot.wheels]
    if isinstance(ref, int):
        return ref if 0 <= ref < len(names) else None
    return names.index(ref) if ref in names else None


def check_wheels(sc: Scenario, robot, source: str, text: str = "") -> None:
    """Every event's `wheel:` must name a wheel of the robot."""
    from firmware.config import ConfigError, _line_map

    lines = _line_map(text) if text else {}
    for i, ev in enumerate(sc.events):
        if ev.wheel is not None and wheel_slot(ev.wheel, robot) is None:
            line = lines.get(("events", i, "wheel")) or lines.get(("events", i))
            where = f"{source}:{line}" if line else source
            raise ConfigError(f"{where}: events[{i}].wheel: no wheel {ev.wheel!r} on {robot.name} "
                              f"(wheels: {', '.join(w.name for w in robot.wheels)}; or a slot 0..{len(robot.wheels) - 1})")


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

