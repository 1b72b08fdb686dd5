# One driver reboots (brown-out): it comes back DISABLED with its encoder count at zero. The
# controller sees a driver it had enabled report DISABLED, latches FAULT and stops the robot;
# odometry does not jump. The rebooted wheel has no torque: the other drivers hold theirs at
# zero. (On a robot with three wheels the two left cannot brake every direction: there the
# chassis coasts along the one its free wheel allows, so the check is on the other wheels.)
# `wheel: front_right` is a role on robots without a wheel of that name: the wheel whose contact
# point lies furthest front-right (kiwi3: right, hex6: w5).
name: driver_reset
description: front_right driver reboots at 2 s while spinning
phases:
  - {name: spin, for_s: 4.0, twist: [0.0, 0.0, 1.5]}
events:
  - {at_s: 2.0, do: driver_reset, wheel: front_right}
expect:
  - {name: fault right after the reboot, at_s: 2.1, controller_state: FAULT}
  - {name: the other drivers hold their wheels at rest, wheels_stopped_within_ms: 1000, after: 0, wheels: others}
  - {name: odometry does not jump, max_odometry_error_m: 0.05}
