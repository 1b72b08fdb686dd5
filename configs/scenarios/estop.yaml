# Emergency stop while driving: the controller latches FAULT at once, every wheel is commanded
# zero, and the robot is at rest shortly after; a reset then brings it back to INACTIVE.
name: estop
description: e-stop at 2 s while driving diagonally, reset at 4 s
phases:
  - {name: drive, for_s: 3.0, twist: [0.6, 0.3, 0.0]}
  - {name: after, for_s: 2.0, twist: [0.6, 0.3, 0.0]}
events:
  - {at_s: 2.0, do: estop}
  - {at_s: 4.0, do: reset}
expect:
  - {name: latched at once, at_s: 2.01, controller_state: FAULT}
  - {name: every wheel stops, wheels_stopped_within_ms: 600, after: 0}
  - {name: still latched before the reset, at_s: 3.9, controller_state: FAULT}
  - {name: reset clears the latch, controller_state: INACTIVE}
