# Four Mecanum wheels in the X configuration (rollers at 45 deg), the reference robot.
# Every section and field is shown with its default where one exists; units are in the names.
# Body frame is REP-103: x forward, y left, angles counter-clockwise positive.
name: mecanum4
description: 4-wheel X-Mecanum cart, 100 mm wheels, 12 kg, controller at 1 kHz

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
  - {name: front_left,  position_m: [0.20, 0.17],  rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45, inverted: false, node_id: 1}
  - {name: front_right, position_m: [0.20, -0.17], rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: 45,  inverted: true,  node_id: 2}
  - {name: rear_left,   position_m: [-0.20, 0.17], rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: 45,  inverted: false, node_id: 3}
  - {name: rear_right,  position_m: [-0.20, -0.17],rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45, inverted: true,  node_id: 4}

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
  protocol: holocart            # the drivers' wire: holocart (bus/holocart.dbc) or odrive (ODrive CAN Simple)
  loop_rate_hz: 1000            # at 500 Hz the demo drifts 0.9 mm from the fine-step reference
  velocity_kp_nm_s_per_rad: 0.5 
  velocity_ki_nm_per_rad: 5.0
  speed_filter_hz: 150          # first-order filter on the windowed encoder speed
  speed_window_s: 0.006         # speed = counts over the last 6 ms (whole ticks, at least 1) / that time
  watchdog_timeout_s: 0.1       # no setpoint for this long: ramp to zero and disable (holocart)
  stop_ramp_rad_s2: 200.0       # braking ramp of every controlled stop
  # stop_mode: per fault class; ramp: brake along the stop ramp, then torque off (stop category
  # 1); coast: torque off at once (category 0). A class left out takes the protocol's default,
  # shown here for holocart; with drivers.protocol odrive every class coasts, as ODrive disarms.
  #   estop: ramp                 # the e-stop
  #   command: ramp               # a setpoint out of range, another node sending this driver's ids
  #   watchdog: ramp              # no setpoint for watchdog_timeout_s (then DISABLED, not FAULT)
  #   loop: ramp                  # the driver's own loop stalled longer than its encoder can bridge
  #   hardware: coast             # over-current, encoder loss: always coast (no control left)
  # max_speed_rad_s: omitted -> controller.max_wheel_speed_rad_s; faster commands latch a range fault
  overcurrent_time_s: 1.0       # current held at the limit this long latches over-current
  encoder_loss_time_s: 0.2      # driven hard with no count change this long latches encoder loss
  feedback_rate_hz: 500
  heartbeat_rate_hz: 10
  auto_enable: false            # true: close the loop on the first setpoint
  odrive:                       # drivers.protocol odrive only (see configs/mecanum4_odrive.yaml)
    firmware: "0.6"             # "0.6" (ODrive Pro, S1, Micro: the 0.6.10 DBC) or "0.5" (ODrive v3.x)
    heartbeat_ms: 100           # cyclic messages, <axis>.config.can.*_msg_rate_ms (0 = off)
    encoder_ms: 10
    iq_ms: 0
    torques_ms: 0
    error_ms: 0
    temperature_ms: 0
    bus_voltage_ms: 0
    watchdog_timeout_s: 0.0     # 0 = off (ODrive's default); > 0: every frame to the node feeds it
    startup_closed_loop: false  # startup_closed_loop_control
    unit: motor_turns           # what Input_Vel / Pos_Estimate count: motor_turns or wheel_turns
    serial_base: 0x3A0000000000 # serial number = serial_base + node id (address discovery)
    calibration_s: 2.0          # how long a requested calibration runs
    vel_ramp_rate: 1.0          # VEL_RAMP input mode, turns/s^2 (ODrive's default)
    hw_version: [4, 4, 58]      # what Get_Version reports (ODrive Pro, 58 V)
    estop_ramp: true            # the controller's e-stop: brake along stop_ramp_rad_s2, then Estop
    arm_timeout_s: 1.0          # ENABLE: how long an axis may take to report CLOSED_LOOP_CONTROL

bus:
  interface: virtual            # any python-can interface: virtual, socketcan, pcan, slcan, ...
  channel: holocart             # e.g. vcan0 / can0 for socketcan
  bitrate: 1000000
  options: {}                   # extra keyword arguments for can.Bus(...)
  # host_id_base: omitted -> the protocol's default: 0 (holocart.dbc's ids), 0x4C0 for odrive
  protocol:
    setpoints: packed           # packed: 2 wheels per frame; per_wheel: one frame per driver
    command_rate_hz: 50         # twist stream rate of `holocart twist` (and in the bus budget)

plant:
  friction_mu: 0.8
  rolling_resistance_m: 0.0005  # eta of thesis eq. 3.14, a length
  bearing_friction_nm: 0.002
  step_s: 0.001                 # <= the driver period; over the demo 0.30 mm from a 0.125 ms step (0.5 ms: 0.13)
  friction_iterations: 4
  load_transfer: false
  encoder_noise_counts: 0.0
  initial_pose: [0.0, 0.0, 0.0]  # [x_m, y_m, heading_deg] in the world frame
  arena:
    size_m: [12.0, 12.0]        # walls around the origin; null for an open floor
    obstacles: []
    patches: []
