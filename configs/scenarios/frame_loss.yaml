# A noisy bus: 20 % of the setpoint frames of wheels 0-2 are lost for 2 s (the drivers hold the
# last setpoint and the watchdog never fires), then every feedback frame of wheel 1 is lost for
# 0.2 s, which is longer than the feedback timeout: the controller latches FAULT. Frames are named
# by what they carry, in the robot's drivers protocol: on holocart's packed wire wheels 0-2 are
# WheelSetpoints_0 and _1 (every wheel of a 4-wheel robot), wheel 1's feedback DriverFeedback_2;
# on ODrive, Set_Input_Vel and Get_Encoder_Estimates of those axes.
name: frame_loss
description: random setpoint loss (tolerated), then a feedback blackout (fault)
phases:
  - {name: lossy, for_s: 3.0, twist: [0.4, 0.2, 0.3]}
  - {name: blackout, for_s: 1.5, twist: [0.4, 0.2, 0.3]}
events:
  - {at_s: 0.5, do: drop, frames: [setpoint], wheels: [0, 1, 2], probability: 0.2, for_s: 2.0}
  - {at_s: 3.2, do: drop, frames: [feedback], wheels: [1], for_s: 0.2}
expect:
  - {name: tracks through the loss, max_twist_error: 0.05, phase: lossy, settle_s: 0.8}
  - {name: still active before the blackout, at_s: 3.1, controller_state: ACTIVE}
  - {name: blackout latches FAULT, controller_state: FAULT}
