# One driver reboots (brown-out): it comes back DISABLED with its encoder count at zero. The
# controller sees a driver it had enabled report DISABLED, latches FAULT and stops the robot;
# odometry does not jump.
name: driver_reset
description: front_right driver reboots at 2 s while spinning
phases:
  - {name: spin, for_s: 4.0, twist: [0.0, 0.0, 1.5]}
events:
  - {at_s: 2.0, do: driver_reset, wheel: front_right}
expect:
  - {name: fault right after the reboot, at_s: 2.1, controller_state: FAULT}
  - {name: robot at rest, wheels_stopped_within_ms: 1000, after: 0}
  - {name: odometry does not jump, max_odometry_error_m: 0.05}
