# Four omni wheels at the corners, mounted at 45 deg (X-drive): each rolls tangentially.
name: xdrive4
description: 4 omni wheels at the corners, 45 deg mounting, 75 mm wheels, 10 kg
chassis:
  mass_kg: 10.0
  footprint_m: [[0.22, 0.22], [-0.22, 0.22], [-0.22, -0.22], [0.22, -0.22]]
wheels:
  - {name: front_left,  position_m: [0.18, 0.18],   rolling_direction_deg: 135, radius_m: 0.0375, node_id: 1}
  - {name: rear_left,   position_m: [-0.18, 0.18],  rolling_direction_deg: 225, radius_m: 0.0375, node_id: 2}
  - {name: rear_right,  position_m: [-0.18, -0.18], rolling_direction_deg: 315, radius_m: 0.0375, node_id: 3}
  - {name: front_right, position_m: [0.18, -0.18],  rolling_direction_deg: 45,  radius_m: 0.0375, node_id: 4}
controller:
  max_wheel_speed_rad_s: 30.0
drivers:
  loop_rate_hz: 1000            # the driver loop, and how often the plant is read (500 Hz: 0.91 mm off over the demo)
plant:
  step_s: 0.001                 # <= the driver period; over the demo 0.30 mm from a 0.125 ms step (0.5 ms: 0.13)
