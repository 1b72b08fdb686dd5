# A RoboMaster standard-infantry-like Mecanum chassis: four DJI M3508 P19 motors on C620 ESCs
# (ESC ids 1..4 set with each ESC's button, counter-clockwise from the front right as DJI's
# chassis code numbers them), 152.5 mm Mecanum wheels at ±0.2 m, 17 kg, a 1 Mbit/s bus. The ESCs
# take currents and report their rotors at 1 kHz; the wheel velocity loops run in the controller,
# which sends one 0x200 frame per 1 ms tick. `holocart check configs/mecanum4_dji.yaml` prints
# the bus load (4 feedback + 1 command frame per ms) and the id map; `holocart drivers
# configs/mecanum4_dji.yaml --bus socketcan:vcan0` runs the four emulated ESCs for a chassis
# program of your own.
name: mecanum4_dji
description: RoboMaster-style Mecanum chassis, 4 x M3508 on C620 ESCs (DJI CAN, 1 Mbit/s), velocity loops in the controller at 1 kHz

chassis:
  mass_kg: 17.0                 # a standard infantry's chassis share (the rules cap the robot at 25 kg)
  footprint_m: [[0.28, 0.25], [-0.28, 0.25], [-0.28, -0.25], [0.28, -0.25]]

motor:                          # DJI M3508 P19 behind a C620
  torque_constant_nm_per_a: 0.0156224   # 0.3 N·m/A at the output (DJI's figure) / 3591:187
  resistance_ohm: 0.194         # phase resistance
  # the DC-equivalent supply of the FOC stage: with Kt = Ke it gives the M3508's 482 rpm no-load
  # output speed (the 24 V battery and the FOC's own constants do not fit a one-constant DC model)
  supply_voltage_v: 15.14
  current_limit_a: 20.0         # the C620's ±16384 = ±20 A
  gear_ratio: 19.2032085561     # 3591/187
  gear_efficiency: 0.95
  rotor_inertia_kgm2: 1.2e-5
  wheel_inertia_kgm2: 2.0e-3    # a 152.5 mm Mecanum wheel, ~0.7 kg
  encoder_cpr: 8192             # the rotor angle the ESC reports: 13 bits per rotor turn
  encoder_at: motor

wheels:
  - {name: front_right, position_m: [0.20, -0.20], rolling_direction_deg: 0, radius_m: 0.07625, roller_angle_deg: 45,  inverted: true,  node_id: 1}
  - {name: front_left,  position_m: [0.20, 0.20],  rolling_direction_deg: 0, radius_m: 0.07625, roller_angle_deg: -45, inverted: false, node_id: 2}
  - {name: rear_left,   position_m: [-0.20, 0.20], rolling_direction_deg: 0, radius_m: 0.07625, roller_angle_deg: 45,  inverted: false, node_id: 3}
  - {name: rear_right,  position_m: [-0.20, -0.20],rolling_direction_deg: 0, radius_m: 0.07625, roller_angle_deg: -45, inverted: true,  node_id: 4}

controller:
  loop_rate_hz: 1000            # one 0x200 frame per tick, as DJI's chassis task sends them
  max_wheel_speed_rad_s: 45.0   # 3.4 m/s (the no-load speed is 50.5 rad/s)
  max_linear_speed_m_s: 1.2     # (the limiter's: the wheels would allow 3.4 m/s)
  max_angular_speed_rad_s: 4.0
  max_linear_accel_m_s2: 2.0
  max_angular_accel_rad_s2: 8.0
  stop_linear_decel_m_s2: 3.0
  stop_angular_decel_rad_s2: 12.0
  command_timeout_s: 0.25
  feedback_timeout_s: 0.02      # 20 missing feedback frames of one ESC: FAULT
  feedforward: true             # the model's torques, added to the wheel PIs' output
  auto_enable: false
  odometry_rate_hz: 50           # (100 Hz would put the worst-case bus load above 70 %)
  state_rate_hz: 10

drivers:
  protocol: dji
  loop_rate_hz: 1000            # the emulated ESC's current command and feedback tick
  speed_filter_hz: 150          # the controller's speed estimate of each rotor (the drivers' estimator)
  speed_window_s: 0.006
  stop_ramp_rad_s2: 60.0        # the controller's braking ramp (e-stop, quick stop): 4.6 m/s² at the floor
  # stop_mode: every class coasts (the dji default); the ESC's own loop is the current loop
  dji:
    esc: c620
    feedback_hz: 1000           # DJI's default; `holocart check` refuses rates that cannot unwrap
    gear_ratio: 3591/187        # what the controller converts rotor angles and rpm with
    on_silence: zero            # not published by DJI: the emulated ESC zeroes its current ...
    silence_timeout_s: 0.1      # ... after 100 ms without a command frame (`hold`: keeps it)
    boot_s: 0.2                 # a rebooted ESC is silent this long
    velocity_kp_nm_s_per_rad: 1.5   # the controller's PI per wheel (rotor speed -> current), at the wheel
    velocity_ki_nm_per_rad: 15.0
    estop_ramp: true            # e-stop: brake along stop_ramp_rad_s2, then zero currents

bus:
  interface: socketcan          # holocart drivers / controller on a real bus; `holocart run` uses lockstep
  channel: can0
  bitrate: 1000000
  options: {}
  # host_id_base: omitted -> 0, dji's default: holocart.dbc's host ids are clear of 0x1FF..0x208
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
