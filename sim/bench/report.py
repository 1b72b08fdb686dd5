"""report.png for a run: what happened, on one page (matplotlib, headless, imported only here).

Left, the trajectory (truth and odometry) with where each phase began and where each event
happened. Right, time panels on one shared time axis, each in one unit: a timeline (phases, the
scenario's events, the controller's state), wheel speeds (setpoint and what the controller heard
from the drivers), linear and angular tracking error, odometry error, bus load. Labels are placed
so that none overlaps another (measured with the renderer), and the same events and faults are
marked on every time panel.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: colour of each controller state on the timeline (names from the DBC's ControllerState)
STATE_COLOURS = {"ACTIVE": "#4caf50", "INACTIVE": "#9e9e9e", "FAULT": "#e53935"}
EVENT_COLOUR = "#8e24aa"
FAULT_COLOUR = "#e53935"


def event_label(ev, wheel_names: list[str], slot: int | None) -> str:
    """Short text for a scenario event: what it did, to what."""
    d = ev.do
    if slot is not None:
        return f"{d} {wheel_names[slot]}"
    if d in ("drop", "duplicate", "corrupt", "bus_off", "delay"):
        ids = ",".join(f"0x{i:03X}" for i in ev.ids) if ev.ids else "all ids"
        extra = f" {ev.delay_s * 1000:g} ms" if d == "delay" else (
            f" {ev.probability:.0%}" if ev.probability < 1.0 else "")
        return f"{d}{extra} {ids}"
    if d == "friction":
        return f"friction μ={ev.friction_mu:g}"
    return d


def events_for_report(scenario, cfg, slots: list | None) -> list[dict]:
    """The scenario's events as the report draws them: time, end (or None), kind, label, wheel,
    and `mute`: the slots whose feedback the event stops (a silent driver; every feedback frame
    of a wheel, in the robot's drivers protocol, dropped), for which the controller only holds
    the last value."""
    from holocart.firmware.profiles import driver_client
    from holocart.sim.bench.scenario import fault_ids

    names = [w.name for w in cfg.wheels]
    slots = slots or [None] * len(scenario.events)
    client = driver_client(cfg)
    feedback = [set(client.frame_ids(cfg, "feedback", k)) for k in range(len(cfg.wheels))]
    out = []
    for e, s in zip(scenario.events, slots):
        mute = []
        if e.do == "driver_silent" and s is not None:
            mute = [s]
        elif e.do in ("drop", "bus_off") and e.probability >= 1.0:
            ids = fault_ids(e, cfg)
            mute = [k for k, f in enumerate(feedback) if f and (ids is None or f <= ids)]
        out.append({"t": e.at_s, "end": None if e.for_s is None else e.at_s + e.for_s, "do": e.do,
                    "label": event_label(e, names, s), "slot": s, "mute": mute})
    return out


def state_spans(t: np.ndarray, state: np.ndarray, names: dict[int, str]) -> list[tuple[float, float, str]]:
    """(start, end, state name) for each run of one controller state."""
    if not len(t):
        return []
    change = np.nonzero(np.diff(state) != 0)[0] + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(t)]])
    return [(float(t[a]), float(t[b - 1]) if b == len(t) else float(t[b]),
             names.get(int(state[a]), str(int(state[a])))) for a, b in zip(starts, ends)]


# --- label placement ------------------------------------------------------------------------------

def _overlaps(bb, placed, pad: float = 1.0) -> bool:
    return any(bb.x0 < p.x1 + pad and bb.x1 > p.x0 - pad and bb.y0 < p.y1 + pad and bb.y1 > p.y0 - pad
               for p in placed)


def _place(text, candidates, renderer, placed: list, inside=None) -> None:
    """Move `text` to the first candidate position (a callable taking the text) whose bounding box
    overlaps nothing placed so far (and stays inside `inside`, a display bbox), or to the one
    overlapping least; then record its box."""
    best: Any = candidates[0]
    best_score: int | None = None
    for c in candidates:
        c(text)
        bb = text.get_window_extent(renderer)
        out = inside is not None and (bb.x0 < inside.x0 - 1 or bb.x1 > inside.x1 + 1
                                      or bb.y0 < inside.y0 - 1 or bb.y1 > inside.y1 + 1)
        if not out and not _overlaps(bb, placed):
            placed.append(bb)
            return
        score = sum(1 for p in placed if _overlaps(bb, [p])) + (10 if out else 0)
        if best_score is None or score < best_score:
            best, best_score = c, score
    best(text)
    placed.append(text.get_window_extent(renderer))


def _offsets(radius_pt: float = 9.0):
    """Candidate (offset in points, ha, va) around an anchor: right, above, left, below,
    diagonals, then farther out; the text grows away from the anchor."""
    dirs = [(1, 0.3), (0, 1), (-1, 0.3), (0, -1), (1, 1), (-1, 1), (-1, -1), (1, -1)]
    out = []
    for k in (1, 2, 3.2):
        for dx, dy in dirs:
            ha = "left" if dx > 0 else "right" if dx < 0 else "center"
            va = "bottom" if dy > 0.5 else "top" if dy < -0.5 else "center"
            out.append(((dx * radius_pt * k, dy * radius_pt * k), ha, va))
    return out


def _at(offset, ha, va):
    """A placement candidate for an annotation: its offset and alignment."""
    def apply(text):
        text.set_position(offset)
        text.set_ha(ha)
        text.set_va(va)
    return apply


def _group_by_place(points: list[tuple[float, float]], names: list[str], tol: float) -> list[tuple[tuple, str]]:
    """Labels of points that (nearly) coincide are joined: "spin / arc" instead of two on top."""
    groups: list[tuple[tuple, list[str]]] = []
    for p, n in zip(points, names):
        for g in groups:
            if np.hypot(g[0][0] - p[0], g[0][1] - p[1]) <= tol:
                g[1].append(n)
                break
        else:
            groups.append((p, [n]))
    return [(p, " / ".join(ns)) for p, ns in groups]


# --- the figure -----------------------------------------------------------------------------------

def figure(tel: dict, phases: list[dict], wheel_names: list[str], title: str,
           odom_truth: tuple[np.ndarray, np.ndarray], events: list[dict] | None = None,
           state_names: dict[int, str] | None = None):
    """Build the report figure (a matplotlib Figure; draw() saves it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.transforms as mtransforms
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    events = events or []
    state_names = state_names or {}
    t = tel["t"]
    fig: Any = plt.figure(figsize=(16, 12.5), layout="constrained")
    fig.suptitle(title)
    gs = fig.add_gridspec(6, 2, width_ratios=[1.0, 1.45], height_ratios=[0.9, 1.6, 1.1, 1.1, 1.0, 0.9])
    traj = fig.add_subplot(gs[:, 0])
    line = fig.add_subplot(gs[0, 1])
    wheels = fig.add_subplot(gs[1, 1], sharex=line)
    lin = fig.add_subplot(gs[2, 1], sharex=line)
    ang = fig.add_subplot(gs[3, 1], sharex=line)
    odo = fig.add_subplot(gs[4, 1], sharex=line)
    bus = fig.add_subplot(gs[5, 1], sharex=line)
    time_axes = [line, wheels, lin, ang, odo, bus]
    fig._holocart_axes = {"trajectory": traj, "timeline": line, "wheels": wheels, "linear": lin,
                          "angular": ang, "odometry": odo, "bus": bus}

    spans = state_spans(t, tel["state"], state_names) if "state" in tel else []
    faults = [(a, b) for a, b, s in spans if s == "FAULT"]

    # every time panel: phase boundaries, events (a line at the start, a band while it lasts), FAULT
    for a in time_axes:
        for r in phases[1:]:
            a.axvline(r["start_s"], color="k", alpha=0.12, lw=0.8, zorder=0)
        for ev in events:
            a.axvline(ev["t"], color=EVENT_COLOUR, alpha=0.7, lw=1.0, ls="--", zorder=1)
            if ev["end"] is not None:
                a.axvspan(ev["t"], min(ev["end"], t[-1] if len(t) else ev["end"]), color=EVENT_COLOUR,
                          alpha=0.06, lw=0, zorder=0)
        for a0, a1 in faults:
            a.axvspan(a0, a1, color=FAULT_COLOUR, alpha=0.07, lw=0, zorder=0)
        a.grid(alpha=0.3)
    for a in time_axes[:-1]:
        a.tick_params(labelbottom=False)
    bus.set_xlabel("t (s)")
    if len(t):
        line.set_xlim(float(t[0]), float(t[-1]))

    # timeline: phases, events, controller state (rows 2, 1, 0)
    line.set_ylim(-0.6, 2.7)
    line.set_yticks([0, 1, 2], ["controller", "events", "phases"])
    line.tick_params(axis="y", length=0)
    line.grid(False)
    line.set_title("timeline: phases, scenario events, controller state", fontsize=10)
    for k, r in enumerate(phases):
        line.barh(2, r["end_s"] - r["start_s"], left=r["start_s"], height=0.55,
                  color=("#bbdefb" if k % 2 == 0 else "#e3f2fd"), edgecolor="#90caf9", lw=0.6)
    for ev in events:
        if ev["end"] is not None:
            line.barh(1, ev["end"] - ev["t"], left=ev["t"], height=0.35, color=EVENT_COLOUR, alpha=0.35, lw=0)
        line.plot([ev["t"]], [1], marker="v", color=EVENT_COLOUR, ms=7, ls="none")
    for a0, a1, s in spans:
        line.barh(0, max(a1 - a0, 1e-9), left=a0, height=0.5, color=STATE_COLOURS.get(s, "#607d8b"), alpha=0.8, lw=0)

    # wheel speeds: the setpoint wide and pale underneath, the measured speed thin on top
    sp, meas = tel["setpoints"], np.array(tel["measured_wheel_speeds"], dtype=float, copy=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    cut = []   # (slot, time): feedback stopped there (the controller only holds the last value)
    for ev in events:
        for slot in ev.get("mute", ()):
            if len(t):
                sel = (t > ev["t"]) & (t < (ev["end"] if ev["end"] is not None else np.inf))
                meas[sel, slot] = np.nan
                cut.append((slot, ev["t"]))
    for i, name in enumerate(wheel_names):
        c = colours[i % len(colours)]
        wheels.plot(t, sp[:, i], color=c, lw=3.2, alpha=0.35, solid_capstyle="butt", zorder=2,
                    label=f"{name} setpoint")
        wheels.plot(t, meas[:, i], color=c, lw=1.0, zorder=3, label=f"{name} measured")
    wheels.set_ylabel("wheel speed (rad/s)")
    wheels.set_title("wheel speeds: setpoint (wide, pale) and measured by the drivers (thin, on top)", fontsize=10)
    handles: list[Any] = [Line2D([], [], color=colours[i % len(colours)], lw=2, label=n)
                          for i, n in enumerate(wheel_names)]
    handles += [Line2D([], [], color="0.4", lw=3.2, alpha=0.35, label="setpoint"),
                Line2D([], [], color="0.2", lw=1.0, label="measured (driver feedback)")]
    if events:
        handles.append(Line2D([], [], color=EVENT_COLOUR, lw=1.0, ls="--", label="scenario event"))
    if faults:
        handles.append(Patch(color=FAULT_COLOUR, alpha=0.2, label="controller FAULT"))
    wheels.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)

    # tracking error, one unit per panel (body frame)
    lin.plot(t, tel["cmd_vx"] - tel["true_vx"], lw=0.9, label="vx")
    lin.plot(t, tel["cmd_vy"] - tel["true_vy"], lw=0.9, label="vy")
    lin.set_ylabel("linear error (m/s)")
    lin.set_title("tracking: controller command − ground truth, body frame", fontsize=10)
    lin.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    ang.plot(t, tel["cmd_wz"] - tel["true_wz"], lw=0.9, color="C2", label="wz")
    ang.set_ylabel("angular error (rad/s)")
    ang.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    err = np.asarray(tel["odometry_error_m"], dtype=float)
    odo.plot(t, err, lw=0.5, alpha=0.45, color="C3", label="odometry − truth")
    if len(t) > 2:  # the raw error saws at the feedback rate; its envelope is what one reads
        dt = float(np.median(np.diff(t)))
        w = max(1, int(round(0.05 / dt))) if dt > 0 else 1
        n = (len(err) + w - 1) // w
        padded = np.concatenate([err, np.full(n * w - len(err), np.nan)]).reshape(n, w)
        env = np.nanmax(padded, axis=1)
        tc = t[np.minimum(np.arange(n) * w + w // 2, len(t) - 1)]
        odo.plot(tc, env, lw=1.4, color="C3", label="max over 50 ms")
    odo.set_ylabel("odometry error (m)")
    odo.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    bus.plot(t, tel["bus_load_pct"], lw=1.0, color="C4", label="100 ms window")
    bus.set_ylabel("bus load (%)")
    bus.set_ylim(0, max(100.0, float(np.nanmax(tel["bus_load_pct"])) * 1.1 if len(t) else 100.0))
    bus.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)

    # trajectory
    tx, ty = odom_truth
    traj.plot(tx, ty, label="ground truth", lw=2, color="C0")
    traj.plot(tel["odom_x"], tel["odom_y"], "--", label="odometry", lw=1.2, color="C1")
    if len(t):
        traj.plot([tx[0]], [ty[0]], "o", color="k", ms=6, label="start")
        traj.plot([tx[-1]], [ty[-1]], "s", color="k", ms=6, mfc="none", label="end")
    starts, names = [], []
    for r in phases:
        k = int(np.searchsorted(t, r["start_s"]))
        if k < len(t):
            starts.append((float(tx[k]), float(ty[k])))
            names.append(r["phase"])
    for p in starts:
        traj.plot([p[0]], [p[1]], ".", color="0.3", ms=5, zorder=3)
    ev_at = []
    for ev in events:
        k = int(np.searchsorted(t, ev["t"]))
        if k < len(t):
            ev_at.append(((float(tx[k]), float(ty[k])), ev["label"]))
            traj.plot([tx[k]], [ty[k]], "x", color=EVENT_COLOUR, ms=8, mew=2, zorder=4)
    traj.set_aspect("equal", adjustable="datalim")
    traj.set_xlabel("x (m)")
    traj.set_ylabel("y (m)")
    traj.set_title("trajectory (odometry frame): where each phase began, × events", fontsize=10)
    traj.legend(loc="lower right", fontsize=8)
    traj.grid(alpha=0.3)

    # lay out once, freeze it, then place every label against what the renderer measures
    fig.canvas.draw()
    fig.set_layout_engine("none")
    renderer: Any = fig.canvas.get_renderer()
    labels = fig._holocart_labels = {"trajectory": [], "timeline": [], "wheels": []}

    legend: Any = traj.get_legend()
    placed: list = [legend.get_window_extent(renderer)]
    marks = list(starts) + [p for p, _ in ev_at] + ([(float(tx[0]), float(ty[0])), (float(tx[-1]), float(ty[-1]))]
                                                   if len(t) else [])
    for mx, my in marks:   # markers are obstacles too: 12 px squares around each
        X, Y = traj.transData.transform((mx, my))
        placed.append(mtransforms.Bbox.from_extents(X - 6, Y - 6, X + 6, Y + 6))
    extent = np.ptp(np.concatenate([tx, tel["odom_x"]])) if len(t) else 1.0
    extent = max(extent, np.ptp(np.concatenate([ty, tel["odom_y"]])) if len(t) else 1.0, 1e-3)
    items = [(p, n, "0.15") for p, n in _group_by_place(starts, names, 0.02 * extent)]
    items += [(p, n, EVENT_COLOUR) for p, n in ev_at]
    txt: Any
    for pos, label, colour in items:
        txt = traj.annotate(label, pos, xytext=(0, 0), textcoords="offset points", fontsize=7.5, color=colour,
                            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75))
        cands = [_at(*c) for c in _offsets()]
        _place(txt, cands, renderer, placed, inside=traj.get_window_extent(renderer))
        labels["trajectory"].append(txt)

    # timeline labels: phase names in their bar (or staggered above/below it), events, states
    placed = []
    inside = line.get_window_extent(renderer)
    for r in phases:
        mid = 0.5 * (r["start_s"] + r["end_s"])
        txt = line.text(mid, 2, r["phase"], ha="center", va="center", fontsize=7.5)
        cands = [lambda tt, y=y: tt.set_position((mid, y)) for y in (2.0, 2.42, 1.58)]
        _place(txt, cands, renderer, placed, inside)
        labels["timeline"].append(txt)
    for ev in events:
        txt = line.text(ev["t"], 1, ev["label"], ha="left", va="center", fontsize=7.5, color=EVENT_COLOUR)
        cands = [lambda tt, y=y, ha=ha: (tt.set_position((ev["t"], y)), tt.set_ha(ha),
                                         tt.set_transform(line.transData + mtransforms.ScaledTranslation(
                                             (6 if ha == "left" else -6) / 72, 0, fig.dpi_scale_trans)))
                 for y in (1.0, 1.3, 0.7) for ha in ("left", "right")]
        _place(txt, cands, renderer, placed, inside)
        labels["timeline"].append(txt)
    total = float(t[-1] - t[0]) if len(t) > 1 else 1.0
    for a0, a1, s in spans:
        if s != "FAULT" and a1 - a0 < 0.03 * total:   # a blink (INACTIVE until the first ENABLE)
            continue
        txt = line.text(a0, 0, f" {s} at {a0:.3f} s" if s == "FAULT" else f" {s}", ha="left", va="center",
                        fontsize=7.5, color="k")
        cands = [lambda tt, y=y: tt.set_position((a0, y)) for y in (0.0, -0.35, 0.35)]
        _place(txt, cands, renderer, placed, inside)
        labels["timeline"].append(txt)

    # wheel panel: where a driver went silent, say that its line stops because its feedback did
    placed = []
    for slot, t0 in cut:
        k = int(np.searchsorted(t, t0))
        y = float(tel["measured_wheel_speeds"][min(k, len(t) - 1), slot])
        wheels.plot([t0], [y], marker="X", color=colours[slot % len(colours)], ms=8, mec="k", zorder=5)
        txt = wheels.annotate(f"{wheel_names[slot]}: no feedback from {t0:g} s", (t0, y), xytext=(8, 6),
                              textcoords="offset points", fontsize=7.5,
                              bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="0.6", alpha=0.9), zorder=6)
        cands = [_at(*c) for c in _offsets(10)]
        _place(txt, cands, renderer, placed, inside=wheels.get_window_extent(renderer))
        labels["wheels"].append(txt)
    return fig


def draw(tel: dict, phases: list[dict], wheel_names: list[str], path: Path, title: str,
         odom_truth: tuple[np.ndarray, np.ndarray], events: list[dict] | None = None,
         state_names: dict[int, str] | None = None) -> None:
    """Write report.png (see `figure`)."""
    import matplotlib.pyplot as plt

    fig = figure(tel, phases, wheel_names, title, odom_truth, events, state_names)
    fig.savefig(path, dpi=90)
    plt.close(fig)
