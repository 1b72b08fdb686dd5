"""Static bus budget of a robot on CiA 402 drives: what goes on the bus every SYNC period.

Per SYNC period (`drivers.cia402.sync_period_ms`) the master sends SYNC and each node's RPDOs,
each node answers with its TPDOs (the maps the master configures: holocart/firmware/profiles/
cia402/client.py `pdo_layout`); heartbeats of the drives and the master, and holocart's host
frames (twist stream, state, odometry) come on top. Frame lengths as in bus/budget.py (unstuffed
best case, maximum stuffing worst case). The budget also says how short the SYNC period may get
before the bus is full (worst case), which is what decides a CiA 402 robot's control rate.
"""

from __future__ import annotations

import functools
from typing import Any

from holocart.bus import canopen_ids as ids
from holocart.bus.bits import stuffed_bounds
from holocart.bus.budget import WARN_PCT, Budget, BudgetRow
from holocart.bus.hostframes import host_codecs

__all__ = ["cia402_budget"]


def _row(name: str, messages: list[str], cob_ids: list[int], rate: float, source: str, dlc: int,
         bitrate: int) -> BudgetRow:
    best, worst = stuffed_bounds(dlc, extended=False)
    fps = rate * len(messages)
    return BudgetRow(name=name, messages=tuple(messages), ids=tuple(cob_ids), rate_hz=rate, rate_source=source,
                     frames_per_s=fps, dlc=dlc, best_bits=best, worst_bits=worst,
                     best_pct=100.0 * fps * best / bitrate, worst_pct=100.0 * fps * worst / bitrate)


def cia402_budget(cfg: Any) -> Budget:
    from holocart.firmware.profiles.cia402.client import pdo_layout

    c = cfg.drivers.cia402
    bitrate = int(cfg.bus.bitrate)
    sync_hz = 1000.0 / c.sync_period_ms
    src = "drivers.cia402.sync_period_ms"
    plans = pdo_layout(cfg)
    groups: dict[tuple[str, int], list[tuple[str, int]]] = {}
    for p in plans:
        for kind, pdos in (("RPDO", p.rpdos), ("TPDO", p.tpdos)):
            for k, (cob, ents) in enumerate(pdos):
                groups.setdefault((f"{kind}{k + 1}", sum(e[2] for e in ents)), []).append(
                    (f"{kind}{k + 1}_node{p.node_id}", cob))
    rows = [_row("SYNC", ["SYNC"], [ids.SYNC], sync_hz, src, 0, bitrate)]
    for (name, dlc), items in sorted(groups.items(), key=lambda kv: min(i for _n, i in kv[1])):
        rows.append(_row(name, [n for n, _i in items], [i for _n, i in items], sync_hz, src, dlc, bitrate))
    cyclic = list(rows)
    nodes = [p.node_id for p in plans]
    rows.append(_row("Heartbeat", [f"Heartbeat_node{n}" for n in nodes], [ids.HEARTBEAT_BASE + n for n in nodes],
                     1000.0 / c.heartbeat_ms, "drivers.cia402.heartbeat_ms", 1, bitrate))
    if c.master_heartbeat_ms:
        rows.append(_row("MasterHeartbeat", ["Heartbeat_master"], [ids.HEARTBEAT_BASE + c.master_node_id],
                         1000.0 / c.master_heartbeat_ms, "drivers.cia402.master_heartbeat_ms", 1, bitrate))
    for h in host_codecs(cfg.host_id_base):      # the host frames with a rate (HcRate): twist, state, odometry
        source = h.attributes.get("HcRate", "") or ""
        if source:
            rate = float(functools.reduce(getattr, source.split("."), cfg))
            rows.append(_row(h.kind, [h.name], [h.frame_id], rate, source, h.length, bitrate))
    rows.sort(key=lambda r: min(r.ids))
    best_bps = sum(r.frames_per_s * r.best_bits for r in rows)
    worst_bps = sum(r.frames_per_s * r.worst_bits for r in rows)
    best_pct, worst_pct = 100.0 * best_bps / bitrate, 100.0 * worst_bps / bitrate
    # one SYNC period's frames, and the shortest period the bus carries (the rest at their rates)
    per_best = sum(len(r.messages) * r.best_bits for r in cyclic)
    per_worst = sum(len(r.messages) * r.worst_bits for r in cyclic)
    other = worst_bps - sum(r.frames_per_s * r.worst_bits for r in cyclic)
    notes = [f"per SYNC period ({c.sync_period_ms:g} ms): {sum(len(r.messages) for r in cyclic)} frames, "
             f"{per_best}..{per_worst} bits = {1e6 * per_best / bitrate:.0f}..{1e6 * per_worst / bitrate:.0f} µs "
             f"of the bus"]
    for pct in (100.0, WARN_PCT):
        room = bitrate * pct / 100.0 - other
        if room > 0:
            t_ms = 1000.0 * per_worst / room
            notes.append(f"shortest SYNC period at {pct:.0f} % worst-case load: {t_ms:.2f} ms "
                         f"({1000.0 / t_ms:.0f} Hz)")
    warning = None
    if worst_pct > WARN_PCT:
        warning = (f"worst-case bus load {worst_pct:.1f} % exceeds {WARN_PCT:.0f} % at {bitrate} bit/s: "
                   "lengthen drivers.cia402.sync_period_ms")
    return Budget(bitrate=bitrate, setpoints="cia402 PDOs", rows=tuple(rows),
                  frames_per_s=sum(r.frames_per_s for r in rows), best_bits_per_s=best_bps,
                  worst_bits_per_s=worst_bps, best_pct=best_pct, worst_pct=worst_pct, warning=warning,
                  events=("EStop", "ControllerCommand", "NMT", "SDO", "EMCY"), notes=tuple(notes))
