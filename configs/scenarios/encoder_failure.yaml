# An encoder dies while the robot accelerates: the driver sees no counts while driving hard,
# latches encoder loss, and reports it; the controller latches FAULT (driver error).
# `wheel: front_left` is a role on robots without a wheel of that name (kiwi3: left, hex6: w1).
name: encoder_failure
description: front_left encoder dead from 1 s, then a hard acceleration
phases:
  - {name: cruise, for_s: 1.0, twist: [0.2, 0.0, 0.0]}
  - {name: accelerate, for_s: 3.0, twist: [1.0, 0.0, 0.0]}
events:
  - {at_s: 1.0, do: encoder_dead, wheel: front_left}
expect:
  - {name: driver error latches the controller, controller_state: FAULT}
