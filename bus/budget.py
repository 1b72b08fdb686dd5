"""Static bus budget of a robot config: frame rates times exact frame lengths, from the DBC.

Which frames a robot sends, and how often, is read from the DBC's attributes (see the comment at
the top of bus/holocart.dbc): ``HcRate`` names the config field holding a message's rate in Hz
(event frames have none and are not budgeted), ``HcIndex`` says how many instances the robot
sends (one, one per wheel node id, or one per wheel pair), and ``HcProtocol`` ties the setpoint
frames to ``bus.protocol.setpoints``. For every message kind the best case is the unstuffed frame
length and the worst case the maximum-stuffing bound for its DLC (``bus.bits.stuffed_bounds``).

``firmware.config.load_robot`` rejects configs whose worst case exceeds 100 %; above
:data:`WARN_PCT` the budget carries a warning (``holocart check`` prints it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from holocart.bus.bits import stuffed_bounds

#: worst-case load above which a budget warns (the design limit of the reference robot)
WARN_PCT = 70.0


@dataclass(frozen=True)
class BudgetRow:
    """One message kind (e.g. all DriverFeedback_<n> frames the robot sends)."""

    name: str                   # message kind, e.g. 'DriverFeedback'
    messages: tuple[str, ...]   # the DBC messages sent, e.g. ('DriverFeedback_1', ...)
    ids: tuple[int, ...]
    rate_hz: float              # per message
    rate_source: str            # config field the rate comes from
    frames_per_s: float         # all messages of the kind together
    dlc: int
    best_bits: int              # per frame: unstuffed
    worst_bits: int             # per frame: maximum stuffing
    best_pct: float             # share of the bus, best case
    worst_pct: float            # share of the bus, worst case


@dataclass(frozen=True)
class Budget:
    """Bus load of a config at its bitrate, per message kind and in total."""

    bitrate: int
    setpoints: str
    rows: tuple[BudgetRow, ...]
    frames_per_s: float
    best_bits_per_s: float
    worst_bits_per_s: float
    best_pct: float
    worst_pct: float
    warning: str | None
    events: tuple[str, ...]     # event-driven message kinds, not in the budget
    notes: tuple[str, ...] = ()  # what else the protocol's budget says (CiA 402: per SYNC period)

    def row(self, name: str) -> BudgetRow:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)


def _config_value(cfg: Any, path: str) -> float:
    obj = cfg
    for part in path.split("."):
        obj = getattr(obj, part)
    return float(obj)


def static_budget(cfg: Any, proto: Any = None) -> Budget:
    """The static bus budget of a RobotConfig (rates from the config, frames from the DBC; with
    `drivers.protocol` odrive, the host frames from holocart.dbc and the axes' frames from
    ODrive's DBC, see _odrive_rows; a robot on CiA 402 drives: bus/canopen_budget.py)."""
    if proto is None and cfg.drivers.protocol == "cia402":
        from holocart.bus.canopen_budget import cia402_budget

        return cia402_budget(cfg)
    odrive = proto is None and getattr(cfg.drivers, "protocol", "holocart") == "odrive"
    dji = proto is None and getattr(cfg.drivers, "protocol", "holocart") == "dji"
    if proto is None:
        from holocart.bus.hostframes import holocart_protocol, host_protocol

        base = cfg.host_id_base
        proto = host_protocol(base) if odrive or dji else holocart_protocol(base)
    rows, events = _dbc_rows(cfg, proto)
    if odrive:
        more, ev = _odrive_rows(cfg)
        rows += more
        events += ev
    if dji:
        rows += _dji_rows(cfg)
    return _budget(cfg, rows, events)


def _row(name: str, codecs: list, rate: float, source: str, bitrate: int) -> BudgetRow:
    dlcs = {c.length for c in codecs}
    if len(dlcs) != 1:
        raise ValueError(f"messages of kind {name} differ in DLC")
    dlc = dlcs.pop()
    best, worst = stuffed_bounds(dlc, extended=any(c.is_extended_id for c in codecs))
    fps = rate * len(codecs)
    return BudgetRow(name=name, messages=tuple(c.name for c in codecs), ids=tuple(c.frame_id for c in codecs),
                     rate_hz=rate, rate_source=source, frames_per_s=fps, dlc=dlc, best_bits=best, worst_bits=worst,
                     best_pct=100.0 * fps * best / bitrate, worst_pct=100.0 * fps * worst / bitrate)


def _dbc_rows(cfg: Any, proto: Any) -> tuple[list[BudgetRow], list[str]]:
    """Rows of the frames a holocart.dbc-style protocol budgets through its Hc* attributes."""
    node_ids = {w.node_id for w in cfg.wheels}
    n_wheels = len(cfg.wheels)
    setpoints = cfg.bus.protocol.setpoints
    bitrate = int(cfg.bus.bitrate)
    kinds: dict[str, list] = {}
    events: list[str] = []
    for c in proto:
        a = c.attributes
        if a.get("HcProtocol", "any") not in ("any", setpoints):
            continue
        index = a.get("HcIndex", "none")
        if index == "node" and c.index not in node_ids:
            continue
        if index == "wheel_group" and not (c.index is not None and 2 * c.index < n_wheels):
            continue
        source = a.get("HcRate", "") or ""
        if not source:
            if c.kind not in events:
                events.append(c.kind)
            continue
        kinds.setdefault(c.kind, []).append((c, source))
    rows = []
    for kind, items in kinds.items():
        sources = {s for _, s in items}
        if len(sources) != 1:
            raise ValueError(f"DBC: messages of kind {kind} differ in HcRate or DLC")
        source = sources.pop()
        rows.append(_row(kind, [c for c, _ in items], _config_value(cfg, source), source, bitrate))
    return rows, events


#: the commands an ODrive client sends on events only (not budgeted)
_ODRIVE_EVENTS = ("Estop", "Set_Axis_State", "Set_Controller_Mode", "Clear_Errors")


def _odrive_rows(cfg: Any) -> tuple[list[BudgetRow], list[str]]:
    """The axes' frames: one Set_Input_Vel per axis per controller tick, and every cyclic message
    the axes send (drivers.odrive.*_ms, 0 = off)."""
    from holocart.bus import cansimple

    o = cfg.drivers.odrive
    bitrate = int(cfg.bus.bitrate)
    per_node = [cansimple.node_codecs(o.firmware, w.node_id) for w in cfg.wheels]
    rows = [_row("Set_Input_Vel", [c["Set_Input_Vel"] for c in per_node], float(cfg.controller.loop_rate_hz),
                 "controller.loop_rate_hz", bitrate)]
    for cmd, field in cansimple.CYCLIC[o.firmware].items():
        ms = getattr(o, field)
        if ms > 0 and cmd in per_node[0]:
            rows.append(_row(cmd, [c[cmd] for c in per_node], 1000.0 / ms, f"drivers.odrive.{field}", bitrate))
    return rows, list(_ODRIVE_EVENTS)


def _dji_rows(cfg: Any) -> list[BudgetRow]:
    """DJI ESCs: the controller's command frames (0x200, and 0x1FF for ESC ids 5-8) every tick,
    every ESC's feedback at drivers.dji.feedback_hz."""
    from holocart.bus import djiesc

    esc = cfg.drivers.dji.esc
    bitrate = int(cfg.bus.bitrate)
    ids = sorted(w.node_id for w in cfg.wheels)
    cmds = sorted({djiesc.command_codec(esc, i).frame_id: djiesc.command_codec(esc, i) for i in ids}.items())
    return [_row("Command", [c for _, c in cmds], float(cfg.controller.loop_rate_hz), "controller.loop_rate_hz",
                 bitrate),
            _row("Feedback", [djiesc.feedback_codec(esc, i) for i in ids], float(cfg.drivers.dji.feedback_hz),
                 "drivers.dji.feedback_hz", bitrate)]


def fitting_rate_hz(budget: Budget, source: str, pct: float) -> float:
    """The highest rate of the rows set by `source` (e.g. controller.loop_rate_hz) that keeps the
    worst-case load at or below `pct` with every other row as it is (0: nothing fits)."""
    scaled = sum(r.frames_per_s / r.rate_hz * r.worst_bits for r in budget.rows if r.rate_source == source
                 and r.rate_hz > 0)
    fixed = sum(r.frames_per_s * r.worst_bits for r in budget.rows if r.rate_source != source)
    if scaled <= 0:
        return 0.0
    return max(0.0, (pct / 100.0 * budget.bitrate - fixed) / scaled)


def _budget(cfg: Any, rows: list[BudgetRow], events: list[str]) -> Budget:
    odrive = getattr(cfg.drivers, "protocol", "holocart") == "odrive"
    dji = getattr(cfg.drivers, "protocol", "holocart") == "dji"
    setpoints = ("Set_Input_Vel per axis" if odrive else "DJI currents (0x200/0x1FF) per tick" if dji
                 else cfg.bus.protocol.setpoints)
    bitrate = int(cfg.bus.bitrate)
    rows.sort(key=lambda r: min(r.ids))
    best_bps = sum(r.frames_per_s * r.best_bits for r in rows)
    worst_bps = sum(r.frames_per_s * r.worst_bits for r in rows)
    best_pct = 100.0 * best_bps / bitrate
    worst_pct = 100.0 * worst_bps / bitrate
    warning = None
    if worst_pct > WARN_PCT:
        warning = (f"worst-case bus load {worst_pct:.1f} % exceeds {WARN_PCT:.0f} % at {bitrate} bit/s: "
                   f"little headroom for retransmissions and events; lower loop or feedback rates"
                   + (", or use packed setpoints" if setpoints == "per_wheel" else ""))
    b = Budget(bitrate=bitrate, setpoints=setpoints, rows=tuple(rows),
               frames_per_s=sum(r.frames_per_s for r in rows), best_bits_per_s=best_bps,
               worst_bits_per_s=worst_bps, best_pct=best_pct, worst_pct=worst_pct,
               warning=warning, events=tuple(events))
    if warning and odrive:
        b = dataclasses.replace(b, warning=f"worst-case bus load {worst_pct:.1f} % exceeds {WARN_PCT:.0f} % at "
                                           f"{bitrate} bit/s: {odrive_advice(b, WARN_PCT)}")
    return b


def odrive_advice(b: Budget, pct: float) -> str:
    """What controller rate fits an ODrive bus at `pct` worst-case load."""
    fit = fitting_rate_hz(b, "controller.loop_rate_hz", pct)
    if fit >= 1:
        return f"controller.loop_rate_hz <= {int(fit)} Hz fits {pct:.0f} % (one Set_Input_Vel per axis per tick)"
    return "the cyclic messages alone exceed it: lengthen drivers.odrive.*_ms or raise bus.bitrate"



def format_budget(budget: Budget) -> str:
    """The budget as a text table (``holocart check`` prints it)."""
    head = ("message", "frames", "rate Hz", "frames/s", "DLC", "bits best..worst", "load best..worst %")
    lines = []
    for r in budget.rows:
        lines.append((r.name, str(len(r.messages)), f"{r.rate_hz:g}", f"{r.frames_per_s:g}", str(r.dlc),
                      f"{r.best_bits}..{r.worst_bits}", f"{r.best_pct:.2f}..{r.worst_pct:.2f}"))
    total = ("total", str(sum(len(r.messages) for r in budget.rows)), "", f"{budget.frames_per_s:g}", "",
             "", f"{budget.best_pct:.2f}..{budget.worst_pct:.2f}")
    widths = [max(len(x[i]) for x in [head, total, *lines]) for i in range(len(head))]

    def fmt(row):
        cells = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:])]
        return "  ".join(cells).rstrip()

    out = [f"bus budget at {budget.bitrate} bit/s, setpoints {budget.setpoints}:", fmt(head),
           "  ".join("-" * w for w in widths)]
    out += [fmt(x) for x in lines]
    out.append(fmt(total))
    if budget.events:
        out.append(f"event frames (not budgeted): {', '.join(budget.events)}")
    out += list(budget.notes)
    if budget.warning:
        out.append(f"warning: {budget.warning}")
    return "\n".join(out)
