"""CANopen's predefined connection set (CiA 301): which COB-IDs a node id and the network services take.

Shared by the CiA 402 profile (firmware/profiles/cia402), the id map (bus/idmap.py) and the bus
budget of `holocart check`: one place that says NMT is 0x000, SYNC 0x080, EMCY 0x080 + id, TIME
0x100, TPDO n 0x080 + n·0x100 + id, RPDO n 0x100 + n·0x100 + id, SDO 0x580 / 0x600 + id,
heartbeat 0x700 + id, LSS 0x7E4 / 0x7E5.
"""

from __future__ import annotations

__all__ = ["NMT", "SYNC", "TIME", "LSS", "EMCY_BASE", "SDO_TX_BASE", "SDO_RX_BASE", "HEARTBEAT_BASE",
           "tpdo_cob", "rpdo_cob", "node_ids_of"]

NMT = 0x000
SYNC = 0x080
TIME = 0x100
LSS = (0x7E4, 0x7E5)
EMCY_BASE = 0x080
SDO_TX_BASE = 0x580          # server -> client (the drive answers)
SDO_RX_BASE = 0x600          # client -> server (the master asks)
HEARTBEAT_BASE = 0x700


def tpdo_cob(n: int, node: int) -> int:
    """The default COB-ID of TPDO n (1..4) of `node`: 0x180, 0x280, 0x380, 0x480 + id."""
    return 0x080 + 0x100 * n + node


def rpdo_cob(n: int, node: int) -> int:
    """The default COB-ID of RPDO n (1..4) of `node`: 0x200, 0x300, 0x400, 0x500 + id."""
    return 0x100 + 0x100 * n + node


def node_ids_of(node: int) -> dict[str, int]:
    """Every predefined COB-ID of one node, by service."""
    out = {"EMCY": EMCY_BASE + node}
    for n in range(1, 5):
        out[f"TPDO{n}"] = tpdo_cob(n, node)
        out[f"RPDO{n}"] = rpdo_cob(n, node)
    out["SDO tx"] = SDO_TX_BASE + node
    out["SDO rx"] = SDO_RX_BASE + node
    out["heartbeat"] = HEARTBEAT_BASE + node
    return out
