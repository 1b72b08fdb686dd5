"""`holocart sweep`: the spec, the plan of runs, the engines, the results, resume and worker loss.

The runs are short (a 0.4 s scenario written by the test, no plots), so the sweeps that run cost
seconds. Nothing here measures the machine's speed: throughput and overhead are reported by a
sweep, never asserted. Dask runs in a subprocess (`holocart sweep --engine dask-local:2`), as a
user runs it, except the worker-loss test, which needs a run function that kills its worker.
"""

from __future__ import annotations

import csv
import functools
import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sweep_tools import CONFIGS, ROOT, always_raises, counting, kill_once, write_sweep
from holocart.firmware.config import set_value
from holocart.sim.cli.main import main
from holocart.sim.sweep import plan as plan_mod
from holocart.sim.sweep.engine import DASK_MISSING, DaskEngine, EngineError, LocalEngine, parse_engine
from holocart.sim.sweep.plan import build_plan, yaml_text
from holocart.sim.sweep.progress import SweepProgress
from holocart.sim.sweep.results import TIMING_FIELDS, flatten, without_timing
from holocart.sim.sweep.runner import run_sweep

SWEEPS = CONFIGS / "sweeps"

#: 2 robots x 4 points x 5 seeds = 40 runs; kiwi3 at low kp and friction fails its expectation
FORTY = """\
name: forty
robots: [{configs}/mecanum4.yaml, {configs}/kiwi3.yaml]
scenarios: [short.yaml]
axes:
  plant.friction_mu: [0.3, 0.8]
  drivers.velocity_kp_nm_s_per_rad: [0.2, 0.5]
seeds: {{from: 0, count: 5}}
"""

EIGHT = """\
name: eight
robots: [{configs}/mecanum4.yaml]
scenarios: [short.yaml]
axes:
  plant.friction_mu: [0.5, 0.8]
seeds: [0, 1, 2, 3]
"""


def _cli(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m holocart.sim.cli ARGV` in a subprocess, as a user runs it."""
    return subprocess.run([sys.executable, "-m", "holocart.sim.cli", *argv], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, stdin=subprocess.DEVNULL)


def _rows(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def _comparable(run_dir: Path) -> str:
    """A run's summary.json with the timing fields blanked, as text (byte-comparable)."""
    return json.dumps(without_timing(json.loads((run_dir / "summary.json").read_text())), indent=2)


# --- the spec --------------------------------------------------------------------------------------

def test_the_shipped_sweeps_validate_and_cover_what_they_say():
    pi = build_plan(SWEEPS / "pi_friction.yaml")
    assert len(pi.runs) == 7 * 6 * 3 and pi.axes[:2] == ["drivers.velocity_kp_nm_s_per_rad", "plant.friction_mu"]
    kps = sorted({r.params["drivers.velocity_kp_nm_s_per_rad"] for r in pi.runs})
    assert kps[0] == 0.01 and kps[-1] == 20 and len(kps) == 7
    assert all(b / a == pytest.approx(kps[1] / kps[0], rel=1e-3) for a, b in zip(kps, kps[1:]))   # log steps
    reg = build_plan(SWEEPS / "regression.yaml")
    robots = {p.stem for p in CONFIGS.glob("*.yaml")}
    scenarios = {yaml.safe_load(p.read_text())["name"] for p in (CONFIGS / "scenarios").glob("*.yaml")}
    assert {r.robot_name for r in reg.runs} == robots and len(robots) >= 5
    assert {r.scenario_name for r in reg.runs} == scenarios | {"demo"}
    assert len(reg.runs) == len(robots) * (len(scenarios) + 1) * 5
    assert {r.seed for r in reg.runs} == {0, 1, 2, 3, 4}


def test_the_readme_shows_the_shipped_pi_friction_spec_as_it_is():
    import re

    readme = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```yaml\n(.*?)```", readme, flags=re.S)
                 if b.startswith("# configs/sweeps/pi_friction.yaml"))
    shipped = yaml.safe_load((SWEEPS / "pi_friction.yaml").read_text())
    shown = yaml.safe_load(block)
    assert shown == {k: shipped[k] for k in shown} and set(shipped) - set(shown) <= {"description"}
    dry = next(b for b in re.findall(r"```text\n(.*?)```", readme, flags=re.S) if "--dry-run" in b)
    shown_lines = dry.splitlines()[1:]
    r = _cli("sweep", "configs/sweeps/pi_friction.yaml", "--dry-run", "--limit", "1")
    printed = r.stdout.splitlines()
    assert printed[0].startswith(shown_lines[0]) and printed[1] == shown_lines[1]
    assert printed[2].split()[1:] == shown_lines[2].split()[1:]     # the id hashes the files: not pinned
    for picture in re.findall(r"!\[[^]]*\]\(([^)]+)\)", readme):
        png = (ROOT / picture).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n", picture


def test_a_grid_crosses_every_axis_in_order_and_a_range_has_both_ends(tmp_path):
    spec = write_sweep(tmp_path, """\
robots: [{configs}/mecanum4.yaml]
scenarios: [short.yaml, demo]
axes:
  plant.friction_mu: {{from: 0.2, to: 0.8, steps: 4}}
  plant.friction_iterations: {{from: 2, to: 8, steps: 4}}
  drivers.stop_mode.estop: [ramp, coast]
seeds: [3, 1]
""")
    p = build_plan(spec)
    assert len(p.runs) == 2 * 4 * 4 * 2 * 2
    first = p.runs[0]
    assert (first.scenario_name, first.seed, first.params) == ("short", 3, {
        "plant.friction_mu": 0.2, "plant.friction_iterations": 2, "drivers.stop_mode.estop": "ramp"})
    assert [r.params["plant.friction_mu"] for r in p.runs[:64:16]] == [0.2, 0.4, 0.6, 0.8]
    assert sorted({r.params["plant.friction_iterations"] for r in p.runs}) == [2, 4, 6, 8]   # integers stay so
    assert first.overrides == ("plant.friction_mu=0.2", "plant.friction_iterations=2", "drivers.stop_mode.estop=ramp")
    assert p.runs[-1].scenario_name == "demo" and p.runs[-1].scenario is None


def test_sampling_draws_the_same_points_every_time_within_the_distributions(tmp_path):
    body = """\
robots: [{configs}/mecanum4.yaml]
scenarios: [short.yaml]
samples: 50
sample_seed: %d
axes:
  plant.friction_mu: {{random: uniform, low: 0.2, high: 0.9}}
  drivers.velocity_kp_nm_s_per_rad: {{random: loguniform, low: 0.05, high: 5}}
  plant.friction_iterations: {{random: integers, low: 2, high: 6}}
  drivers.velocity_ki_nm_per_rad: {{random: normal, mean: 5, std: 2, low: 0}}
"""
    a = build_plan(write_sweep(tmp_path / "a", body % 7))
    b = build_plan(write_sweep(tmp_path / "b", body % 7))
    c = build_plan(write_sweep(tmp_path / "c", body % 8))
    pa = [r.params for r in a.runs]
    assert pa == [r.params for r in b.runs] and pa != [r.params for r in c.runs]
    assert len(pa) + a.merged == 50
    assert all(0.2 <= p["plant.friction_mu"] <= 0.9 and 0.05 <= p["drivers.velocity_kp_nm_s_per_rad"] <= 5
               and p["plant.friction_iterations"] in range(2, 7) and p["drivers.velocity_ki_nm_per_rad"] >= 0
               for p in pa)
    assert len({p["plant.friction_mu"] for p in pa}) > 40
    # a list axis in a sampled sweep is drawn from its values; equal points are one run
    d = build_plan(write_sweep(tmp_path / "d", """\
robots: [{configs}/mecanum4.yaml]
scenarios: [short.yaml]
samples: 30
axes:
  plant.friction_mu: [0.4, 0.8]
"""))
    assert len(d.runs) == 2 and d.merged == 28


def test_the_run_id_hashes_file_contents_overrides_seed_and_version(tmp_path, monkeypatch):
    def ids(folder: Path, robot_text: str, body_extra: str = "") -> list[str]:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "robot.yaml").write_text(robot_text)
        spec = write_sweep(folder, "robots: [robot.yaml]\nscenarios: [short.yaml]\nseeds: [0, 1]\n" + body_extra)
        return [r.id for r in build_plan(spec).runs]

    base = (CONFIGS / "mecanum4.yaml").read_text()
    a = ids(tmp_path / "a", base)
    assert len(set(a)) == 2                                              # the seed is in it
    assert ids(tmp_path / "b", base) == a                                # another path, the same contents
    assert ids(tmp_path / "c", base.replace("mass_kg: 12.0", "mass_kg: 12.5")) != a  # same name, new contents
    assert ids(tmp_path / "d", base, "set: [plant.friction_mu=0.7]\n") != a
    monkeypatch.setattr(plan_mod, "holocart_version", lambda: "99.0")
    assert ids(tmp_path / "e", base) != a


@settings(max_examples=200, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers(-10**9, 10**9)
                    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=12),
                    lambda kids: st.lists(kids, max_size=4), max_leaves=8))
@example("\x85")            # NEL, a line break to a YAML reader (PyYAML wrote it raw: read back as " ")
@example(["a\u2028b", "é"])
@example("\n")              # a line break: written double-quoted (PyYAML's styles folded it)
@example({"k": [1, "x\r\ny", None, 2.5]})
@example(["1e6", "-1.5E-3"])  # numbers to --set's reader (YAML 1.2), strings to PyYAML's emitter: quoted
def test_an_axis_value_becomes_set_text_that_parses_back_to_it(v):
    text = yaml_text(v)
    assert set_value(text) == v                         # as --set reads it
    assert not any(c in text for c in "\n\r\x85\u2028\u2029"), repr(text)   # one line


BAD_SPECS = [
    ("robots: [{configs}/mecanum4.yaml]\naxis:\n  plant.friction_mu: [0.5]\n", 2, "axis", "unknown key 'axis' (did you mean 'axes'?)"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  plant.friction_mu: {{from: 0.1, to: 0.9}}\n", 3, "axes.plant.friction_mu", "a range needs from, to and steps (missing steps)"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  plant.friction_mu: {{random: uniform, low: 0.1, high: 0.9}}\n", 3, "axes.plant.friction_mu.random", "needs `samples: N`"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  plant.friction_mu: [0.2, .nan]\n", 3, "axes.plant.friction_mu.values[1]", "must be a finite number"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  plant.friction_mu: [0.2]\n  plant.friction_mu: [0.4]\n", 4, "", "duplicate key 'plant.friction_mu' (also line 3)"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  drivers.velocity_kp_nm_s_per_rad: [0.5, 2000]\n", 3, "axes.drivers.velocity_kp_nm_s_per_rad", "--set drivers.velocity_kp_nm_s_per_rad=2000: drivers.velocity_kp_nm_s_per_rad: must be <= 1000"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  drivers.velocity_kpp: [0.5]\n", 3, "axes.drivers.velocity_kpp", "unknown key 'velocity_kpp'"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  drivers.loop_rate_hz: [1000, 5000]\n  plant.step_s: [0.0001, 0.0005]\n", 4, "axes.plant.step_s", "plant.step_s: must be <= the driver period 0.2 ms"),
    ("robots: [{configs}/nothing*.yaml]\n", 1, "robots[0]", "no file matches"),
    ("robots: [{configs}/mecanum4.yaml]\nscenarios: [missing.yaml]\n", 2, "scenarios[0]", "no such file"),
    ("robots: [{configs}/mecanum4.yaml]\nfigure: worst.twist_eror\n", 2, "figure", "did you mean 'worst.twist_error'?"),
    ("robots: [{configs}/mecanum4.yaml]\nseeds: [1, 2, 1]\n", 2, "seeds[2]", "seed 1 is listed twice"),
    ("robots: [{configs}/mecanum4.yaml]\nseeds: {{from: 4294967290, count: 10}}\n", 2, "seeds.count", "seeds go up to 2^32 - 1"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  a.b: [1]\n  c.d: [1]\n  e.f: [1]\nset: [a.b=2]\n", 3, "axes.a.b", "also fixed by set[0]"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n  'plant..mu': [1]\n", 3, "axes.plant..mu", "must be a --set path"),
    ("robots: [{configs}/mecanum4.yaml]\naxes:\n" + "".join(f"  plant.p{i}: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]\n" for i in range(6)),
     2, "axes", "the grid has 1000000 runs, more than 100000"),
    ("robots: [{configs}/mecanum4.yaml]\nscenarios: [short.yaml]\nname: ../../escaped\n", 3, "name",
     ("must be a plain file name (no folders, not . or .., printable: the sweep writes into sweeps/<name>/), "
      "got '../../escaped'")),
    ("robots: [{configs}/mecanum4.yaml]\nscenarios: [short.yaml]\nname: /tmp/x\n", 3, "name",
     "must be a plain file name"),
    ("robots: [{configs}/mecanum4.yaml]\nscenarios: [short.yaml]\nname: '..'\n", 3, "name", "got '..'"),
    ("robots: [{configs}/mecanum4.yaml]\nscenarios: [short.yaml]\nname: 'a\\\\b'\n", 3, "name",
     "must be a plain file name"),
    ("robots: [{configs}/mecanum4.yaml]\nscenarios: [short.yaml]\nseeds: [true]\n", 3, "seeds[0]",
     "must be an integer, got true"),
    ("robots: [{configs}/mecanum4.yaml]\nscenarios: [short.yaml]\naxes:\n  chassis.mass_kg: [12, true]\n", 4,
     "axes.chassis.mass_kg", "--set chassis.mass_kg=true: chassis.mass_kg: must be a number, got true"),
]


@pytest.mark.parametrize("body,line,field,reason", BAD_SPECS, ids=[b[3][:30] for b in BAD_SPECS])
def test_a_bad_spec_is_one_line_naming_file_line_and_field_before_any_run(tmp_path, capsys, body, line, field,
                                                                            reason):
    spec = write_sweep(tmp_path, body)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"holocart: {spec}:{line}: {field + ': ' if field else ''}"), err
    assert reason in err, err
    assert not out.exists()                           # nothing was written, nothing ran


def test_a_bad_robot_or_scenario_file_names_the_spec_entry_and_the_file_line(tmp_path, capsys):
    (tmp_path / "broken.yaml").write_text("name: x\nchassis: [\n")
    wheel = _scenario_with_wheel("nose")
    for body, want in (("robots: [broken.yaml]\n", "spec.yaml:1: robots[0]: "),
                       ("robots: [{configs}/kiwi3.yaml]\nscenarios: [demo, short.yaml]\n", "spec.yaml:2: scenarios[1]: ")):
        spec = write_sweep(tmp_path, body, scenario=wheel)
        assert main(["sweep", str(spec), "--dry-run"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"holocart: {tmp_path}/{want}"), err
    assert "broken.yaml:3: invalid YAML" in _spec_error(tmp_path, "robots: [broken.yaml]\n", capsys)
    assert "short.yaml:5: events[0].wheel: no wheel 'nose' on kiwi3" in _spec_error(
        tmp_path, "robots: [{configs}/kiwi3.yaml]\nscenarios: [short.yaml]\n", capsys, wheel)


def test_a_scenario_with_two_phases_of_one_name_is_refused_not_merged_into_one_column(tmp_path, capsys):
    twice = "name: s\nphases:\n  - {name: drive, for_s: 0.2}\n  - {name: drive, for_s: 0.2, twist: [0.3, 0, 0]}\n"
    err = _spec_error(tmp_path, "robots: [{configs}/mecanum4.yaml]\nscenarios: [short.yaml]\n", capsys, twice)
    assert err == (f"holocart: {tmp_path}/spec.yaml:2: scenarios[0]: {tmp_path}/short.yaml:4: phases[1].name: "
                   "duplicate phase name 'drive' (also phases[0])\n")


def _scenario_with_wheel(wheel: str) -> str:
    return ("name: s\nphases:\n  - {name: a, for_s: 1.0}\nevents:\n"
            f"  - {{at_s: 0.5, do: driver_silent, wheel: {wheel}}}\n")


def _spec_error(folder: Path, body: str, capsys, scenario: str | None = None) -> str:
    spec = write_sweep(folder, body, **({"scenario": scenario} if scenario else {}))
    assert main(["sweep", str(spec), "--dry-run"]) == 2
    return capsys.readouterr().err


def test_bad_arguments_and_engines_are_one_line_errors_before_any_run(tmp_path, capsys):
    spec = write_sweep(tmp_path, EIGHT)
    out = tmp_path / "out"
    for argv, reason in ((["--limit", "0"], "--limit: must be >= 1"),
                         (["--engine", "local:0"], "the number of workers must be 1..1024"),
                         (["--engine", "ray://x"], "expected local, local:N, dask-local:N or dask://HOST:PORT"),
                         (["--figure", "nope"], "--figure: no run has a figure named 'nope'")):
        assert main(["sweep", str(spec), "--out", str(out), *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and reason in err, err
    assert not out.exists()
    (tmp_path / "file").write_text("")
    assert main(["sweep", str(spec), "--out", str(tmp_path / "file")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


def test_the_engines_parse_and_dask_engines_need_dask():
    assert parse_engine("local:3").workers == 3 and parse_engine(None).name.startswith("local:")
    assert isinstance(parse_engine("dask-local:2"), DaskEngine) and parse_engine("dask-local:2").workers == 2
    assert parse_engine("dask://127.0.0.1:8786").address == "tcp://127.0.0.1:8786"
    with pytest.raises(EngineError, match="port must be 1..65535"):
        parse_engine("dask://host:70000")


def test_a_dask_engine_without_dask_installed_says_how_to_install_it(tmp_path):
    spec = write_sweep(tmp_path, EIGHT)
    code = ("import sys; sys.modules['dask'] = sys.modules['dask.distributed'] = None\n"
            "from holocart.sim.cli.main import main\n"
            f"sys.exit(main(['sweep', {str(spec)!r}, '--engine', 'dask-local:2', '--out', {str(tmp_path / 'o')!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr == f"holocart: {DASK_MISSING}\n" and "pip install holocart[dask]" in r.stderr
    assert not (tmp_path / "o").exists()


def test_dry_run_prints_the_runs_and_their_parameters_and_runs_nothing(tmp_path, capsys):
    spec = write_sweep(tmp_path, FORTY)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--dry-run", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "holocart sweep: forty: 40 runs (2 robots x 1 scenario x 4 points x 5 seeds)"
    assert lines[1].split() == ["run", "robot", "scenario", "seed", "plant.friction_mu",
                                "drivers.velocity_kp_nm_s_per_rad"]
    ids = [r.id for r in build_plan(spec).runs]
    assert [l.split() for l in lines[2:]][0] == [ids[0], "mecanum4", "short", "0", "0.3", "0.2"]
    assert [l.split()[0] for l in lines[2:]] == ids
    assert not out.exists()
    assert main(["sweep", str(spec), "--dry-run", "--limit", "3"]) == 0
    text = capsys.readouterr().out
    assert "40 runs" in text and "(the first 3 by --limit)" in text and len(text.splitlines()) == 2 + 3


# --- running sweeps --------------------------------------------------------------------------------

@pytest.mark.slow
def test_forty_runs_on_dask_local_on_local_and_alone_give_the_same_summaries(tmp_path, capsys):
    """The proof of the engines: per run, summary.json is byte for byte the same apart from the
    timing fields, on `dask-local:2`, on `local:2`, and made alone with `holocart run --set ...`
    (the command each record gives); the bus logs are the same bytes too."""
    spec = write_sweep(tmp_path, FORTY)
    runs = build_plan(spec).runs
    assert len(runs) == 40
    on_dask = tmp_path / "dask"
    r = _cli("sweep", str(spec), "--engine", "dask-local:2", "--out", str(on_dask), "--no-plot")
    assert r.returncode == 1, r.stderr            # some kiwi3 runs fail their expectation
    assert "\r" not in r.stderr and "Traceback" not in r.stderr, r.stderr   # no progress bar when piped
    on_local = tmp_path / "local"
    assert main(["sweep", str(spec), "--engine", "local:2", "--out", str(on_local), "--no-plot"]) == 1
    capsys.readouterr()
    for out, engine in ((on_dask, "dask-local:2"), (on_local, "local:2")):
        s = json.loads((out / "summary.json").read_text())
        assert (s["engine"], s["runs"], s["recorded"], s["ran"]) == (engine, 40, 40, 40)
        assert s["passed"] + s["failed"] == 40 and s["passed"] > 0 and s["failed"] > 0 and s["errors"] == 0
        assert s["timing_fields"] == [".".join(f) for f in TIMING_FIELDS]
        assert sorted(row["run"] for row in _rows(out)) == sorted(r.id for r in runs)
    logs = set()
    for run in runs:
        rec = json.loads((on_local / "runs" / run.id / "result.json").read_text())
        argv = shlex.split(rec["command"])
        assert argv[:2] == ["holocart", "run"]
        alone = tmp_path / "alone" / run.id
        code = main(argv[1:] + ["--out", str(alone), "--no-plot"])
        capsys.readouterr()
        assert code == (0 if rec["status"] == "pass" else 1)
        want = _comparable(alone)
        assert _comparable(on_local / "runs" / run.id) == want, run.id
        assert _comparable(on_dask / "runs" / run.id) == want, run.id
        bus = (alone / "bus.log").read_bytes()
        assert (on_local / "runs" / run.id / "bus.log").read_bytes() == bus
        assert (on_dask / "runs" / run.id / "bus.log").read_bytes() == bus
        logs.add(bus)
    assert len(logs) == 40       # every run differs (seeds drop other frames): the comparison means something
    # the timing fields are what differs between machines and engines, and nothing else
    a = json.loads((on_local / "runs" / runs[0].id / "summary.json").read_text())
    assert all(isinstance(a[k], float) for k in ("wall_s", "real_time_factor"))


@pytest.mark.slow
def test_a_sweep_on_a_running_dask_scheduler_with_workers_of_its_own(tmp_path, capsys):
    """`dask scheduler` and `dask worker` as a user starts them on other hosts (here: loopback),
    and `--engine dask://HOST:PORT`: the same results as the local pool."""
    import time

    dask = Path(sys.executable).with_name("dask")
    info = tmp_path / "scheduler.json"
    local = ["--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]
    procs = [subprocess.Popen([str(dask), "scheduler", "--port", "0", "--scheduler-file", str(info), *local],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 120
        while not (info.exists() and info.read_text().strip().endswith("}")):
            assert procs[0].poll() is None and time.monotonic() < deadline, "the Dask scheduler did not start"
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        procs.append(subprocess.Popen([str(dask), "worker", "--scheduler-file", str(info), "--nworkers", "2",
                                       "--nthreads", "1", *local], stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        spec = write_sweep(tmp_path, EIGHT)
        engine = address.replace("tcp://", "dask://")
        assert main(["sweep", str(spec), "--engine", engine, "--out", str(tmp_path / "d"), "--no-plot"]) == 0
        assert main(["sweep", str(spec), "--engine", "local:2", "--out", str(tmp_path / "l"), "--no-plot"]) == 0
        capsys.readouterr()
        s = json.loads((tmp_path / "d" / "summary.json").read_text())
        assert s["engine"] == f"dask {address}" and s["recorded"] == s["passed"] == 8
        for run in build_plan(spec).runs:
            assert _comparable(tmp_path / "d" / "runs" / run.id) == _comparable(tmp_path / "l" / "runs" / run.id)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=30)


def test_results_csv_has_a_row_per_run_with_parameters_verdict_and_every_phase_figure(tmp_path, capsys):
    spec = write_sweep(tmp_path, FORTY)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--engine", "local:2", "--out", str(out), "--no-plot", "--limit", "6"]) == 0
    text = capsys.readouterr().out
    assert "6 of 6 runs recorded" in text and "runs/s" in text and "engine overhead" in text
    rows = _rows(out)
    plan = build_plan(spec)
    assert [r["run"] for r in rows] == [r.id for r in plan.runs[:6]]          # the first 6, in order
    for row, run in zip(rows, plan.runs):
        rdir = out / "runs" / run.id
        summary = json.loads((rdir / "summary.json").read_text())
        figs = flatten(summary)
        assert row["status"] == ("pass" if summary["expectations"]["passed"] else "fail")
        assert row["passed"] == ("true" if row["status"] == "pass" else "false")
        assert row["robot"] == "mecanum4" and row["scenario"] == "short" and int(row["seed"]) == run.seed
        assert float(row["plant.friction_mu"]) == run.params["plant.friction_mu"]
        for phase in ("forward", "left"):
            for f in ("twist_error", "twist_error_max", "pose_error_m", "odometry_error_m", "saturation_events",
                      "achieved.vx", "commanded.vy", "start_s"):
                key = f"phases.{phase}.{f}"
                assert float(row[key]) == pytest.approx(figs[key], rel=1e-12), key
        assert float(row["real_time_factor"]) == summary["real_time_factor"] > 0
        assert float(row["worst.twist_error"]) == max(p["twist_error"] for p in summary["phases"])
    s = json.loads((out / "summary.json").read_text())
    t = s["timing"]
    assert t["throughput_runs_per_s"] > 0 and t["run_s_mean"] > 0 and t["engine_start_s"] > 0 and t["cpu_share"] > 0
    assert all(float(r["cpu_s"]) > 0 and float(r["run_s"]) > 0 for r in rows)
    assert t["overhead_per_run_ms"] is not None and t["overhead_samples"] >= 4 and t["worker_processes"] == 2


def test_a_run_that_fails_or_cannot_run_is_recorded_with_its_reason_and_the_sweep_goes_on(tmp_path, capsys):
    spec = write_sweep(tmp_path, EIGHT.replace("[0.5, 0.8]", "[0.5, 0.02]"))
    plan = build_plan(spec)
    out = tmp_path / "out"
    blocked = plan.runs[1]
    (out / "runs").mkdir(parents=True)
    (out / "runs" / blocked.id).write_text("a file where the run's folder goes")   # that run raises
    assert main(["sweep", str(spec), "--engine", "local:2", "--out", str(out), "--no-plot"]) == 1
    text = capsys.readouterr().out
    rows = {r["run"]: r for r in _rows(out)}
    assert len(rows) == 8
    assert rows[blocked.id]["status"] == "error" and rows[blocked.id]["reason"].startswith("FileExistsError")
    slippery = [r for r in plan.runs if r.params["plant.friction_mu"] == 0.02]
    assert all(rows[r.id]["status"] == "fail" and rows[r.id]["reason"].startswith("tracks: ") for r in slippery)
    assert sum(r["status"] == "pass" for r in rows.values()) == 3
    assert "[ERROR]" in text and "[FAIL]" in text
    # the run function itself raising is recorded too
    eng = LocalEngine(2)
    with eng:
        got = list(eng.map(always_raises, [_task(plan.runs[0], tmp_path / "x")]))
    assert got[0]["status"] == "error" and "RuntimeError: run function refuses" in got[0]["reason"]


def _task(run, out: Path) -> dict:
    from holocart.sim.sweep.runner import task_for

    return task_for(run, out, False, plan_mod.holocart_version())


def test_killing_a_local_worker_mid_sweep_loses_no_result_and_records_every_run_once(tmp_path):
    spec = write_sweep(tmp_path, EIGHT)
    plan = build_plan(spec)
    seen: list[str] = []
    fn = functools.partial(kill_once, plan.runs[3].id, str(tmp_path / "killed"))
    summary, records = run_sweep(plan, LocalEngine(2), tmp_path / "out", plot=False, run_fn=fn,
                                 on_record=lambda r: seen.append(r["run"]))
    assert (tmp_path / "killed").exists()                 # the worker did die, mid-sweep
    assert sorted(seen) == sorted(r.id for r in plan.runs)  # every run recorded exactly once
    assert all(r["status"] in ("pass", "fail") for r in records)
    assert summary["timing"]["worker_losses"] == 1 and summary["timing"]["resubmitted"] >= 1
    assert summary["recorded"] == summary["ran"] == 8
    assert sorted(r["run"] for r in _rows(tmp_path / "out")) == sorted(seen)


def test_killing_a_dask_worker_mid_sweep_loses_no_result_and_records_every_run_once(tmp_path, monkeypatch):
    from holocart.sim.sweep import engine

    monkeypatch.setattr(engine, "DASK_WINDOW", 1)   # 4 runs submitted ahead: the window refills as runs end
    spec = write_sweep(tmp_path, EIGHT)
    plan = build_plan(spec)
    seen: list[str] = []
    fn = functools.partial(kill_once, plan.runs[2].id, str(tmp_path / "killed"))
    summary, records = run_sweep(plan, DaskEngine(local_workers=2), tmp_path / "out", plot=False,
                                 run_fn=fn, on_record=lambda r: seen.append(r["run"]))
    assert (tmp_path / "killed").exists()
    assert sorted(seen) == sorted(r.id for r in plan.runs)
    assert all(r["status"] in ("pass", "fail") for r in records), [r["reason"] for r in records]
    assert summary["engine"] == "dask-local:2" and summary["recorded"] == 8


def test_resume_after_an_interrupted_sweep_runs_only_the_missing_runs(tmp_path, capsys, monkeypatch):
    from holocart.sim.sweep import runner

    spec = write_sweep(tmp_path, EIGHT)
    plan = build_plan(spec)
    out = tmp_path / "out"
    count = tmp_path / "ran"
    count.mkdir()
    fn = functools.partial(counting, str(count))

    def ctrl_c_after_three(rec):
        if len(list((out / "runs").glob("*/result.json"))) >= 3:
            raise KeyboardInterrupt              # what Ctrl-C does while the sweep waits for results

    summary, _ = run_sweep(plan, LocalEngine(2), out, plot=False, run_fn=fn, on_record=ctrl_c_after_three)
    assert summary["interrupted"] and summary["recorded"] == 3
    done = {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/result.json")}
    assert len(done) == 3 and len(_rows(out)) == 3
    outputs = {rid: (out / "runs" / rid / "summary.json").read_bytes() for rid in done}
    for f in count.iterdir():
        f.unlink()
    monkeypatch.setattr(runner, "run_one", fn)   # count what the resumed sweep runs
    assert main(["sweep", str(spec), "--engine", "local:2", "--out", str(out), "--no-plot", "--resume"]) in (0, 1)
    text = capsys.readouterr().out
    ran = {f.name.split(".")[0] for f in count.iterdir()}
    assert ran == {r.id for r in plan.runs} - set(done)          # only the missing runs, each once
    assert len(list(count.iterdir())) == 8 - 3
    s = json.loads((out / "summary.json").read_text())
    assert (s["resumed"], s["ran"], s["recorded"], s["interrupted"]) == (3, 5, 8, False)
    assert "3 kept from before (--resume)" in text
    for rid, mtime in done.items():               # the kept runs were not touched
        assert (out / "runs" / rid / "result.json").stat().st_mtime_ns == mtime
        assert (out / "runs" / rid / "summary.json").read_bytes() == outputs[rid]
    assert sorted(r["run"] for r in _rows(out)) == sorted(r.id for r in plan.runs)


def test_an_interrupted_sweep_says_how_to_resume_and_exits_130(tmp_path, capsys, monkeypatch):
    from holocart.sim.sweep import runner

    spec = write_sweep(tmp_path, EIGHT)
    calls = []

    def command_then_ctrl_c(task):
        calls.append(task["run"])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return "holocart run ..."

    monkeypatch.setattr(runner, "command", command_then_ctrl_c)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--engine", "local:2", "--out", str(out), "--no-plot"]) == 130
    err = capsys.readouterr().err
    assert "interrupted: 1 of 8 runs recorded" in err and "--resume` runs the other 7" in err
    assert json.loads((out / "summary.json").read_text())["interrupted"] is True


def test_the_shipped_sweeps_run_a_limited_slice(tmp_path, capsys):
    for name in ("pi_friction", "regression"):
        out = tmp_path / name
        code = main(["sweep", str(SWEEPS / f"{name}.yaml"), "--engine", "local:2", "--limit", "2", "--out", str(out),
                     "--no-plot"])
        capsys.readouterr()
        s = json.loads((out / "summary.json").read_text())
        assert s["runs"] == s["recorded"] == 2 and s["planned"] > 100 and s["errors"] == 0
        rows = _rows(out)
        if name == "regression":                 # the matrix must pass
            assert code == 0 and all(r["status"] == "pass" for r in rows)
        else:                                    # the slipperiest floor at the lowest gain: no tracking
            assert code == 1 and all(r["status"] == "fail" for r in rows)


@pytest.mark.slow
def test_sweep_png_is_drawn_and_matplotlib_is_imported_only_to_draw_it(tmp_path):
    spec = write_sweep(tmp_path, EIGHT)
    out = tmp_path / "out"
    code = ("import sys\nfrom holocart.sim.cli.main import main\n"
            f"c = main(['sweep', {str(spec)!r}, '--engine', 'local:1', '--out', {str(out)!r}, '--no-plot', '--limit', '2'])\n"
            "assert 'matplotlib' not in sys.modules, 'imported without a plot'\nsys.exit(c)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode in (0, 1), r.stderr
    assert not (out / "sweep.png").exists()
    r = _cli("sweep", str(spec), "--engine", "local:1", "--out", str(out), "--resume", "--figure",
             "phases.left.twist_error")
    assert r.returncode in (0, 1), r.stderr
    png = (out / "sweep.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    s = json.loads((out / "summary.json").read_text())
    assert (s["files"]["plot"], s["figure"], s["resumed"], s["ran"]) == ("sweep.png", "phases.left.twist_error", 2, 6)


# --- the progress line -----------------------------------------------------------------------------

class _Tty:
    def __init__(self):
        self.text = ""

    def write(self, s):
        self.text += s

    def flush(self):
        pass

    def isatty(self):
        return True


def test_the_progress_line_shows_runs_done_failed_errors_and_eta_on_a_terminal_only():
    import io

    assert SweepProgress.for_stream(io.StringIO(), 10) is None
    clock = iter([0.0, 1.0, 4.0, 4.2, 4.5])
    tty = _Tty()
    p = SweepProgress(tty, 10, already=2, wall=lambda: next(clock), min_interval_s=0.5)
    p.update({"status": "pass"})          # wall 1.0: the first run always shows
    p.update({"status": "fail"})          # wall 4.0
    p.update({"status": "error"})         # wall 4.2: too soon after the last line
    p.close()                             # wall 4.5: shows the last run, ends the line
    lines = tty.text.split("\r")[1:]
    assert len(lines) == 3 and tty.text.endswith("\n")
    assert "3/10 runs  0 failed  0 errors  1.00 runs/s  ETA 0:07" in lines[0]
    assert "4/10 runs  1 failed  0 errors  0.50 runs/s  ETA 0:12" in lines[1]
    assert "5/10 runs  1 failed  1 errors  0.67 runs/s  ETA 0:08  (0:04 so far)" in lines[2]
    assert lines[0].startswith("[" + "#" * 7 + "." * 17 + "]")
    done = _Tty()
    q = SweepProgress(done, 1, wall=iter([0.0, 2.0]).__next__)
    q.update({"status": "pass"})
    q.close()                             # the line already shows the end: nothing more but the newline
    assert done.text.count("\r") == 1 and "1/1 runs" in done.text and "done" in done.text
