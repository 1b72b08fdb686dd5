"""Static bus budget (bus/budget.py) and its use by the config loader."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from holocart.bus.bits import stuffed_bounds
from holocart.bus.budget import WARN_PCT, format_budget, static_budget
from holocart.firmware.config import ConfigError, load_robot

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _variant(tmp_path, base: str, **changes) -> Path:
    """A copy of configs/<base>.yaml with dotted keys changed (e.g. bus.protocol.setpoints)."""
    data = yaml.safe_load((CONFIGS / f"{base}.yaml").read_text())
    for dotted, value in changes.items():
        node = data
        *parents, leaf = dotted.split("__")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    path = tmp_path / f"{base}_variant.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_mecanum4_at_1khz_is_within_70_percent_worst_case():
    cfg = load_robot(CONFIGS / "mecanum4.yaml")
    assert cfg.controller.loop_rate_hz == 1000
    b = static_budget(cfg)
    assert b.worst_pct <= 70.0 and b.warning is None
    # the lead's plan, frame by frame: 2 packed setpoint frames at 1 kHz, 4 feedback at 500 Hz,
    # 2 odometry at 100 Hz, state at 10 Hz, 4 heartbeats (5 bytes) at 10 Hz, twist at 50 Hz
    _, w8 = stuffed_bounds(8)
    _, w5 = stuffed_bounds(5)
    expected_bits = (2 * 1000 + 4 * 500 + 2 * 100 + 10 + 50) * w8 + 4 * 10 * w5
    assert b.worst_bits_per_s == pytest.approx(expected_bits)
    assert b.worst_pct == pytest.approx(100 * expected_bits / 1_000_000)  # 57.93 %
    assert round(b.worst_pct, 2) == 57.93
    assert b.best_pct == pytest.approx(100 * ((2 * 1000 + 4 * 500 + 210 + 50) * 111 + 40 * 87) / 1e6)
    rows = {r.name: r for r in b.rows}
    assert rows["WheelSetpoints"].messages == ("WheelSetpoints_0", "WheelSetpoints_1")
    assert rows["DriverFeedback"].frames_per_s == 2000 and rows["DriverFeedback"].rate_source == "drivers.feedback_rate_hz"
    assert rows["DriverHeartbeat"].dlc == 5 and rows["DriverHeartbeat"].worst_bits == 105
    assert "WheelSetpoint" not in rows  # per-wheel frames belong to the other protocol option
    assert set(b.events) == {"EStop", "ControllerCommand", "DriverCommand"}
    assert sum(r.worst_pct for r in b.rows) == pytest.approx(b.worst_pct)


def test_budget_follows_the_config_rates(tmp_path):
    base = static_budget(load_robot(CONFIGS / "mecanum4.yaml"))
    slow = static_budget(load_robot(_variant(tmp_path, "mecanum4", controller__loop_rate_hz=500)))
    assert slow.row("WheelSetpoints").frames_per_s == 1000
    assert slow.worst_pct == pytest.approx(base.worst_pct - 1000 * 135 / 1e4)
    half = static_budget(load_robot(_variant(tmp_path, "mecanum4", bus__bitrate=2_000_000)))
    assert half.worst_pct == pytest.approx(base.worst_pct / 2)


def test_kiwi3_sends_two_setpoint_frames_and_three_feedbacks():
    b = static_budget(load_robot(CONFIGS / "kiwi3.yaml"))
    assert b.row("WheelSetpoints").messages == ("WheelSetpoints_0", "WheelSetpoints_1")
    assert len(b.row("DriverFeedback").messages) == 3


def test_per_wheel_at_1khz_warns_between_70_and_100(tmp_path):
    cfg = load_robot(_variant(tmp_path, "mecanum4", bus__protocol={"setpoints": "per_wheel"}))
    b = static_budget(cfg)
    assert WARN_PCT < b.worst_pct <= 100.0  # 4000 setpoint frames/s: ~85 %
    assert b.row("WheelSetpoint").frames_per_s == 4000
    assert b.warning and "packed" in b.warning and f"{b.worst_pct:.1f}" in b.warning
    assert "warning:" in format_budget(b)


def test_per_wheel_over_100_percent_is_rejected_in_one_line(tmp_path):
    path = _variant(tmp_path, "hex6", bus__protocol={"setpoints": "per_wheel"}, controller__loop_rate_hz=1000)
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    msg = str(exc.value)
    assert "\n" not in msg and "worst-case load" in msg and "> 100 %" in msg and str(path) in msg
    # and the same robot with packed setpoints loads (with a warning)
    cfg = load_robot(_variant(tmp_path, "hex6", controller__loop_rate_hz=1000))
    assert 70 < static_budget(cfg).worst_pct < 100


def test_format_budget_lists_every_row_and_total():
    b = static_budget(load_robot(CONFIGS / "mecanum4.yaml"))
    text = format_budget(b)
    for r in b.rows:
        assert r.name in text
    assert "57.93" in text and "total" in text and "1000000 bit/s" in text
