# Late feedback: every driver's feedback arrives 5 ms late for 2 s (a congested gateway). That is
# inside the feedback timeout, so the controller keeps driving; odometry lags but stays close.
# `frames: [feedback]` is every wheel's feedback frame in the robot's drivers protocol
# (holocart: DriverFeedback_<node>; odrive: Get_Encoder_Estimates of each axis).
name: bus_delay
description: 5 ms feedback delay while driving an arc
phases:
  - {name: arc, for_s: 4.0, twist: [0.5, 0.0, 0.5]}
events:
  - {at_s: 1.0, do: delay, frames: [feedback], delay_s: 0.005, for_s: 2.0}
expect:
  - {name: no fault, controller_state: ACTIVE}
  - {name: tracks the arc, max_twist_error: 0.05, settle_s: 0.8}
  - {name: odometry close, max_odometry_error_m: 0.05}
