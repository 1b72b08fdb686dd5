"""The SPEC file of `holocart sweep`: robots, scenarios, seeds and axes of `--set` overrides.

Validated with the same models, bounds and one-line `file:line: field: reason` errors as robot
configs (firmware/config.py). An axis is any `--set` path with a list of values, a range
(`{from, to, steps}`, linear or log) or a random distribution (`{random: uniform, low, high}`,
drawn with a seed); the axes are crossed as a grid, or sampled (`samples: N`). `plan.py` turns a
spec into the list of runs.
"""

from __future__ import annotations

import math
import re
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Annotated, Any, Literal

from pydantic import ConfigDict, Field, ValidationError, field_validator, model_validator

from holocart.firmware.config import (
    MAX_SET_DEPTH,
    ConfigModel,
    FieldError,
    _describe,
    read_yaml,
    validate,
)

#: a sweep expands to at most this many runs (a grid of many long axes is refused, not expanded)
MAX_RUNS = 100_000
MAX_AXES = 32
MAX_AXIS_VALUES = 10_000

Number = Annotated[float, Field(ge=-1e12, le=1e12)]
Seed = Annotated[int, Field(ge=0, le=2**32 - 1)]
#: a `--set` path: names and list indices joined by dots (`wheels.0.radius_m`)
SET_PATH = re.compile(r"^[A-Za-z0-9_]+(\.[A-Za-z0-9_]+)*$")
#: the figure sweep.png plots over each axis unless the spec or --figure names another
DEFAULT_FIGURE = "worst.twist_error"


def check_set_path(path: str) -> str | None:
    """Why `path` is not a `--set` path, or None."""
    if not SET_PATH.match(path):
        return "must be a --set path: names and list indices joined by dots, e.g. drivers.velocity_kp_nm_s_per_rad"
    if path.count(".") + 1 > MAX_SET_DEPTH:
        return f"a --set path is at most {MAX_SET_DEPTH} names deep"
    return None


def _plain_value(v: Any, depth: int = 0) -> str | None:
    """Why `v` cannot be a --set value (YAML scalars and lists/mappings of them), or None."""
    if depth > 8:
        return "nested too deep"
    if v is None or isinstance(v, (bool, int, str)):
        return None
    if isinstance(v, float):
        return None if math.isfinite(v) else f"must be a finite number, got {v}"
    if isinstance(v, list):
        return next((w for w in (_plain_value(x, depth + 1) for x in v) if w), None)
    if isinstance(v, dict):
        if not all(isinstance(k, str) for k in v):
            return "mapping keys must be names"
        return next((w for w in (_plain_value(x, depth + 1) for x in v.values()) if w), None)
    return f"must be a number, a string, true/false or a list of them, got {type(v).__name__} {v!r}"


class Axis(ConfigModel):
    """One axis of the sweep: the values of one `--set` path.

    - a list: `[0.1, 0.2, 0.5]` (any YAML values);
    - a range: `{from: 0.1, to: 1.0, steps: 10}` (both ends included; `scale: log` for a geometric
      progression, its points rounded to 4 significant digits);
    - a random distribution (needs `samples: N`): `{random: uniform, low, high}`,
      `{random: loguniform, low, high}` (low > 0), `{random: integers, low, high}` (both
      included), `{random: normal, mean, std}` (clipped to `low`/`high` if given); drawn with
      `seed` (default: the spec's `sample_seed`), the same draws every time.
    """

    model_config = ConfigDict(**ConfigModel.model_config, populate_by_name=True)

    values: list[Any] | None = Field(default=None, min_length=1, max_length=MAX_AXIS_VALUES)
    from_: Number | None = Field(default=None, alias="from")
    to: Number | None = None
    steps: Annotated[int, Field(ge=1, le=MAX_AXIS_VALUES)] | None = None
    scale: Literal["linear", "log"] = "linear"
    random: Literal["uniform", "loguniform", "integers", "normal"] | None = None
    low: Number | None = None
    high: Number | None = None
    mean: Number | None = None
    std: Annotated[float, Field(gt=0.0, le=1e12)] | None = None
    seed: Seed | None = None

    @model_validator(mode="before")
    @classmethod
    def _list_form(cls, data: Any) -> Any:
        return {"values": data} if isinstance(data, list) else data

    @field_validator("values")
    @classmethod
    def _plain(cls, v: list[Any] | None) -> list[Any] | None:
        for i, x in enumerate(v or ()):
            why = _plain_value(x)
            if why:
                raise FieldError((i,), why)
        return v

    @model_validator(mode="after")
    def _one_form(self) -> "Axis":
        rng = [k for k in ("from_", "to", "steps") if getattr(self, k) is not None]
        dist = [k for k in ("low", "high", "mean", "std", "seed") if getattr(self, k) is not None]
        forms = [f for f, on in (("values", self.values is not None), ("from/to/steps", bool(rng)),
                                 ("random", self.random is not None)) if on]
        if len(forms) != 1:
            raise ValueError("give a list of values, a range {from, to, steps} or a distribution {random: ...}"
                             + (f" (got {' and '.join(forms)})" if forms else ""))
        if self.random is None and dist:
            raise FieldError((dist[0],), "is for a random distribution (`random: ...`) only")
        if rng:
            missing = [("from" if k == "from_" else k) for k in ("from_", "to", "steps") if getattr(self, k) is None]
            if missing:
                raise ValueError(f"a range needs from, to and steps (missing {', '.join(missing)})")
            if self.steps == 1 and self.from_ != self.to:
                raise FieldError(("steps",), "must be >= 2 for a range from one value to another")
            if self.scale == "log" and not (self.from_ is not None and self.to is not None
                                            and self.from_ > 0 and self.to > 0):
                raise FieldError(("scale",), "log needs from and to > 0")
        elif self.scale != "linear":
            raise FieldError(("scale",), "is for a range {from, to, steps} only")
        if self.random is not None:
            if self.random == "normal":
                if self.mean is None or self.std is None:
                    raise ValueError("random: normal needs mean and std")
                if self.low is not None and self.high is not None and not self.low < self.high:
                    raise FieldError(("high",), f"must be > low ({self.low:g}), got {self.high:g}")
            else:
                if self.low is None or self.high is None:
                    raise ValueError(f"random: {self.random} needs low and high")
                if self.mean is not None or self.std is not None:
                    raise FieldError(("mean" if self.mean is not None else "std",), "is for random: normal only")
                if not self.low < self.high:
                    raise FieldError(("high",), f"must be > low ({self.low:g}), got {self.high:g}")
                if self.random == "loguniform" and self.low <= 0:
                    raise FieldError(("low",), f"must be > 0 for random: loguniform, got {self.low:g}")
                if self.random == "integers" and not (float(self.low).is_integer() and float(self.high).is_integer()):
                    raise FieldError(("low",), "random: integers needs whole low and high")
        return self

    @property
    def is_random(self) -> bool:
        return self.random is not None

    def grid_values(self) -> list[Any]:
        """The axis's fixed values (a list, or the range's points), in order."""
        if self.values is not None:
            return list(self.values)
        n, a, b = self.steps, self.from_, self.to
        assert n is not None and a is not None and b is not None   # (the validator's: a range has all three)
        pts: list[float]
        if n == 1:
            pts = [a]
        elif self.scale == "log":
            la, lb = math.log(a), math.log(b)
            pts = [math.exp(la + (lb - la) * k / (n - 1)) for k in range(n)]
        else:
            pts = [a + (b - a) * k / (n - 1) for k in range(n)]
        pts = [_tidy(x, 4 if self.scale == "log" else 12) for x in pts]
        if float(a).is_integer() and float(b).is_integer() and all(x.is_integer() for x in pts):
            return [int(x) for x in pts]   # from: 1, to: 9, steps: 5 -> 1, 3, 5, 7, 9
        return pts

    def count(self) -> int:
        return len(self.values) if self.values is not None else int(self.steps or 0)


def _tidy(x: float, digits: int) -> float:
    """A range point without floating-point dust (0.30000000000000004 -> 0.3); the points of a
    log range keep 4 significant digits (0.1, 0.3162, 1)."""
    return float(f"{x:.{digits}g}")


class SeedRange(ConfigModel):
    """`seeds: {from: 0, count: 5}`: seeds 0, 1, 2, 3, 4."""

    model_config = ConfigDict(**ConfigModel.model_config, populate_by_name=True)

    from_: Seed = Field(default=0, alias="from")
    count: Annotated[int, Field(ge=1, le=MAX_RUNS)]

    @model_validator(mode="after")
    def _in_range(self) -> "SeedRange":
        if self.from_ + self.count - 1 > 2**32 - 1:
            raise FieldError(("count",), f"seeds go up to 2^32 - 1: from {self.from_} leaves room for "
                                          f"{2**32 - self.from_}, got {self.count}")
        return self


class SweepSpec(ConfigModel):
    """A whole sweep: what to run (robots x scenarios x axis points x seeds) and what to plot."""

    name: Annotated[str, Field(min_length=1, max_length=200)] | None = None
    description: str = ""
    robots: list[Annotated[str, Field(min_length=1)]] = Field(min_length=1, max_length=1000)
    scenarios: list[Annotated[str, Field(min_length=1)]] = Field(default_factory=lambda: ["demo"], min_length=1,
                                                                 max_length=1000)
    seeds: list[Seed] | SeedRange = Field(default_factory=lambda: [0])
    set: list[str] = Field(default_factory=list, max_length=1000)
    axes: dict[str, Axis] = Field(default_factory=dict, max_length=MAX_AXES)
    samples: Annotated[int, Field(ge=1, le=MAX_RUNS)] | None = None
    sample_seed: Seed = 0
    duration_s: Annotated[float, Field(gt=0.0, le=100_000.0)] | None = None
    figure: Annotated[str, Field(min_length=1)] = DEFAULT_FIGURE

    @field_validator("name")
    @classmethod
    def _file_name(cls, v: str | None) -> str | None:
        """The name is the folder the sweep writes (sweeps/<name>/): one plain name, on any system."""
        if v is not None and (v in (".", "..") or not v.isprintable()
                              or any(P(v).name != v for P in (PurePosixPath, PureWindowsPath))):
            raise ValueError(f"must be a plain file name (no folders, not . or .., printable: the sweep writes "
                             f"into sweeps/<name>/), got {v!r}")
        return v

    @field_validator("seeds", mode="wrap")
    @classmethod
    def _seed_forms(cls, v: Any, handler) -> Any:
        """One seed, a list, or {from, count}; a mapping is a SeedRange, so that its errors name
        its own fields (a union would report the list form's "must be a list")."""
        if isinstance(v, int) and not isinstance(v, bool):
            v = [v]
        if not isinstance(v, dict):
            return handler(v)
        try:
            return SeedRange.model_validate(v)
        except ValidationError as exc:
            err = exc.errors()[0]
            cause = err.get("ctx", {}).get("error")
            if isinstance(cause, FieldError):
                raise FieldError(tuple(err["loc"]) + tuple(cause.loc), str(cause)) from None
            raise FieldError(tuple(err["loc"]), _describe(SeedRange, dict(err))) from None

    @field_validator("seeds")
    @classmethod
    def _distinct_seeds(cls, v):
        if isinstance(v, list):
            if not v:
                raise ValueError("needs at least 1 seed")
            seen: dict[int, int] = {}
            for i, s in enumerate(v):
                if s in seen:
                    raise FieldError((i,), f"seed {s} is listed twice (also seeds[{seen[s]}])")
                seen[s] = i
        return v

    @field_validator("set")
    @classmethod
    def _set_items(cls, v: list[str]) -> list[str]:
        for i, item in enumerate(v):
            key, sep, _ = item.partition("=")
            why = "expected PATH=VALUE, e.g. controller.loop_rate_hz=100" if not sep else check_set_path(key.strip())
            if why:
                raise FieldError((i,), why)
        return v

    @field_validator("axes")
    @classmethod
    def _axis_paths(cls, v: dict[str, Axis]) -> dict[str, Axis]:
        for path in v:
            why = check_set_path(path)
            if why:
                raise FieldError((path,), why)
        return v

    @model_validator(mode="after")
    def _sampling(self) -> "SweepSpec":
        fixed = {item.partition("=")[0].strip(): i for i, item in enumerate(self.set)}
        for path, ax in self.axes.items():
            if path in fixed:
                raise FieldError(("axes", path), f"is also fixed by set[{fixed[path]}]: an axis varies a "
                                                  "field, `set:` fixes one")
            if ax.is_random and self.samples is None:
                raise FieldError(("axes", path, "random"), "a random distribution needs `samples: N` (a grid "
                                                            "crosses fixed values only)")
        if self.samples is None:
            n = 1
            for ax in self.axes.values():
                n *= ax.count()
            total = n * len(self.robots) * len(self.scenarios) * self.seed_count
            if total > MAX_RUNS:
                raise FieldError(("axes",), f"the grid has {total} runs, more than {MAX_RUNS}: use fewer values, "
                                             "or `samples: N` to draw N points")
        elif self.samples * len(self.robots) * len(self.scenarios) * self.seed_count > MAX_RUNS:
            raise FieldError(("samples",), f"{self.samples} samples x {len(self.robots)} robots x "
                                            f"{len(self.scenarios)} scenarios x {self.seed_count} seeds is more "
                                            f"than {MAX_RUNS} runs")
        return self

    @property
    def seed_count(self) -> int:
        return self.seeds.count if isinstance(self.seeds, SeedRange) else len(self.seeds)

    def seed_list(self) -> list[int]:
        if isinstance(self.seeds, SeedRange):
            return list(range(self.seeds.from_, self.seeds.from_ + self.seeds.count))
        return list(self.seeds)


def read_spec(path: str | Path) -> tuple[SweepSpec, str]:
    """Read and validate a SPEC file: (spec, its text), or ConfigError in one line."""
    data, text = read_yaml(path)   # (which refuses a key written twice: an axis would be lost)
    return validate(SweepSpec, data, str(path), text), text
