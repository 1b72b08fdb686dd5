# The motions a holonomic robot makes, each from rest, for the tracking sweep (pi_friction.yaml):
# forward, a pure strafe (the one that needs the most traction on Mecanum rollers), a spin in
# place and a diagonal. Run alone: holocart run configs/mecanum4.yaml --scenario configs/sweeps/scenarios/tracking.yaml
name: tracking
description: forward, strafe, spin and a diagonal, each from rest
phases:
  - {name: forward, for_s: 1.0, twist: [0.6, 0.0, 0.0]}
  - {name: strafe, for_s: 1.0, twist: [0.0, 0.5, 0.0]}
  - {name: spin, for_s: 1.0, twist: [0.0, 0.0, 2.0]}
  - {name: diagonal, for_s: 1.0, twist: [0.4, -0.4, 0.0]}
expect:
  - {name: tracks every phase, max_twist_error: 0.05, settle_s: 0.5}
