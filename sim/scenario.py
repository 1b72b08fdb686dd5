"""Scenario files: a timeline of twist phases, faults at times, and expectations checked by the bench.

A bench engineer writes one YAML per test case (configs/scenarios/*.yaml). Validation uses the same
one-line `file:line: field: reason` errors as robot configs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import Field, field_validator, model_validator

from firmware.config import _Model, read_yaml, validate

PosFloat = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]


class Phase(_Model):
    """One segment of the twist stream: hold `twist` (vx, vy, wz) for `for_s` seconds.

    `stream: false` sends nothing during the phase (the twist stream stops, so the controller's
    command timeout must bring the robot to rest).
    """

    name: Annotated[str, Field(min_length=1)]
    for_s: PosFloat
    twist: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frame: Literal["body", "field"] = "body"
    stream: bool = True


WheelRef = Union[int, str]


class Event(_Model):
    """Something that happens at `at_s`: a fault, a command, or the end of a fault (`for_s`)."""

    at_s: NonNeg
    do: Literal["drop", "delay", "duplicate", "corrupt", "bus_off", "driver_silent", "driver_reset",
                "encoder_dead", "encoder_noise", "encoder_missed", "friction", "estop", "reset",
                "enable", "disable", "inject"]
    for_s: PosFloat | None = None
    ids: list[Annotated[int, Field(ge=0, le=0x7FF)]] | None = None
    probability: Annotated[float, Field(ge=0, le=1)] = 1.0
    delay_s: NonNeg = 0.0
    wheel: WheelRef | None = None
    friction_mu: NonNeg | None = None
    frame_id: Annotated[int, Field(ge=0, le=0x7FF)] | None = None   # inject: a rogue node's frame
    data: str | None = None                                         # inject: payload as hex
    period_s: PosFloat | None = None                                # inject: repeat until for_s ends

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
        if self.do == "inject" and (self.frame_id is None or self.data is None):
            raise ValueError("'inject' needs `frame_id:` and `data:` (hex)")
        if self.period_s is not None and self.do != "inject":
            raise ValueError("`period_s:` is for 'inject' only")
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
    at_s: NonNeg | None = None
    pose: tuple[float, float, float] | None = None
    tolerance_m: PosFloat = 0.05
    tolerance_deg: PosFloat = 5.0
    controller_state: Literal["INACTIVE", "ACTIVE", "FAULT"] | None = None
    wheels_stopped_within_ms: PosFloat | None = None
    after: Annotated[int, Field(ge=0)] | None = None
    stop_tolerance_rad_s: PosFloat = 0.05
    max_twist_error: PosFloat | None = None
    phase: str | None = None
    settle_s: NonNeg = 0.5
    max_odometry_error_m: PosFloat | None = None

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
    phases: list[Phase] = Field(min_length=1)
    events: list[Event] = Field(default_factory=list)
    expect: list[Expectation] = Field(default_factory=list)

    @model_validator(mode="after")
    def _refs(self) -> "Scenario":
        names = [p.name for p in self.phases]
        for i, e in enumerate(self.expect):
            if e.phase is not None and e.phase not in names:
                raise ValueError(f"expect[{i}].phase: no phase named '{e.phase}' (phases: {', '.join(names)})")
            if e.after is not None and e.after >= len(self.events):
                raise ValueError(f"expect[{i}].after: no event {e.after} (there are {len(self.events)})")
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

