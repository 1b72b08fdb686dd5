"""Who claims which CAN ids on a robot's bus: the host frames, the drivers' protocol, reserved ranges.

A robot's bus carries holocart's host frames (at `bus.host_id_base`, bus/hostframes.py) and the
frames of its drivers' protocol: holocart.dbc's driver frames for the configured node ids, or
one 32-id block per ODrive node (every frame in a block is addressed to that axis and feeds its
watchdog), plus ranges a protocol reserves (ODrive's broadcast node 0x3F, 0x7E0..0x7FF, used by
address discovery). Two claims on one id is a collision: loading the config refuses it in one
line, `holocart check` prints the whole map.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from holocart.bus import cansimple
from holocart.bus.hostframes import HOST_FRAMES, host_codecs

__all__ = ["Claim", "Collision", "IdMap", "id_map", "format_id_map"]


@dataclass(frozen=True)
class Claim:
    owner: str                  # "host", "drivers" or "reserved"
    lo: int
    hi: int                     # inclusive
    what: str
    loc: tuple | None = None    # the config field that puts it there

    def span(self) -> str:
        return f"0x{self.lo:03X}" if self.lo == self.hi else f"0x{self.lo:03X}..0x{self.hi:03X}"


@dataclass(frozen=True)
class Collision:
    a: Claim
    b: Claim
    loc: tuple
    text: str


@dataclass(frozen=True)
class IdMap:
    protocol: str
    host_base: int
    claims: tuple[Claim, ...]
    collisions: tuple[Collision, ...]


def _cia402_claims(cfg: Any) -> list[Claim]:
    """CANopen's network services and, per configured node, its predefined COB-IDs (bus/canopen_ids.py)."""
    from holocart.bus import canopen_ids as co

    c = cfg.drivers.cia402
    out = [Claim("reserved", co.NMT, co.NMT, "CANopen NMT"), Claim("reserved", co.SYNC, co.SYNC, "CANopen SYNC"),
           Claim("reserved", co.TIME, co.TIME, "CANopen TIME"),
           Claim("reserved", co.LSS[0], co.LSS[1], "CANopen LSS"),
           Claim("drivers", co.HEARTBEAT_BASE + c.master_node_id, co.HEARTBEAT_BASE + c.master_node_id,
                 f"CANopen heartbeat of the master (node {c.master_node_id})", ("drivers", "cia402", "master_node_id"))]
    seen: set[int] = set()
    for i, w in enumerate(cfg.wheels):
        if w.node_id in seen:
            continue
        seen.add(w.node_id)
        for service, cob in co.node_ids_of(w.node_id).items():
            out.append(Claim("drivers", cob, cob, f"CANopen {service} of node {w.node_id} ({w.name})",
                             ("wheels", i, "node_id")))
    return out


def _driver_claims(cfg: Any) -> list[Claim]:
    out: list[Claim] = []
    if cfg.drivers.protocol == "cia402":
        return _cia402_claims(cfg)
    if cfg.drivers.protocol == "odrive":
        for i, w in enumerate(cfg.wheels):
            lo, hi = cansimple.block(w.node_id)
            out.append(Claim("drivers", lo, hi, f"ODrive node {w.node_id} ({w.name})", ("wheels", i, "node_id")))
        lo, hi = cansimple.block(cansimple.BROADCAST_NODE)
        out.append(Claim("reserved", lo, hi, "ODrive broadcast node 0x3F (address discovery)"))
        return out
    if cfg.drivers.protocol == "dji":
        from holocart.bus import djiesc

        esc = cfg.drivers.dji.esc
        cmds: dict[int, str] = {}
        for i, w in enumerate(cfg.wheels):
            c = djiesc.command_codec(esc, w.node_id)
            cmds[c.frame_id] = c.name
            f = djiesc.feedback_codec(esc, w.node_id)
            out.append(Claim("drivers", f.frame_id, f.frame_id, f"DJI {f.name} (ESC {w.node_id}, {w.name})",
                             ("wheels", i, "node_id")))
        for fid, name in cmds.items():
            out.append(Claim("drivers", fid, fid, f"DJI {name} (currents)", ("drivers", "protocol")))
        return out
    from holocart.bus.codec import protocol

    p = protocol()
    n = len(cfg.wheels)
    for i, w in enumerate(cfg.wheels):
        for kind in ("DriverFeedback", "DriverHeartbeat") + (("WheelSetpoint",) if cfg.bus.protocol.setpoints
                                                              == "per_wheel" else ()):
            c = p.node(kind, w.node_id)
            out.append(Claim("drivers", c.frame_id, c.frame_id, c.name, ("wheels", i, "node_id")))
    if cfg.bus.protocol.setpoints == "packed":
        for c in p.kind("WheelSetpoints"):
            if c.index is not None and 2 * c.index < n:
                out.append(Claim("drivers", c.frame_id, c.frame_id, c.name, ("bus", "protocol", "setpoints")))
    c = p["DriverCommand"]
    out.append(Claim("drivers", c.frame_id, c.frame_id, c.name, ("drivers", "protocol")))
    return out


def id_map(cfg: Any) -> IdMap:
    """Every claim of this robot and every collision among them."""
    base = cfg.host_id_base
    host_loc = ("bus", "host_id_base") if cfg.bus.host_id_base is not None else None
    host = [Claim("host", c.frame_id, c.frame_id, f"host frame {c.name}", host_loc) for c in host_codecs(base)]
    others = _driver_claims(cfg)
    collisions = []
    for h in host:
        for d in others:
            if d.lo <= h.lo <= d.hi:
                where = f"{d.what} {d.span()}" if d.owner != "drivers" or d.lo != d.hi else d.what
                verb = "lies in" if d.lo != d.hi else "has the id of"
                base_txt = f"bus.host_id_base 0x{base:03X}" + ("" if cfg.bus.host_id_base is not None else
                                                               f", {cfg.drivers.protocol}'s default")
                text = (f"{h.what} at 0x{h.lo:03X} ({base_txt}) {verb} {where}: move the host frames "
                        "with bus.host_id_base" + (" or use another node id" if d.loc and d.loc[0] == "wheels" else ""))
                loc = h.loc if h.loc is not None else (d.loc or ("bus", "host_id_base"))
                collisions.append(Collision(h, d, loc, text))
    claims = tuple(sorted(host + others, key=lambda c: (c.lo, c.hi)))
    return IdMap(cfg.drivers.protocol, base, claims, tuple(collisions))


def format_id_map(m: IdMap) -> str:
    """The id map as text (`holocart check` prints it)."""
    lines = [f"CAN ids ({m.protocol} drivers, host frames at base 0x{m.host_base:03X}):"]
    width = max(len(c.span()) for c in m.claims)
    for c in m.claims:
        lines.append(f"  {c.span():<{width}}  {c.owner:<8} {c.what}")
    if m.collisions:
        lines += [f"collision: {c.text}" for c in m.collisions]
    else:
        lines.append(f"no id collisions ({len(HOST_FRAMES)} host frames, {sum(c.owner == 'drivers' for c in m.claims)} "
                     "driver claims, reserved ranges kept free)")
    return "\n".join(lines)
