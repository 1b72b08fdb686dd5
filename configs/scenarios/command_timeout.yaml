# The twist stream stops (the host crashed): after controller.command_timeout_s the robot
# decelerates at the stop deceleration and every wheel is commanded exactly zero. The controller
# stays ACTIVE: a silent host is not a fault.
name: command_timeout
description: twist stream stops at 2 s while strafing and turning
phases:
  - {name: drive, for_s: 2.0, twist: [0.0, 0.5, 1.0]}
  - {name: silence, for_s: 2.0, stream: false}
events:
  - {at_s: 2.0, do: enable}    # marks the moment the stream stops, for the stop check below
expect:
  - {name: wheels at rest after timeout and deceleration, wheels_stopped_within_ms: 800, after: 0}
  - {name: no fault, controller_state: ACTIVE}
