"""report.png: its content as a user reads it, checked on the figure (artists, legends, labels,
text positions from the renderer), not on pixels."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.sim.bench.bench import Bench
from holocart.sim.cli.run import build_summary, report_inputs
from holocart.sim.bench.report import EVENT_COLOUR, figure
from holocart.sim.bench.scenario import demo, load_scenario

ROOT = Path(__file__).resolve().parent.parent


def _figure(robot: str, scenario, overrides=(), duration_s=None):
    cfg = load_robot(ROOT / "configs" / f"{robot}.yaml", overrides)
    sc = scenario if not isinstance(scenario, str) else load_scenario(ROOT / "configs" / "scenarios" / f"{scenario}.yaml", cfg)
    result = Bench(cfg, sc, duration_s=duration_s).run()
    summary = build_summary(cfg, sc, result, 0, "lockstep")
    return figure(**report_inputs(cfg, sc, result, summary))


@pytest.fixture(scope="module")
def demo_fig():
    import matplotlib.pyplot as plt

    fig = _figure("mecanum4", demo())
    yield fig
    plt.close(fig)


@pytest.fixture(scope="module")
def silent_fig():
    import matplotlib.pyplot as plt

    fig = _figure("mecanum4", "driver_silent")
    yield fig
    plt.close(fig)


def _boxes(fig, texts):
    r = fig.canvas.get_renderer()
    return [(t.get_text(), t.get_window_extent(r)) for t in texts]


def _overlapping(boxes):
    return [(a, b) for (a, ba), (b, bb) in itertools.combinations(boxes, 2) if ba.overlaps(bb)]


@pytest.mark.parametrize("panel", ["trajectory", "timeline"])
def test_no_two_labels_overlap(demo_fig, panel):
    labels = demo_fig._holocart_labels[panel]
    words = " ".join(t.get_text() for t in labels)
    for phase in ("forward", "spin", "arc", "square_east", "stop"):
        assert phase in words
    boxes = _boxes(demo_fig, labels)
    assert not _overlapping(boxes)
    area = demo_fig._holocart_axes[panel].get_window_extent(demo_fig.canvas.get_renderer())
    for text, bb in boxes:   # and none leaves its panel
        assert area.x0 - 1 <= bb.x0 and bb.x1 <= area.x1 + 1 and area.y0 - 1 <= bb.y0 and bb.y1 <= area.y1 + 1, text


def test_phases_that_begin_at_the_same_place_share_one_label(demo_fig):
    # the demo's stop begins where the square began (it is a closed square)
    texts = [t.get_text() for t in demo_fig._holocart_labels["trajectory"]]
    assert "square_east / stop" in texts


def test_every_time_panel_has_one_quantity_in_one_unit(demo_fig):
    ax = demo_fig._holocart_axes
    assert {k: ax[k].get_ylabel() for k in ("wheels", "linear", "angular", "odometry", "bus")} == {
        "wheels": "wheel speed (rad/s)", "linear": "linear error (m/s)", "angular": "angular error (rad/s)",
        "odometry": "odometry error (m)", "bus": "bus load (%)"}
    assert [l.get_label() for l in ax["linear"].get_lines() if not l.get_label().startswith("_")] == ["vx", "vy"]
    assert [l.get_label() for l in ax["angular"].get_lines() if not l.get_label().startswith("_")] == ["wz"]
    assert ax["bus"].get_xlabel() == "t (s)"
    shared = ax["timeline"].get_shared_x_axes()
    assert all(shared.joined(ax["timeline"], ax[k]) for k in ("wheels", "linear", "angular", "odometry", "bus"))


def test_measured_wheel_speeds_are_drawn_on_top_and_named_in_the_legend(demo_fig):
    wheels = demo_fig._holocart_axes["wheels"]
    lines = {l.get_label(): l for l in wheels.get_lines()}
    for name in ("front_left", "front_right", "rear_left", "rear_right"):
        sp, me = lines[f"{name} setpoint"], lines[f"{name} measured"]
        assert me.get_zorder() > sp.get_zorder()
        assert me.get_linestyle() == "-" and (me.get_alpha() or 1.0) == 1.0
        assert sp.get_linewidth() > me.get_linewidth()   # the setpoint shows around the measured line
    legend = [t.get_text() for t in wheels.get_legend().get_texts()]
    assert "measured (driver feedback)" in legend and "setpoint" in legend and "rear_right" in legend


def test_events_and_faults_are_marked_on_every_time_panel(silent_fig):
    ax = silent_fig._holocart_axes
    for k in ("timeline", "wheels", "linear", "angular", "odometry", "bus"):
        marks = [l for l in ax[k].get_lines() if list(l.get_xdata()) == [2.0, 2.0] and l.get_color() == EVENT_COLOUR]
        assert len(marks) == 1, k
        assert any(p.get_facecolor()[0] > 0.8 and p.get_facecolor()[1] < 0.3 for p in ax[k].patches), k  # FAULT band
    texts = [t.get_text() for t in silent_fig._holocart_labels["timeline"]]
    assert "driver_silent rear_left" in texts
    assert any(t.strip().startswith("FAULT at 2.05") for t in texts)
    assert "controller FAULT" in [t.get_text() for t in ax["wheels"].get_legend().get_texts()]


def test_a_silent_wheel_says_why_its_line_stops(silent_fig):
    wheels = silent_fig._holocart_axes["wheels"]
    notes = [t.get_text() for t in silent_fig._holocart_labels["wheels"]]
    assert notes == ["rear_left: no feedback from 2 s"]
    line = next(l for l in wheels.get_lines() if l.get_label() == "rear_left measured")
    t, y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
    assert np.isnan(y[t > 2.0]).all() and np.isfinite(y[t < 2.0]).all()   # not a flat 10 rad/s
    other = next(l for l in wheels.get_lines() if l.get_label() == "front_left measured")
    assert np.isfinite(np.asarray(other.get_ydata())).all()


@pytest.mark.parametrize("robot, overrides", [("mecanum4", ()), ("mecanum4_odrive", ()), ("mecanum4_dji", ()),
                                              ("mecanum4_cia402", ("wheels.1.node_id=20",))])
def test_the_report_finds_the_feedback_frames_in_the_robots_own_protocol(robot, overrides):
    # frame_loss drops every feedback frame of wheel 1 (named by `frames:`, not by id) at 3.2 s:
    # only that wheel's line stops, whatever protocol and node ids carry it (ODrive numbers its
    # axes from 0; a CANopen node id beyond holocart.dbc's DriverFeedback_1..8)
    import matplotlib.pyplot as plt

    fig = _figure(robot, "frame_loss", overrides, duration_s=3.4)
    try:
        name = load_robot(ROOT / "configs" / f"{robot}.yaml", overrides).wheels[1].name
        assert [t.get_text() for t in fig._holocart_labels["wheels"]] == [f"{name}: no feedback from 3.2 s"]
    finally:
        plt.close(fig)


def test_matplotlib_is_imported_only_to_draw():
    code = ("import sys, holocart.sim.cli.main, holocart.sim.cli.run, holocart.sim.bench.report, "
            "holocart.sim.bench.bench; holocart.sim.cli.main.build_parser(); print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
