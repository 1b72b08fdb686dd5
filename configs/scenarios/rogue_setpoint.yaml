# One out-of-range setpoint from a rogue node reaches every wheel while driving at 0.8 m/s. The
# drivers latch "command out of range" and brake along their stop ramp (drivers.stop_mode.command:
# ramp): the robot stops within centimetres instead of coasting for metres; the controller sees
# the driver errors and latches FAULT.
name: rogue_setpoint
description: a 40 rad/s setpoint frame to every packed group at 2 s while driving at 0.8 m/s
phases:
  - {name: drive, for_s: 4.0, twist: [0.8, 0.0, 0.0]}
events:
  # WheelSetpoints_0 / _1 (0x010 / 0x011): speed 40 rad/s (raw 20000 = 0x4E20) on both slots
  - {at_s: 2.0, do: inject, frame_id: 0x010, data: "204e0000204e0000"}
  - {at_s: 2.0, do: inject, frame_id: 0x011, data: "204e0000204e0000"}
expect:
  - {name: the controller latches the driver errors, at_s: 2.1, controller_state: FAULT}
  - {name: every wheel stops under control, wheels_stopped_within_ms: 600, after: 0}
  # at 2 s the robot is at x = 1.44 m (0.4 s ramp to 0.8 m/s, then 1.6 s at speed); braking
  # from 0.8 m/s along the drivers' ramp covers about 0.06 m (coasting: over 4 m)
  - {name: stops within a few centimetres, pose: [1.50, 0.0, 0.0], tolerance_m: 0.08}
