# A 4-wheel X-Mecanum cart driven by ODrive axes over CAN Simple (firmware 0.6: ODrive S1, Pro or
# Micro; one axis per board, node ids 0..3 as the ODrive GUI numbers them). The same chassis as
# mecanum4.yaml; what differs is the drivers' wire and its consequences: a 500 kbit/s bus, the
# controller at 200 Hz (one Set_Input_Vel per axis per tick, as odrive_ros2_control sends them),
# the axes' watchdog on, every fault class coasting (an ODrive disarms on every error).
# `holocart check configs/mecanum4_odrive.yaml` prints the id map and the bus load.
name: mecanum4_odrive
description: 4-wheel X-Mecanum cart on four ODrive S1 axes (CAN Simple 0.6, 500 kbit/s), controller at 200 Hz

chassis:
  mass_kg: 12.0
  footprint_m: [[0.26, 0.22], [-0.26, 0.22], [-0.26, -0.22], [0.26, -0.22]]

motor:                          # a small outrunner behind a 19:1 planetary gearbox
  torque_constant_nm_per_a: 0.0385
  resistance_ohm: 0.6
  supply_voltage_v: 24.0
  current_limit_a: 8.0          # <axis>.config.motor.current_soft_max
  gear_ratio: 19.0
  gear_efficiency: 1.0
  rotor_inertia_kgm2: 1.2e-5
  wheel_inertia_kgm2: 1.0e-3
  encoder_cpr: 16384            # the S1's on-board 14-bit magnetic encoder, at the motor shaft
  encoder_at: motor

wheels:
  - {name: front_left,  position_m: [0.20, 0.17],  rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45, inverted: false, node_id: 0}
  - {name: front_right, position_m: [0.20, -0.17], rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: 45,  inverted: true,  node_id: 1}
  - {name: rear_left,   position_m: [-0.20, 0.17], rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: 45,  inverted: false, node_id: 2}
  - {name: rear_right,  position_m: [-0.20, -0.17],rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45, inverted: true,  node_id: 3}

controller:
  loop_rate_hz: 200             # 4 x 200 Set_Input_Vel/s: what fits a 500 kbit/s bus with room
  max_wheel_speed_rad_s: 25.0
  max_linear_speed_m_s: 1.0
  max_angular_speed_rad_s: 3.0
  max_linear_accel_m_s2: 2.0
  max_angular_accel_rad_s2: 8.0
  stop_linear_decel_m_s2: 3.0
  stop_angular_decel_rad_s2: 12.0
  command_timeout_s: 0.25
  feedback_timeout_s: 0.05      # > the axes' encoder period (drivers.odrive.encoder_ms)
  feedforward: true             # torque feed-forward in Set_Input_Vel.Input_Torque_FF
  auto_enable: false
  odometry_rate_hz: 100
  state_rate_hz: 10

drivers:
  protocol: odrive
  loop_rate_hz: 1000            # the emulated axis' velocity loop (a real ODrive runs 8 kHz)
  velocity_kp_nm_s_per_rad: 0.5 # <axis>.controller.config.vel_gain, at the wheel (Set_Vel_Gains changes it)
  velocity_ki_nm_per_rad: 5.0   # vel_integrator_gain, at the wheel
  speed_filter_hz: 150
  speed_window_s: 0.006
  stop_ramp_rad_s2: 200.0       # the controller's own braking ramp before it sends Estop / IDLE
  # stop_mode: every class coasts (the odrive default): an ODrive disarms to IDLE on any error
  odrive:
    firmware: "0.6"
    heartbeat_ms: 100           # <axis>.config.can.heartbeat_msg_rate_ms
    encoder_ms: 10              # encoder_msg_rate_ms
    iq_ms: 0                    # ros_odrive's odrive_can node needs iq_ms and torques_ms > 0
    torques_ms: 0
    error_ms: 0
    temperature_ms: 0
    bus_voltage_ms: 0
    watchdog_timeout_s: 0.2     # <axis>.config.watchdog_timeout, enable_watchdog: true
    startup_closed_loop: false
    unit: motor_turns           # Input_Vel / Pos_Estimate in motor turns (no mapper scaling)
    serial_base: 0x3A0000000000 # serial number = serial_base + node id (address discovery)
    calibration_s: 2.0
    vel_ramp_rate: 1.0
    hw_version: [5, 2, 0]       # what Get_Version reports
    estop_ramp: true            # the controller brakes the wheels, then sends Estop
    arm_timeout_s: 1.0          # ENABLE: how long an axis may take to report CLOSED_LOOP_CONTROL

bus:
  interface: socketcan          # holocart drivers / controller on a real bus; `holocart run` uses lockstep
  channel: can0
  bitrate: 500000
  options: {}
  # host_id_base: omitted -> 0x4C0, odrive's default (EStop 0x4C0, TwistCommand 0x5C0, ...,
  # OdomTwist 0x7C2: the blocks of node ids 38, 46 and 62)
  protocol:
    setpoints: packed           # (holocart protocol only)
    command_rate_hz: 50

plant:
  friction_mu: 0.8
  rolling_resistance_m: 0.0005
  bearing_friction_nm: 0.002
  step_s: 0.0005
  friction_iterations: 4
  load_transfer: false
  encoder_noise_counts: 0.0
  initial_pose: [0.0, 0.0, 0.0]
  arena:
    size_m: [12.0, 12.0]
    obstacles: []
    patches: []
