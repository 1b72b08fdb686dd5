# Four Mecanum wheels with 30 deg rollers (the thesis allows 30-60 deg): stronger along x,
# weaker sideways than 45 deg rollers. `holocart check` shows the asymmetry.
name: mecanum30
description: 4-wheel X-Mecanum cart with 30 deg rollers
chassis:
  mass_kg: 14.0
  footprint_m: [[0.28, 0.22], [-0.28, 0.22], [-0.28, -0.22], [0.28, -0.22]]
wheels:
  - {name: front_left,  position_m: [0.22, 0.18],  radius_m: 0.05, roller_angle_deg: -30, node_id: 1}
  - {name: front_right, position_m: [0.22, -0.18], radius_m: 0.05, roller_angle_deg: 30,  node_id: 2, inverted: true}
  - {name: rear_left,   position_m: [-0.22, 0.18], radius_m: 0.05, roller_angle_deg: 30,  node_id: 3}
  - {name: rear_right,  position_m: [-0.22, -0.18],radius_m: 0.05, roller_angle_deg: -30, node_id: 4, inverted: true}
controller:
  max_linear_speed_m_s: 0.8
drivers:
  loop_rate_hz: 1000            # the driver loop, and how often the plant is read (500 Hz: 1.5 mm off over the demo)
  # Sideways the 30 deg rollers need 11.5 rad/s of wheel per m/s (45 deg: 20), so each wheel's
  # velocity loop carries ~3.5x the chassis inertia of mecanum4's: with mecanum4's kp 0.5 that
  # sideways mode is underdamped (zeta ~0.6 with three wheels driving) and, after a fault, rings
  # back into a second creep. kp 0.6 damps it (driver_silent: at rest 708 ms after the fault
  # instead of 1057 ms); ki stays 5.
  velocity_kp_nm_s_per_rad: 0.6
plant:
  step_s: 0.001                 # <= the driver period; over the demo 0.30 mm from a 0.125 ms step (0.5 ms: 0.13)
