"""From a SPEC to the list of runs: robots x scenarios x axis points x seeds, each validated.

Every run's robot config (the file with the spec's `set:` and the run's axis values applied) and
every scenario on every robot are validated before any run, so a bad spec fails in one line
naming the spec's file, line and field (exit 2). A run's id is the hash of what decides its result:
the robot file's and the scenario file's *contents*, the overrides, the seed, the duration and
the holocart version. Equal ids are one run (duplicate points are merged).
"""

from __future__ import annotations

import difflib
import glob
import hashlib
import itertools
import json
import logging
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from holocart.firmware.config import (
    ConfigError,
    RobotConfig,
    _check_budget,
    format_loc,
    parse_overrides,
    read_yaml,
    set_value,
    validate,
    where_is,
)
from holocart.sim.bench.scenario import demo, load_scenario
from holocart.sim.sweep.results import figure_names
from holocart.sim.sweep.spec import Axis, SweepSpec, read_spec

log = logging.getLogger(__name__)

DEMO = "demo"
#: significant digits of a randomly drawn value (the --set text is what reproduces the run)
SAMPLE_DIGITS = 6


def holocart_version() -> str:
    """The installed holocart's version (part of every run's id)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("holocart")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
        return "0+unknown"


def yaml_text(v: Any) -> str:
    """`v` as the YAML text of a `--set PATH=VALUE`, on one line: what PyYAML's own emitter writes,
    so that --set (set_value) parses it back to `v`: 1e-05 keeps its '.0', '12' and '1e6' stay
    strings, odd characters are escaped. Non-ASCII characters stay as they are unless YAML would
    read one back as something else (NEL, U+0085, and the line and paragraph separators are line
    breaks to a YAML reader). A string with a line break in it is written double-quoted, its
    breaks escaped (the emitter's plain and single-quoted styles fold them onto more lines)."""
    for readable, style in ((True, None), (False, None), (False, '"')):
        text = yaml.safe_dump(v, default_flow_style=True, width=float("inf"), allow_unicode=readable,
                              default_style=style)
        if text.endswith("\n...\n"):
            text = text[:-4]
        text = text.rstrip("\n")
        breaks = any(c in text for c in "\n\r\x85\u2028\u2029")
        if style or (not breaks and _reads_back(text, v)):
            break
    return text


def _reads_back(text: str, v) -> bool:
    try:
        return set_value(text) == v
    except ConfigError:
        return False


def shown_path(p: Path) -> str:
    """A path as the user reads it: relative to the working folder when inside it."""
    try:
        return os.path.relpath(p) if not os.path.relpath(p).startswith("..") else str(p)
    except ValueError:  # another drive (Windows)
        return str(p)


@dataclass(frozen=True)
class InputFile:
    """A robot or scenario file of the sweep, read once: where, and what it holds."""

    path: str           # absolute
    shown: str          # as printed (relative to the working folder when inside it)
    text: str
    sha256: str


@dataclass(frozen=True)
class Run:
    """One run of the sweep: `holocart run ROBOT --scenario S --set ... --seed N` in lockstep."""

    id: str
    robot: InputFile
    robot_name: str
    scenario: InputFile | None      # None: the built-in demo
    scenario_name: str
    params: dict                    # axis path -> value
    overrides: tuple[str, ...]      # the spec's set: then the axes', as --set PATH=VALUE
    seed: int
    duration_s: float | None


@dataclass
class Plan:
    """The runs of a sweep, in order, with what the results and the plot need to know."""

    spec: SweepSpec
    source: str
    text: str
    name: str
    axes: list[str]
    runs: list[Run]
    merged: int = 0                                   # duplicate points merged into one run
    warnings: list[str] = field(default_factory=list)
    figure: str = ""
    figures: list[str] = field(default_factory=list)  # every figure name the runs have
    version: str = ""


def run_id(robot: InputFile, scenario: InputFile | None, overrides, seed: int, duration_s, version: str) -> str:
    """The hash of everything that decides a run's result (file contents, never paths)."""
    key = {"holocart": version, "robot": robot.sha256, "scenario": scenario.sha256 if scenario else DEMO,
           "set": list(overrides), "seed": seed, "duration_s": duration_s}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def _read_input(p: Path) -> InputFile:
    data, text = read_yaml(p)   # bounded and decoded as every holocart file (the errors say where)
    return InputFile(str(p.resolve()), shown_path(p), text, hashlib.sha256(p.read_bytes()).hexdigest())


def _files(patterns: list[str], field_name: str, base: Path, source: str, text: str, allow_demo: bool) -> list:
    """The files a list of paths or glob patterns (relative to the spec's folder) names, in order,
    each once; "demo" is the built-in scenario."""
    out: list = []
    seen: set[str] = set()
    for i, pat in enumerate(patterns):
        if allow_demo and pat == DEMO:
            if DEMO not in seen:
                seen.add(DEMO)
                out.append(None)
            continue
        full = pat if os.path.isabs(pat) else str(base / pat)
        hits = sorted(glob.glob(full)) if glob.has_magic(pat) else ([full] if os.path.exists(full) else [])
        hits = [h for h in hits if os.path.isfile(h)]
        if not hits:
            where = where_is((field_name, i), source, text)
            what = "no file matches" if glob.has_magic(pat) else "no such file"
            raise ConfigError(f"{where}: {field_name}[{i}]: {what} {pat!r} (paths are relative to the spec's "
                              f"folder, {shown_path(base) or '.'})")
        for h in hits:
            key = str(Path(h).resolve())
            if key not in seen:
                seen.add(key)
                out.append(Path(h))
    return out


def _points(spec: SweepSpec) -> list[dict]:
    """The axis points: the grid of every axis's values, or `samples` draws."""
    axes = spec.axes
    if not axes:
        return [{}]
    if spec.samples is None:
        grids = [ax.grid_values() for ax in axes.values()]
        return [dict(zip(axes, combo)) for combo in itertools.product(*grids)]
    n = spec.samples
    cols: dict[str, list] = {}
    for path, ax in axes.items():
        seed = ax.seed if ax.seed is not None else spec.sample_seed
        rng = np.random.default_rng([seed, zlib.crc32(path.encode())])   # an axis's draws do not change
        cols[path] = _draw(ax, rng, n)                                   # when another axis is added
    return [{p: cols[p][i] for p in axes} for i in range(n)]


def _draw(ax: Axis, rng, n: int) -> list:
    def tidy(x: float) -> float:
        return float(f"{x:.{SAMPLE_DIGITS}g}")

    if not ax.is_random:
        vals = ax.grid_values()
        return [vals[int(i)] for i in rng.integers(0, len(vals), size=n)]
    low = ax.low if ax.low is not None else 0.0        # (the validator requires both bounds of
    high = ax.high if ax.high is not None else 0.0     # uniform, loguniform and integers)
    if ax.random == "uniform":
        return [tidy(x) for x in rng.uniform(low, high, size=n)]
    if ax.random == "loguniform":
        return [tidy(x) for x in np.exp(rng.uniform(np.log(low), np.log(high), size=n))]
    if ax.random == "integers":
        return [int(x) for x in rng.integers(int(low), int(high) + 1, size=n)]
    xs = rng.normal(ax.mean, ax.std, size=n)
    if ax.low is not None or ax.high is not None:
        xs = np.clip(xs, ax.low if ax.low is not None else -np.inf, ax.high if ax.high is not None else np.inf)
    return [tidy(x) for x in xs]


def _blame(msg: str, spec: SweepSpec, axis_sets: dict[str, str]) -> tuple:
    """The spec field a config error comes from: the axis or `set:` item whose --set it names."""
    for path, item in axis_sets.items():
        if f"--set {item}" in msg:
            return ("axes", path)
    for i, item in enumerate(spec.set):
        if f"--set {item}" in msg:
            return ("set", i)
    return ("axes",) if spec.axes else ("set",) if spec.set else ("robots",)


def build_plan(path: str | Path, figure: str | None = None) -> Plan:
    """Read, validate and expand a SPEC into its runs, or raise ConfigError in one line."""
    source = str(path)
    spec, text = read_spec(path)
    base = Path(path).parent
    version = holocart_version()
    robot_files = _files(spec.robots, "robots", base, source, text, allow_demo=False)
    scenario_files = _files(spec.scenarios, "scenarios", base, source, text, allow_demo=True)
    def entry(field_name: str, i: int, count: int) -> str:
        loc = (field_name, min(i, count - 1))   # (a glob may name more files than its entry)
        return f"{where_is(loc, source, text)}: {format_loc(loc)}"

    def read(p: Path, field_name: str, i: int, count: int) -> InputFile:
        try:
            return _read_input(p)
        except ConfigError as exc:   # the file's own file:line: field: reason, after the spec's
            raise ConfigError(f"{entry(field_name, i, count)}: {exc}") from None

    robots = [read(p, "robots", i, len(spec.robots)) for i, p in enumerate(robot_files)]
    scenarios = [None if p is None else read(p, "scenarios", i, len(spec.scenarios))
                 for i, p in enumerate(scenario_files)]
    points = _points(spec)
    seeds = spec.seed_list()
    warnings: list[str] = []
    phase_names: set[str] = set()
    runs: list[Run] = []
    ids: set[str] = set()
    merged = 0
    for ri, robot in enumerate(robots):
        data, rtext = read_yaml(robot.path)
        configs: dict[tuple, RobotConfig] = {}

        def config(overrides: tuple[str, ...], axis_sets: dict[str, str]) -> RobotConfig:
            if overrides not in configs:
                try:
                    d, changed = parse_overrides(data, overrides, robot.shown)
                    cfg = validate(RobotConfig, d, robot.shown, rtext, changed)
                    _check_budget(cfg, robot.shown, rtext)
                except ConfigError as exc:
                    loc = _blame(str(exc), spec, axis_sets)
                    if loc == ("robots",):
                        raise ConfigError(f"{entry('robots', ri, len(spec.robots))}: {exc}") from None
                    raise ConfigError(f"{where_is(loc, source, text)}: {format_loc(loc)}: {exc}") from None
                configs[overrides] = cfg
            return configs[overrides]

        fixed = tuple(spec.set)
        base_cfg = config(fixed, {})
        loaded = []
        for si, sc in enumerate(scenarios):
            if sc is None:
                scen = demo()
            else:
                w: list[str] = []
                try:
                    scen = load_scenario(sc.shown, base_cfg, w)
                except ConfigError as exc:
                    raise ConfigError(f"{entry('scenarios', si, len(spec.scenarios))}: {exc}") from None
                warnings.extend(x for x in w if x not in warnings)
            phase_names.update(p.name for p in scen.phases)
            loaded.append((sc, scen))
        for sc, scen in loaded:
            for point in points:
                axis_sets = {p: f"{p}={yaml_text(v)}" for p, v in point.items()}
                overrides = fixed + tuple(axis_sets.values())
                cfg = config(overrides, axis_sets)
                for seed in seeds:
                    rid = run_id(robot, sc, overrides, seed, spec.duration_s, version)
                    if rid in ids:
                        merged += 1
                        continue
                    ids.add(rid)
                    runs.append(Run(rid, robot, cfg.name, sc, scen.name, dict(point), overrides, seed,
                                    spec.duration_s))
    figures = sorted(set(figure_names(phase_names)))
    chosen = figure if figure is not None else spec.figure
    if chosen not in figures:
        close = difflib.get_close_matches(chosen, figures, n=1, cutoff=0.6)
        hint = f" (did you mean '{close[0]}'?)" if close else (
            " (e.g. worst.twist_error, worst.pose_error_m, bus_load_peak, phases.<phase>.twist_error)")
        where = "--figure" if figure is not None else f"{where_is(('figure',), source, text)}: figure"
        raise ConfigError(f"{where}: no run has a figure named {chosen!r}{hint}")
    name = spec.name or Path(path).stem
    return Plan(spec, source, text, name, list(spec.axes), runs, merged, warnings, chosen, figures, version)
