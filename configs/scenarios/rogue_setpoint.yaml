# One out-of-range setpoint from a rogue node reaches every wheel while driving at 0.8 m/s. The
# drivers latch "command out of range" and brake along their stop ramp (drivers.stop_mode.command:
# ramp): the robot stops within centimetres instead of coasting for metres; the controller sees
# the driver errors and latches FAULT.
name: rogue_setpoint
description: 40 rad/s setpoint frames for wheels 0-2 at 2 s while driving at 0.8 m/s
phases:
  - {name: drive, for_s: 4.0, twist: [0.8, 0.0, 0.0]}
events:
  # the setpoint frames of wheels 0-2 with 40 rad/s in every wheel slot they carry: on holocart's
  # packed wire WheelSetpoints_0 / _1 (0x010 / 0x011, raw 20000 = 0x4E20 on both slots:
  # "204e0000204e0000"), every wheel of a 4-wheel robot; on ODrive a Set_Input_Vel per axis
  - {at_s: 2.0, do: inject, setpoint_rad_s: 40.0, wheels: [0, 1, 2]}
expect:
  - {name: the controller latches the driver errors, at_s: 2.1, controller_state: FAULT}
  - {name: every wheel stops under control, wheels_stopped_within_ms: 600, after: 0}
  # at 2 s the robot is at x = 1.44 m (0.4 s ramp to 0.8 m/s, then 1.6 s at speed); braking
  # from 0.8 m/s along the drivers' ramp covers about 0.06 m (coasting: over 4 m)
  - {name: stops within a few centimetres, pose: [1.50, 0.0, 0.0], tolerance_m: 0.08}
