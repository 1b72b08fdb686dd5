"""What the controller knows of each driver, as its driver client decoded it (protocol-free)."""

from __future__ import annotations

from holocart.firmware.driver.lifecycle import DriverState

__all__ = ["DriverFeedback"]


class DriverFeedback:
    """Per wheel slot: the latest position, speed, current, lifecycle state and error word, when it
    arrived, and how many arrived. Filled by the driver client inside the receive handler.

    Positions are unwrapped (the client undoes its protocol's counter wrap) in the client's unit;
    `rad_per_unit[slot]` turns a difference of two into wheel radians (int counts for holocart, so
    differences are exact; float32 turns for ODrive, differenced in float64). `error` is the
    error word in the client's protocol (0 = none). Where a protocol reports state and errors in
    a slower frame of their own (ODrive's heartbeat), `status_time` is when that frame arrived
    (the client also calls `Supervision.track_status`); otherwise it stays None."""

    __slots__ = ("n", "pos", "rad_per_unit", "speed", "speed_new", "current", "state", "error", "time",
                 "count", "hb_state", "hb_error", "status_time")

    def __init__(self, n: int, rad_per_unit: list[float]):
        self.n = n
        self.pos: list[float] = [0] * n
        self.rad_per_unit = list(rad_per_unit)
        self.speed = [0.0] * n
        self.speed_new = True             # speeds changed since the controller's twist estimate
        self.current = [0.0] * n
        self.state: list[int] = [DriverState.DISABLED] * n
        self.error = [0] * n
        self.time: list[float | None] = [None] * n
        self.count = [0] * n
        self.hb_state: list[int | None] = [None] * n
        self.hb_error = [0] * n
        self.status_time: list[float | None] = [None] * n
