# Six omni wheels at 60 deg spacing, rolling tangentially: N > 3, so odometry is a least-squares
# fit and the slip residual shows wheels that disagree. One wheel has a different gearbox.
name: hex6
description: 6 omni wheels at 60 deg, 80 mm wheels, 20 kg
chassis:
  mass_kg: 20.0
  footprint_m: [[0.3, 0.0], [0.15, 0.26], [-0.15, 0.26], [-0.3, 0.0], [-0.15, -0.26], [0.15, -0.26]]
motor:
  current_limit_a: 10.0
wheels:
  - {name: w0, position_m: [0.25, 0.0],        rolling_direction_deg: 90,  radius_m: 0.04, node_id: 1}
  - {name: w1, position_m: [0.125, 0.216506],  rolling_direction_deg: 150, radius_m: 0.04, node_id: 2}
  - {name: w2, position_m: [-0.125, 0.216506], rolling_direction_deg: 210, radius_m: 0.04, node_id: 3}
  - {name: w3, position_m: [-0.25, 0.0],       rolling_direction_deg: 270, radius_m: 0.04, node_id: 4}
  - {name: w4, position_m: [-0.125, -0.216506],rolling_direction_deg: 330, radius_m: 0.04, node_id: 5}
  - {name: w5, position_m: [0.125, -0.216506], rolling_direction_deg: 30,  radius_m: 0.04, node_id: 6,
     motor: {gear_ratio: 20.0}}
controller:
  # six drivers' feedback plus three packed setpoint frames per tick: at 1 kHz the worst case
  # would be 85 % of 1 Mbit/s, so this robot's loop runs at 500 Hz (61 %)
  loop_rate_hz: 500
  max_wheel_speed_rad_s: 30.0
drivers:
  loop_rate_hz: 1000            # the driver loop, and how often the plant is read (500 Hz: 0.71 mm off over the demo)
plant:
  step_s: 0.001                 # <= the driver period; over the demo 0.31 mm from a 0.125 ms step (0.5 ms: 0.13)
