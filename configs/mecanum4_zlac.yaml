# The reference robot (mecanum4.yaml) on two dual-axis CANopen CiA 402 drives in the layout of
# ZLAC8015D-style hub-motor drivers: one node per axle, one state machine per node, the per-axis
# objects (0x60FF, 0x606C, 0x6064, 0x6077) at sub-index 1 (left) and 2 (right).
# Body frame is REP-103: x forward, y left, angles counter-clockwise positive.
name: mecanum4_zlac
description: the reference 4-wheel X-Mecanum cart on two dual-axis CANopen CiA 402 drives (ZLAC8015D-style, node ids 1 and 2)

chassis:
  mass_kg: 12.0
  # yaw_inertia_kgm2: omitted -> 1/2 * M * R^2 with R the largest wheel distance (thesis eq. 3.3)
  footprint_m: [[0.26, 0.22], [-0.26, 0.22], [-0.26, -0.22], [0.26, -0.22]]

motor:                          # shared by every wheel; a wheel's `motor:` overrides single fields
  torque_constant_nm_per_a: 0.0385
  resistance_ohm: 0.6
  supply_voltage_v: 24.0
  current_limit_a: 8.0
  gear_ratio: 19.0
  gear_efficiency: 1.0
  rotor_inertia_kgm2: 1.2e-5    # at the motor shaft; reflected to the wheel by gear_ratio^2
  wheel_inertia_kgm2: 1.0e-3
  encoder_cpr: 4096             # quadrature counts per revolution ...
  encoder_at: motor             # ... of the motor shaft (or: wheel)

# Wheel order is the wheel's slot in the packed setpoint frames.
# rolling_direction_deg: where the contact point moves when the wheel turns positively with locked
# rollers; roller_angle_deg: from the rolling direction to the roller axis (0 = omni, +-45 = Mecanum).
wheels:
  - {name: front_left,  position_m: [0.20, 0.17],  rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45, inverted: false, node_id: 1, channel: 1}
  - {name: front_right, position_m: [0.20, -0.17], rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: 45,  inverted: true,  node_id: 1, channel: 2}
  - {name: rear_left,   position_m: [-0.20, 0.17], rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: 45,  inverted: false, node_id: 2, channel: 1}
  - {name: rear_right,  position_m: [-0.20, -0.17],rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45, inverted: true,  node_id: 2, channel: 2}

controller:
  loop_rate_hz: 1000
  max_wheel_speed_rad_s: 25.0   # twists needing more are scaled as a whole (direction kept)
  max_linear_speed_m_s: 1.0
  max_angular_speed_rad_s: 3.0
  max_linear_accel_m_s2: 2.0
  max_angular_accel_rad_s2: 8.0
  stop_linear_decel_m_s2: 3.0   # deceleration after a command timeout
  stop_angular_decel_rad_s2: 12.0
  command_timeout_s: 0.25
  feedback_timeout_s: 0.05
  feedforward: true             # send model feed-forward torques with the setpoints
  auto_enable: false            # true: go ACTIVE on the first twist without an ENABLE command
  odometry_rate_hz: 100
  state_rate_hz: 10

drivers:
  protocol: cia402              # CANopen CiA 402 drives (README: "CiA 402 drives")
  loop_rate_hz: 1000
  velocity_kp_nm_s_per_rad: 0.5
  velocity_ki_nm_per_rad: 5.0
  speed_filter_hz: 150
  speed_window_s: 0.006
  watchdog_timeout_s: 0.1       # written as RPDO1's event timer (0x1400:5, the RPDO deadline)
  stop_ramp_rad_s2: 200.0
  overcurrent_time_s: 1.0
  encoder_loss_time_s: 0.2
  auto_enable: false
  cia402:
    eds: configs/eds/holocart402_dual.eds   # your drive's own EDS goes here
    mode: cyclic_sync_velocity  # cyclic_sync_velocity (9): a target every SYNC; or profile_velocity (3)
    velocity_units_per_rad_s: 95.493     # 0.1 rpm of the wheel per rad/s
    position_units_per_rad: 651.9        # 4096 counts per wheel turn
    quick_stop_option: 2        # 0x605A: ramp along 0x6085, then SWITCH ON DISABLED
    abort_connection_option: 3  # 0x6007: a lost master heartbeat -> quick stop
    channels_per_node: 2        # left = channel 1 (sub-index 1), right = channel 2
    sync_period_ms: 10          # the master's SYNC and RPDO period
    heartbeat_ms: 100           # the drives' 0x1017
    master_node_id: 127         # the controller's heartbeat is 0x77F
    master_heartbeat_ms: 100
    heartbeat_consumer_ms: 300  # each drive's 0x1016: the master's heartbeat, at most this old

bus:
  interface: virtual            # any python-can interface: virtual, socketcan, pcan, slcan, ...
  channel: holocart             # e.g. vcan0 / can0 for socketcan
  bitrate: 1000000
  options: {}                   # extra keyword arguments for can.Bus(...)
  # host_id_base: omitted -> cia402's default 0x07C: EStop 0x07C, TwistCommand 0x17C, ControllerState 0x37C
  protocol:
    setpoints: packed           # packed: 2 wheels per frame; per_wheel: one frame per driver
    command_rate_hz: 50         # twist stream rate of `holocart twist` (and in the bus budget)

plant:
  friction_mu: 0.8
  rolling_resistance_m: 0.0005  # eta of thesis eq. 3.14, a length
  bearing_friction_nm: 0.002
  step_s: 0.0005
  friction_iterations: 4
  load_transfer: false
  encoder_noise_counts: 0.0
  initial_pose: [0.0, 0.0, 0.0]  # [x_m, y_m, heading_deg] in the world frame
  arena:
    size_m: [12.0, 12.0]        # walls around the origin; null for an open floor
    obstacles: []
    patches: []
