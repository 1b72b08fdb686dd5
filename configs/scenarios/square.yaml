# A field-centric square while the robot spins: the path stays a square in the world frame and
# ends where it started. Run: holocart run configs/mecanum4.yaml --scenario configs/scenarios/square.yaml
name: square
description: field-centric 1 m square while spinning, back to the start
phases:
  - {name: east,  for_s: 2.5, twist: [0.4, 0.0, 0.6], frame: field}
  - {name: north, for_s: 2.5, twist: [0.0, 0.4, 0.6], frame: field}
  - {name: west,  for_s: 2.5, twist: [-0.4, 0.0, 0.6], frame: field}
  - {name: south, for_s: 2.5, twist: [0.0, -0.4, 0.6], frame: field}
  - {name: settle, for_s: 1.0}
expect:
  - {name: back at the start, pose: [0.0, 0.0, 343.8], tolerance_m: 0.05, tolerance_deg: 10}
  - {name: tracks each side, max_twist_error: 0.05, settle_s: 0.5}
  - {name: odometry agrees with the truth, max_odometry_error_m: 0.05}
