# One driver stops talking (its board hangs and its power stage is off): the controller sees no
# feedback for longer than controller.feedback_timeout_s, latches FAULT and commands every wheel
# zero; the other drivers brake the robot to rest. `wheel: rear_left` is a role on robots without
# a wheel of that name: the wheel whose contact point lies furthest rear-left (kiwi3: rear, hex6: w2).
name: driver_silent
description: rear_left driver hangs at 2 s while driving forward
phases:
  - {name: drive, for_s: 4.0, twist: [0.5, 0.0, 0.0]}
events:
  - {at_s: 2.0, do: driver_silent, wheel: rear_left}
expect:
  - {name: fault within the feedback timeout, at_s: 2.06, controller_state: FAULT}
  - {name: robot at rest, wheels_stopped_within_ms: 1000, after: 0, stop_tolerance_rad_s: 0.1}
