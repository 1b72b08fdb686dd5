# A third node sends in-range setpoints with the controller's own id (0x010, WheelSetpoints_0) at
# 100 Hz while the robot drives. No bus delivers a node's own frames back to it, so the controller
# knows another node uses its id: it latches FAULT (id clash) and sends DriverCommand QUICK_STOP,
# so the drivers brake to a stop and ignore every setpoint after it, the spoofer's included.
name: spoofed_setpoints
description: 10 rad/s setpoints for wheels 0 and 1 with the controller's ids, from another node at 100 Hz for 1.5 s from 2 s
phases:
  - {name: drive, for_s: 4.5, twist: [0.4, 0.0, 0.0]}
events:
  # the setpoint frames of wheels 0 and 1 at 10 rad/s: holocart's WheelSetpoints_0 (0x010,
  # speed_0 = speed_1 = raw 5000 = 0x1388, torques 0: "8813000088130000"); on ODrive the
  # Set_Input_Vel of both axes
  - {at_s: 2.0, do: inject, setpoint_rad_s: 10.0, wheels: [0, 1], period_s: 0.01, for_s: 1.5}
expect:
  - {name: the clash latches at once, at_s: 2.01, controller_state: FAULT}
  - {name: every wheel stops and stays stopped under the spoofed stream, wheels_stopped_within_ms: 600, after: 0}
  - {name: still latched after the spoofer stops, controller_state: FAULT}
