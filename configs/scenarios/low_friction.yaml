# The floor turns slippery (mu 0.05) during a hard strafe: wheels slip, the robot cannot follow
# and odometry (from wheel encoders) drifts from the truth. The expectations describe what a
# healthy system does: no fault, and the odometry error stays bounded by what slip can cause.
name: low_friction
description: slippery floor from 1 s to 2 s during a strafe
phases:
  - {name: strafe, for_s: 3.0, twist: [0.0, 0.8, 0.0]}
  - {name: stop, for_s: 1.0}
events:
  - {at_s: 1.0, do: friction, friction_mu: 0.05, for_s: 1.0}
expect:
  - {name: slip is not a fault, controller_state: ACTIVE}
  - {name: odometry drift bounded, max_odometry_error_m: 0.5}
