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
