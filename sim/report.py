"""report.png for a run: trajectory, wheel speeds, tracking error, bus load (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def draw(tel: dict, phases: list[dict], wheel_names: list[str], path: Path, title: str,
         odom_truth: tuple[np.ndarray, np.ndarray]) -> None:
    """Write a 2×2 figure: trajectory (truth and odometry), wheel speeds (setpoint vs measured),
    tracking error per axis, bus load over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = tel["t"]
    fig, ax = plt.subplots(2, 2, figsize=(13, 9), constrained_layout=True)
    fig.suptitle(title)

    a = ax[0, 0]
    tx, ty = odom_truth
    a.plot(tx, ty, label="ground truth", lw=2)
    a.plot(tel["odom_x"], tel["odom_y"], "--", label="odometry", lw=1.2)
    for r in phases:
        k = int(np.searchsorted(t, r["start_s"]))
        if k < len(t):
            a.annotate(r["phase"], (tx[k], ty[k]), fontsize=7, alpha=0.7)
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m)")
    a.set_title("trajectory (odometry frame)")
    a.legend(loc="best", fontsize=8)
    a.grid(alpha=0.3)

    a = ax[0, 1]
    sp, meas = tel["setpoints"], tel["measured_wheel_speeds"]
    for i, name in enumerate(wheel_names):
        line, = a.plot(t, sp[:, i], lw=1.0, label=f"{name} setpoint")
        a.plot(t, meas[:, i], ":", color=line.get_color(), lw=1.0)
    a.set_xlabel("t (s)")
    a.set_ylabel("wheel speed (rad/s)")
    a.set_title("wheel speeds: setpoint (solid) vs driver-measured (dotted)")
    a.legend(loc="best", fontsize=7, ncol=2)
    a.grid(alpha=0.3)

    a = ax[1, 0]
    a.plot(t, tel["cmd_vx"] - tel["true_vx"], lw=0.8, label="vx error (m/s)")
    a.plot(t, tel["cmd_vy"] - tel["true_vy"], lw=0.8, label="vy error (m/s)")
    a.plot(t, tel["cmd_wz"] - tel["true_wz"], lw=0.8, label="wz error (rad/s)")
    a.plot(t, tel["odometry_error_m"], lw=1.2, label="odometry error (m)")
    for r in phases:
        a.axvline(r["start_s"], color="k", alpha=0.1)
    a.set_xlabel("t (s)")
    a.set_title("tracking: controller command − ground truth (body frame)")
    a.legend(loc="best", fontsize=8)
    a.grid(alpha=0.3)

    a = ax[1, 1]
    a.plot(t, tel["bus_load_pct"], lw=1.0)
    a.set_xlabel("t (s)")
    a.set_ylabel("bus load (%)")
    a.set_ylim(0, max(100.0, float(np.nanmax(tel["bus_load_pct"])) * 1.1 if len(t) else 100.0))
    a.set_title("bus load (100 ms window)")
    a.grid(alpha=0.3)

    fig.savefig(path, dpi=90)
    plt.close(fig)
