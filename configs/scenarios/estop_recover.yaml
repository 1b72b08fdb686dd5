# The documented recovery after an e-stop: `holocart reset --enable` sends RESET and ENABLE back
# to back. The drivers still report FAULT (e-stop) in feedback they sent before they saw the
# controller's CLEAR_ERRORS and ENABLE; the controller judges a driver's errors only once it has
# seen it ENABLED again (or after feedback_timeout_s), so the robot comes back and drives on.
name: estop_recover
description: e-stop at 0.5 s, RESET and ENABLE together at 1.5 s, then drive again
phases:
  - {name: drive, for_s: 0.5, twist: [0.4, 0.0, 0.0]}
  - {name: stopped, for_s: 1.0, twist: [0.4, 0.0, 0.0]}
  - {name: again, for_s: 2.0, twist: [0.4, 0.0, 0.0]}
events:
  - {at_s: 0.5, do: estop}
  - {at_s: 1.5, do: reset}
  - {at_s: 1.5, do: enable}
expect:
  - {name: latched, at_s: 1.4, controller_state: FAULT}
  - {name: back and driving, controller_state: ACTIVE}
  - {name: tracks again after the recovery, max_twist_error: 0.05, phase: again, settle_s: 0.6}
