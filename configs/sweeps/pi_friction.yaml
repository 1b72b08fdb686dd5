# Where does tracking break down? The drivers' velocity PI gains against the floor's friction on
# mecanum4, through forward / strafe / spin / diagonal motions (scenarios/tracking.yaml): a run
# passes when every phase tracks its twist within 0.05 once settled.
#   holocart sweep configs/sweeps/pi_friction.yaml            (126 runs)
#   holocart sweep configs/sweeps/pi_friction.yaml --dry-run  (what it would run)
name: pi_friction
description: drivers' velocity PI gains x floor friction on mecanum4 (tracking scenario)
robots: [../mecanum4.yaml]          # paths are relative to this file; globs allowed
scenarios: [scenarios/tracking.yaml]
axes:                               # any --set path; the first two make the pass/fail map
  drivers.velocity_kp_nm_s_per_rad: {from: 0.01, to: 20, steps: 7, scale: log}
  plant.friction_mu: [0.1, 0.15, 0.2, 0.3, 0.5, 0.8]
  drivers.velocity_ki_nm_per_rad: [0.0, 5.0, 50.0]
seeds: [0]                          # the scenario has no random faults: one seed is enough
figure: worst.twist_error           # sweep.png draws it over each axis
