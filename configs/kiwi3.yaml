# Three omni wheels at 120 deg ("kiwi drive"), each rolling tangentially (counter-clockwise).
# N = 3: the Jacobian is square, odometry is exact and there is no slip residual.
name: kiwi3
description: 3 omni wheels at 120 deg, 60 mm wheels, 6 kg
chassis:
  mass_kg: 6.0
  footprint_m: [[0.18, 0.0], [-0.09, 0.156], [-0.09, -0.156]]
motor:
  gear_ratio: 14.0
wheels:
  # at 60 deg, 180 deg and 300 deg around the centre, R = 0.15 m; rolling direction = angle + 90 deg
  - {name: left,  position_m: [0.075, 0.129904],  rolling_direction_deg: 150, radius_m: 0.03, node_id: 1}
  - {name: rear,  position_m: [-0.15, 0.0],       rolling_direction_deg: 270, radius_m: 0.03, node_id: 2}
  - {name: right, position_m: [0.075, -0.129904], rolling_direction_deg: 30,  radius_m: 0.03, node_id: 3}
controller:
  max_wheel_speed_rad_s: 40.0
  max_linear_speed_m_s: 1.0
  max_angular_speed_rad_s: 5.0
drivers:
  loop_rate_hz: 1000            # the driver loop, and how often the plant is read (500 Hz: 0.76 mm off over the demo)
plant:
  step_s: 0.001                 # <= the driver period; over the demo 0.30 mm from a 0.125 ms step (0.5 ms: 0.13)
