"""holocart.dbc's host frames, where a robot config puts them: `bus.host_id_base` + their DBC id.

The host frames are what a host (a user's program, `holocart twist`, the bench) exchanges with the
motion controller: EStop, TwistCommand, ControllerCommand in; ControllerState, OdomPose,
OdomTwist out. Next to a real drive protocol (ODrive's node blocks cover the whole 11-bit id
space) they must move out of the drives' way; the layouts stay holocart.dbc's. Base 0 is
holocart.dbc itself (the same cached Protocol object).
"""

from __future__ import annotations

import functools

from holocart.bus.codec import MessageCodec, Protocol, protocol

__all__ = ["HOST_FRAMES", "host_codecs", "holocart_protocol", "host_protocol"]

#: holocart.dbc's host frames, in id order
HOST_FRAMES = ("EStop", "TwistCommand", "ControllerCommand", "ControllerState", "OdomPose", "OdomTwist")


@functools.lru_cache(maxsize=None)
def host_codecs(base: int = 0) -> tuple[MessageCodec, ...]:
    """The host frames at base + their holocart.dbc id."""
    p = protocol()
    return tuple(p[n] if base == 0 else p[n].moved(p[n].frame_id + base) for n in HOST_FRAMES)


@functools.lru_cache(maxsize=None)
def host_protocol(base: int = 0) -> Protocol:
    """Only the host frames, relocated (what a host tool encodes and decodes)."""
    return Protocol.from_codecs(host_codecs(base))


@functools.lru_cache(maxsize=None)
def holocart_protocol(base: int = 0) -> Protocol:
    """holocart.dbc with its host frames at `base` (base 0: holocart.dbc's own protocol object)."""
    if base == 0:
        return protocol()
    moved = {c.name: c for c in host_codecs(base)}
    return Protocol.from_codecs([moved.get(c.name, c) for c in protocol()])
