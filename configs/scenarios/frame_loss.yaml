# A noisy bus: 20 % of setpoint frames are lost for 2 s (the drivers hold the last setpoint and
# the watchdog never fires), then every frame of driver 2's feedback is lost for 0.2 s, which is
# longer than the feedback timeout: the controller latches FAULT.
name: frame_loss
description: random setpoint loss (tolerated), then a feedback blackout (fault)
phases:
  - {name: lossy, for_s: 3.0, twist: [0.4, 0.2, 0.3]}
  - {name: blackout, for_s: 1.5, twist: [0.4, 0.2, 0.3]}
events:
  - {at_s: 0.5, do: drop, ids: [0x010, 0x011], probability: 0.2, for_s: 2.0}
  - {at_s: 3.2, do: drop, ids: [0x082], for_s: 0.2}
expect:
  - {name: tracks through the loss, max_twist_error: 0.05, phase: lossy, settle_s: 0.8}
  - {name: still active before the blackout, at_s: 3.1, controller_state: ACTIVE}
  - {name: blackout latches FAULT, controller_state: FAULT}
