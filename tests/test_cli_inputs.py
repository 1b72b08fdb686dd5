"""Wrong command-line input is refused in one line before any bus is opened or any run starts;
outputs stay inside --out; pipes close quietly; python-can's own configuration is honoured;
bus logs read as any capture (channel name, absolute times) in python-can and can-utils."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest

from holocart.bus import lockstep
from holocart.sim.cli.main import COMMANDS, main

ROOT = Path(__file__).resolve().parent.parent
MECANUM = str(ROOT / "configs" / "mecanum4.yaml")
KIWI = str(ROOT / "configs" / "kiwi3.yaml")
SHORT = "name: short\nphases:\n  - {name: forward, for_s: 0.3, twist: [0.3, 0.0, 0.0]}\n"
NO_SUCH_CAN = "socketcan:no-such-can9"   # opening it fails: an error about anything else came first


@pytest.fixture(autouse=True)
def _fresh_lockstep():
    lockstep.close_all()
    yield
    lockstep.close_all()


def cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def refused(capsys, *argv, contains: str) -> str:
    """Exit 2, nothing on stdout, exactly one line on stderr containing `contains`."""
    code, out, err = cli(capsys, *argv)
    lines = err.splitlines()
    assert code == 2 and out == "" and len(lines) == 1, (code, out, err)
    assert lines[0].startswith("holocart: ") and contains in lines[0], lines[0]
    return lines[0]


def holocart_command() -> list[str]:
    """The console script of the Python running the tests (not another holocart on PATH)."""
    exe = Path(sys.executable).with_name("holocart")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "holocart.sim.cli.main"]


def holocart(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(holocart_command() + [str(a) for a in args], capture_output=True, text=True, cwd=ROOT,
                          timeout=120, **kw)


def scenario(tmp_path) -> str:
    p = tmp_path / "short.yaml"
    p.write_text(SHORT)
    return str(p)


# --- bus specs ------------------------------------------------------------------------------------

@pytest.mark.parametrize("spec, message", [
    ("lockstep:x,clock=1", "clock cannot be set as KEY=VALUE"),
    ("virtual:x,interface=socketcan", "interface cannot be set as KEY=VALUE"),
    ("virtual:x,channel=y", "channel cannot be set as KEY=VALUE: give the channel after the interface"),
    ("virtual:x,bitrate=inf", "bitrate must be a finite number"),
    ("virtual:x,bitrate=nan", "bitrate must be a finite number"),
    ("virtual:x,bitrate=0.5", "bitrate must be an integer 5000..10000000 bit/s (--bus), got 0.5"),
    ("virtual:x,bitrate=99999999999", "bitrate must be an integer 5000..10000000"),
    ("virtual:x,bitrate=fast", "bitrate must be an integer"),
    ("nosuchcan:x", "unknown CAN interface 'nosuchcan'"),
])
@pytest.mark.parametrize("command", [
    ["run", MECANUM, "--realtime", "--duration", "0.2"],
    ["controller", MECANUM, "--duration", "0.2"],
    ["drivers", MECANUM, "--duration", "0.2"],
    ["twist", "0.1", "0", "0"],
    ["estop"],
    ["reset"],
])
def test_a_bad_bus_spec_is_one_line_before_anything_runs(tmp_path, capsys, spec, message, command):
    out = tmp_path / "o"
    extra = ["--out", out] if command[0] == "run" else []
    refused(capsys, *command, *extra, "--bus", spec, contains=message)
    assert not out.exists()


def test_run_refuses_a_bus_spec_it_would_ignore(tmp_path, capsys):
    # a lockstep run always runs on its own simulated bus
    refused(capsys, "run", MECANUM, "--bus", "socketcan:vcan0", "--out", tmp_path / "o",
            contains="--bus socketcan:vcan0: only with --realtime")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["controller", "drivers"])
def test_node_commands_refuse_the_lockstep_bus(capsys, command):
    refused(capsys, command, MECANUM, "--bus", "lockstep:x", "--duration", "0.2",
            contains="--bus: the lockstep bus runs on a simulated clock inside one process")


@pytest.mark.parametrize("argv, message", [
    (["run", MECANUM, "--duration", "1e300"], "--duration: must be > 0 and at most 1e+06 s, got 1e+300"),
    (["run", MECANUM, "--duration", "nan"], "--duration: must be > 0"),
    (["controller", MECANUM, "--duration", "1e300", "--bus", NO_SUCH_CAN], "--duration: must be > 0 and at most"),
    (["drivers", MECANUM, "--duration", "-1", "--bus", NO_SUCH_CAN], "--duration: must be > 0"),
    (["twist", "0", "0", "0", "--for", "1e300", "--bus", NO_SUCH_CAN], "--for: must be > 0 and at most 1e+06 s"),
    (["twist", "0", "0", "0", "--for", "0", "--bus", NO_SUCH_CAN], "--for: must be > 0"),
    (["perf", "--sim-seconds", "nan"], "--sim-seconds: must be > 0 and at most 3600 s"),
    (["perf", "--sim-seconds", "0"], "--sim-seconds: must be > 0"),
    (["perf", "--repeat", "0"], "--repeat: must be >= 1"),
    (["perf", "--rt-seconds", "inf"], "--rt-seconds: must be >= 0 and at most 3600 s"),
    (["perf", "--scale-seconds", "-1"], "--scale-seconds: must be >= 0 and at most 3600 s"),
])
def test_lengths_of_time_are_finite_and_bounded_before_anything_runs(tmp_path, capsys, argv, message):
    extra = ["--out", tmp_path / "o"] if argv[0] == "run" else []
    refused(capsys, *argv, *extra, contains=message)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("hz", ["0", "-250", "nan", "inf", "300", "2000"])
def test_telemetry_rate_divides_the_controller_rate_before_anything_runs(tmp_path, capsys, hz):
    refused(capsys, "run", MECANUM, "--telemetry-hz", hz, "--out", tmp_path / "o",
            contains=f"--telemetry-hz: {float(hz):g} Hz is not the controller's 1000 Hz divided by a whole number")
    assert not (tmp_path / "o").exists()


# --- twist --rate ---------------------------------------------------------------------------------

@pytest.mark.parametrize("rate", ["inf", "-inf", "nan", "0", "-5", "1e7", "7408"])
def test_twist_rate_is_bounded_by_what_the_bus_carries_before_the_bus_is_opened(capsys, rate):
    # 1 Mbit/s carries at most 1e6 / 135 = 7407 TwistCommand frames per second (bus/bits.py)
    refused(capsys, "twist", "0.1", "0", "0", f"--rate={rate}", "--bus", NO_SUCH_CAN,
            contains="--rate: must be > 0 and at most 7407 frames/s (what 1000000 bit/s carries)")


def test_twist_rate_bound_follows_the_bitrate_and_a_rate_inside_it_is_sent(capsys):
    refused(capsys, "twist", "0.1", "0", "0", "--rate", "1000", "--bus", "virtual:slow,bitrate=125000",
            contains="at most 926 frames/s (what 125000 bit/s carries), got 1000")
    listener = can.Bus(interface="virtual", channel="slow")
    try:
        code, out, err = cli(capsys, "twist", "0.1", "0", "0", "--rate", "900", "--for", "0.01",
                             "--bus", "virtual:slow,bitrate=125000")
        assert code == 0
        assert "sent 10 frames (0 failed)" in err      # ENABLE + round(0.01 * 900) twists
        got = []
        while (m := listener.recv(0)) is not None:
            got.append(m.arbitration_id)
        assert got == [0x101] + [0x100] * 9
    finally:
        listener.shutdown()


def test_twist_with_rate_zero_no_longer_means_the_default(capsys):
    refused(capsys, "twist", "0", "0", "0", "--rate", "0", "--bus", "virtual:x", contains="got 0")


# --- outputs of holocart run ---------------------------------------------------------------------

@pytest.mark.parametrize("name, reason", [
    ("", "must be a plain file name (no folder), got ''"),
    ("../../x.log", "must be a plain file name (no folder), got '../../x.log'"),
    ("/etc/x.log", "must be a plain file name (no folder), got '/etc/x.log'"),
    ("sub/x.log", "must be a plain file name"),
    (".log", "must be a plain file name"),
    ("bus.xyz", "must be a file name ending in .log, .asc, .blf, .trc, .csv, got 'bus.xyz'"),
    ("bus", "must be a file name ending in"),
    ("telemetry.csv", "must be a name other than the run's telemetry.csv"),
    ("bus\n.log", "must be a plain file name"),
])
def test_log_name_is_a_plain_file_name_inside_out_checked_before_the_run(tmp_path, capsys, name, reason):
    out = tmp_path / "runs" / "o"
    refused(capsys, "run", MECANUM, "--duration", "0.2", "--out", out, "--log-name", name,
            contains=f"--log-name: {reason}")
    assert not out.exists() and not (tmp_path / "x.log").exists()


@pytest.mark.parametrize("name", ["bus.log", "bus.asc", "bus.blf", "bus.trc", "bus.csv"])
def test_every_advertised_log_format_is_written(tmp_path, name):
    assert main(["run", MECANUM, "--scenario", scenario(tmp_path), "--out", str(tmp_path / "o"),
                 "--log-name", name, "--no-plot"]) == 0
    with can.LogReader(str(tmp_path / "o" / name)) as reader:
        assert sum(1 for _ in reader) > 1000


def test_out_naming_a_file_is_refused_before_the_run(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("keep me")
    refused(capsys, "run", MECANUM, "--out", f, contains=f"--out {f}: exists and is not a folder")
    refused(capsys, "run", MECANUM, "--out", f / "sub", contains=f"--out {f / 'sub'}: cannot create: Not a directory")
    assert f.read_text() == "keep me"


def test_an_output_that_cannot_be_written_is_refused_before_the_run(tmp_path, capsys):
    out = tmp_path / "o"
    (out / "summary.json").mkdir(parents=True)
    refused(capsys, "run", MECANUM, "--out", out, contains=f"--out: {out / 'summary.json'} exists and is not a file")
    (out / "summary.json").rmdir()
    outside = tmp_path / "outside.log"
    outside.write_text("")
    (out / "bus.log").symlink_to(outside)
    refused(capsys, "run", MECANUM, "--out", out, contains="is a symbolic link")
    assert outside.read_text() == "" and not (out / "telemetry.csv").exists()


# --- pipes --------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv", [["dbc", "--json"], ["dbc"], ["check", MECANUM], ["check", MECANUM, "--json"]])
def test_a_reader_that_went_away_is_not_an_error(argv):
    # a real pipe whose reading end is closed before the command writes: every write is EPIPE
    read, write = os.pipe()
    os.close(read)
    try:
        r = subprocess.run(holocart_command() + argv, stdout=write, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=120)
    finally:
        os.close(write)
    assert r.stderr == "" and r.returncode == 0


@pytest.mark.parametrize("command", ["dbc --json", f"check {MECANUM}"])
def test_piping_into_head_is_silent(command):
    exe = " ".join(holocart_command())
    r = subprocess.run(["bash", "-o", "pipefail", "-c", f"{exe} {command} | head -2"], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and r.stderr == "" and len(r.stdout.splitlines()) == 2


# --- help -----------------------------------------------------------------------------------------

def test_bare_holocart_prints_the_usage_with_every_command(capsys):
    code, out, err = cli(capsys)
    assert code == 2 and out == ""
    assert err.startswith("usage: holocart")
    for name in COMMANDS:
        assert f"\n    {name} " in err
    assert "Exit codes" in err


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_texts_are_plain_text_for_users(capsys, name):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: holocart {name}")
    for markup in ("``", ":func:", ":ref:", ".. "):
        assert markup not in text, markup
    assert "issue" not in text.lower()


# --- python-can habits -------------------------------------------------------------------------------

@pytest.fixture
def canrc(tmp_path, monkeypatch):
    """A ~/.canrc in a temporary HOME (never the machine's)."""
    monkeypatch.setenv("HOME", str(tmp_path))

    def write(**values):
        text = "[default]\n" + "".join(f"{k} = {v}\n" for k, v in values.items())
        (tmp_path / ".canrc").write_text(text)
    return write


def drain(bus) -> list[int]:
    ids = []
    while (m := bus.recv(0)) is not None:
        ids.append(m.arbitration_id)
    return ids


def test_host_commands_use_the_canrc_when_no_bus_is_given(capsys, canrc):
    canrc(interface="virtual", channel="from-rc")
    listener = can.Bus(interface="virtual", channel="from-rc")
    try:
        code, _, err = cli(capsys, "estop")
        assert code == 0 and drain(listener) == [0x000]
        assert "virtual channel 'from-rc'" in err and "reaches no other process" in err
        assert cli(capsys, "reset", "--enable")[0] == 0 and drain(listener) == [0x101, 0x101]
        assert cli(capsys, "twist", "0.2", "0", "0", "--for", "0.02")[0] == 0
        assert drain(listener) == [0x101, 0x100]     # ENABLE, then one twist at 50 Hz
    finally:
        listener.shutdown()


def test_environment_beats_the_canrc_and_bus_beats_both(capsys, canrc, monkeypatch):
    # python-can's own order (can.util.load_config: environment, then files), and --bus first
    canrc(interface="virtual", channel="from-rc")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    buses = {c: can.Bus(interface="virtual", channel=c) for c in ("from-rc", "from-env", "from-spec")}
    try:
        assert cli(capsys, "estop")[0] == 0
        assert cli(capsys, "estop", "--bus", "virtual:from-spec")[0] == 0
        assert {c: drain(b) for c, b in buses.items()} == {"from-rc": [], "from-env": [0], "from-spec": [0]}
    finally:
        for b in buses.values():
            b.shutdown()


def test_python_can_configuration_beats_the_robot_config_bus_section(capsys, canrc, monkeypatch):
    listener = {c: can.Bus(interface="virtual", channel=c) for c in ("holocart", "machine")}
    try:
        assert cli(capsys, "estop", "--config", KIWI)[0] == 0            # nothing set up: the robot's
        monkeypatch.setenv("CAN_INTERFACE", "virtual")
        monkeypatch.setenv("CAN_CHANNEL", "machine")
        assert cli(capsys, "estop", "--config", KIWI)[0] == 0            # the machine's adapter
        assert {c: drain(b) for c, b in listener.items()} == {"holocart": [0], "machine": [0]}
        code, _, err = cli(capsys, "controller", MECANUM, "--duration", "0.05")
        assert code == 0
        assert "Virtual bus channel machine (from python-can's configuration)" in err
    finally:
        for b in listener.values():
            b.shutdown()


def test_without_any_bus_setting_host_commands_say_what_to_give(capsys):
    refused(capsys, "estop", contains="no bus: give --bus SPEC (e.g. socketcan:vcan0) or --config CONFIG, "
                                      "or name one in python-can's configuration")


@pytest.mark.parametrize("env, message", [
    ({"CAN_INTERFACE": "nosuchcan"}, "names unknown CAN interface 'nosuchcan'"),
    ({"CAN_INTERFACE": "virtual", "CAN_BITRATE": "fast"}, "bitrate must be an integer 5000..10000000 bit/s "
                                                          "(python-can config), got 'fast'"),
    ({"CAN_CONFIG": "{not json"}, "python-can configuration (CAN_* variables or ~/.canrc): Expecting"),
    ({"CAN_INTERFACE": "lockstep"}, "python-can config: the lockstep bus runs on a simulated clock"),
])
def test_a_broken_python_can_configuration_is_one_line(capsys, monkeypatch, env, message):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    refused(capsys, "estop", contains=message)


def test_a_whole_robot_run_never_goes_out_on_the_machines_adapter(tmp_path, capsys, monkeypatch):
    # `run --realtime` keeps every node in one process: python-can's configuration is not used
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "no-such-can9")
    code, out, err = cli(capsys, "run", MECANUM, "--realtime", "--scenario", scenario(tmp_path),
                         "--duration", "0.1", "--out", tmp_path / "o", "--no-plot")
    assert code in (0, 1) and "no-such-can9" not in out + err


def test_the_in_process_virtual_bus_is_named_for_what_it_is(capsys):
    code, _, err = cli(capsys, "controller", MECANUM, "--duration", "0.05")
    assert code == 0
    notes = [l for l in err.splitlines() if "note:" in l]
    assert notes == ["holocart controller: note: virtual channel 'holocart' is python-can's in-process virtual "
                     "bus: it reaches no other process (use e.g. --bus socketcan:vcan0 to talk to other programs)"]
    code, _, err = cli(capsys, "twist", "0.1", "0", "0", "--for", "0.02", "--bus", "virtual:x")
    assert code == 0 and sum("reaches no other process" in l for l in err.splitlines()) == 1


# --- bus logs -------------------------------------------------------------------------------------

def test_a_lockstep_bus_log_has_the_channel_and_times_from_the_default_epoch(tmp_path):
    out = tmp_path / "o"
    assert main(["run", MECANUM, "--scenario", scenario(tmp_path), "--set", "bus.channel=vcan0", "--out",
                 str(out), "--no-plot"]) == 0
    with can.LogReader(str(out / "bus.log")) as reader:
        msgs = list(reader)
    assert {m.channel for m in msgs} == {"vcan0"}
    epoch = 946_684_800.0   # 2000-01-01T00:00:00Z
    assert epoch < msgs[0].timestamp < epoch + 0.001 and msgs[-1].timestamp < epoch + 0.31
    assert all(a.timestamp <= b.timestamp for a, b in zip(msgs, msgs[1:]))


def test_log2asc_reads_the_bus_log_as_any_capture(tmp_path):
    log2asc = shutil.which("log2asc")
    assert log2asc, "can-utils is missing (tests/run.sh installs it)"
    out = tmp_path / "o"
    assert main(["run", MECANUM, "--scenario", scenario(tmp_path), "--out", str(out), "--no-plot",
                 "--log-epoch", "2024-05-01T12:00:00Z"]) == 0
    r = subprocess.run([log2asc, "-I", str(out / "bus.log"), "holocart"], capture_output=True, text=True,
                       timeout=60, env=dict(os.environ, TZ="UTC"))
    assert r.returncode == 0
    lines = r.stdout.splitlines()
    assert [l for l in lines if l.startswith("date")] == ["date Wed May  1 12:00:00 2024"]   # once
    frames = [l.split() for l in lines if l[:1] == " "]
    n_frames = sum(1 for _ in open(out / "bus.log"))
    assert len(frames) == n_frames > 1000
    times = [float(f[0]) for f in frames]
    assert times[0] == 0.0 and all(a <= b for a, b in zip(times, times[1:])) and 0.29 < times[-1] < 0.31
    assert {f[1] for f in frames} == {"1"}      # the log's channel holocart, mapped to ASC channel 1


@pytest.mark.parametrize("epoch, expected", [
    ("1e9", 1e9), ("1714564800.5", 1714564800.5), ("2024-05-01T12:00:00Z", 1714564800.0),
    ("2024-05-01T14:00:00+02:00", 1714564800.0), ("2024-05-01", 1714521600.0),
])
def test_log_epoch_sets_the_logs_t0(tmp_path, epoch, expected):
    out = tmp_path / "o"
    assert main(["run", MECANUM, "--scenario", scenario(tmp_path), "--out", str(out), "--no-plot",
                 "--log-epoch", epoch]) == 0
    with can.LogReader(str(out / "bus.log")) as reader:
        first = next(iter(reader))
    assert expected < first.timestamp < expected + 0.001


@pytest.mark.parametrize("epoch, reason", [
    ("yesterday", "expected Unix seconds, an ISO 8601 time"), ("0", "must be after 1970"),
    ("-5", "must be after 1970"), ("inf", "must be after 1970"), ("nan", "must be after 1970"),
    ("2200-01-01", "must be after 1970-01-01T00:00:01Z and before 2100"),
])
def test_a_bad_log_epoch_is_refused_before_the_run(tmp_path, capsys, epoch, reason):
    refused(capsys, "run", MECANUM, "--out", tmp_path / "o", "--log-epoch", epoch, contains=f"--log-epoch: {reason}")
    assert not (tmp_path / "o").exists()


# --- end to end, as the installed console script --------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["controller", MECANUM, "--bus", "lockstep:x,clock=1", "--duration", "0.1"], "clock cannot be set"),
    (["twist", "0", "0", "0", "--rate", "inf", "--bus", "virtual:x"], "--rate: must be > 0"),
    (["run", MECANUM, "--duration", "0.2", "--log-name", "../../x.log", "--out", "{tmp}/o"], "--log-name:"),
    (["run", MECANUM, "--duration", "0.2", "--log-name", "bus.xyz", "--out", "{tmp}/o"], "--log-name:"),
    (["run", MECANUM, "--duration", "0.2", "--out", "{tmp}/file"], "exists and is not a folder"),
    (["check", MECANUM, "--set", "wheels.9.radius_m=1"], "wheels is a list: no item '9'"),
])
def test_console_script_refuses_bad_arguments_with_exit_2_and_one_line(tmp_path, args, message):
    (tmp_path / "file").write_text("")
    r = holocart(*[a.replace("{tmp}", str(tmp_path)) for a in args])
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("holocart: ") and message in lines[0], r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["../escaped", "../../escaped", "ABSOLUTE", ".", "..", "sub/dir", "a\\b", "a\nb"])
def test_a_sweep_name_is_one_folder_name_inside_sweeps_checked_before_any_run(tmp_path, capsys, monkeypatch, name):
    # the default output folder is sweeps/<name>/: `name: ../../etc` wrote outside it
    work = tmp_path / "a" / "work"
    work.mkdir(parents=True)
    (work / "short.yaml").write_text(SHORT)
    name = str(tmp_path / "abs") if name == "ABSOLUTE" else name
    (work / "spec.yaml").write_text(f"name: {json.dumps(name)}\nrobots: [{MECANUM}]\nscenarios: [short.yaml]\n")
    monkeypatch.chdir(work)
    before = sorted(tmp_path.rglob("*"))
    refused(capsys, "sweep", "spec.yaml", contains="spec.yaml:1: name: must be a plain file name (no folders, not . "
                                                   "or .., printable: the sweep writes into sweeps/<name>/), "
                                                   f"got {name!r}")
    assert sorted(tmp_path.rglob("*")) == before
