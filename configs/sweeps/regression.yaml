# The regression matrix: every shipped scenario (and the built-in demo) on every shipped robot,
# with 5 seeds (the seed drives every random fault: frame loss, noise). Every run must pass.
#   holocart sweep configs/sweeps/regression.yaml   (exit 0 only when all runs pass)
name: regression
description: every shipped scenario x every shipped robot x 5 seeds
robots: ["../*.yaml"]
scenarios: ["../scenarios/*.yaml", demo]
seeds: {from: 0, count: 5}
figure: worst.odometry_error_m
