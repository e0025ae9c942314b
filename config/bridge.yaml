# ROS parameters of the bridge (each section is built with idc_planning.settings.from_mapping into the dataclass
# named in its comment, so every key is validated; a key the bridge does not know is refused at start-up, and
# every parameter is read-only once the node runs):
#   ros2 run idc_bridge bridge --ros-args --params-file config/bridge.yaml
# `mode` has no default: without it the bridge refuses to start. In car mode nothing engages at start: the
# command path is enabled only by the car's own engage switch (VEHICLE_STATUS.DriverEngage, see
# config/vehicle.dbc) after a request on /idc/engage; the state is published on idc/engage_state.
# The simulated car's parameters are in vehicle_sim.yaml.
/**:
  ros__parameters:
    scenario_file: scenarios/crossroad.yaml  # the intersection SUMO simulates around the car
    task: left                         # the ego's route in SUMO
    mode: car                          # required: car (wall clock, real CAN) | simulation (lock-step, /clock)
    step_length_s: 0.1                 # SUMO step and ego-state publishing period [s]
    gate_rate_hz: 50.0                 # car mode: command gate / CONTROL_CMD send rate [Hz]
    sumo_seed: 0
    sumo_backend: libsumo              # libsumo (in-process) | traci (needed for sumo-gui)
    sumo_gui: false                    # watch the traffic in sumo-gui
    warm_up_s: 60.0                    # traffic warm-up before the ego enters [s]
    max_steps: 600                     # simulation mode: episode limit [steps]
    command_wait_s: 2.0                # simulation mode: wall time to wait for the tracker's command [s]
    inputs_lead_s: 0.002               # simulation mode: wall time from a step's inputs to its /clock tick [s]
    frame_wait_s: 2.0                  # simulation mode: wall time to wait for the car's frames [s]
    engage_at_start: false             # simulation mode only (refused with a warning in car mode)
    can:                               # idc_bridge.can_interface.CanBusSettings
      interface: socketcan             # python-can interface; "" = by mode: socketcan (car), virtual (simulation)
      channel: can0                    # socketcan device (any name for virtual); "" = by mode: can0 / idc_sim
      bitrate: 500000                  # [bit/s]; socketcan takes it from `ip link set can0 type can bitrate ...`
      receive_timeout_s: 0.05          # blocking recv timeout of the receive loop [s]
      send_timeout_s: 0.01             # send timeout per frame [s]
      reopen_backoff_s: 0.05           # first wait before reopening a failed bus [s] (doubles per failure)
      reopen_backoff_max_s: 2.0        # longest wait between reopen attempts [s]
    mapping:                           # idc_bridge.can_interface.CanMapping: "MESSAGE.Signal" of each quantity
      dbc_file: vehicle.dbc            # absolute, or relative to the config folder
      speed: VEHICLE_STATE.Speed                            # longitudinal speed, + forward
      yaw_rate: VEHICLE_STATE.YawRate                       # + counter-clockwise
      steering_wheel_angle: VEHICLE_STATE.SteeringWheelAngle  # + left
      latitude: RTK_LATITUDE.Latitude                       # antenna WGS-84 [deg]
      longitude: RTK_LONGITUDE.Longitude                    # antenna WGS-84 [deg]
      altitude: RTK_HEADING.Altitude                        # antenna ellipsoidal height [m]; "" = origin height
      heading: RTK_HEADING.Heading                          # GNSS heading [deg], 0 = north, clockwise
      fix_quality: RTK_HEADING.FixQuality                   # NMEA GGA code; "" = not provided
      driver_engage: VEHICLE_STATUS.DriverEngage            # the car's engage switch; "" = car mode cannot engage
      vehicle_ready: VEHICLE_STATUS.DbwReady                # drive-by-wire ready; "" = not provided
      cmd_front_wheel_angle: CONTROL_CMD.FrontWheelAngle    # steering request
      cmd_acceleration: CONTROL_CMD.Acceleration            # [m/s^2]
      cmd_enable: CONTROL_CMD.Enable                        # "" = not provided
      cmd_brake_request: CONTROL_CMD.BrakeRequest           # "" = not provided
      heartbeat_state: HEARTBEAT.State                      # "" = no heartbeat
      counters: [CONTROL_CMD.Counter, HEARTBEAT.Counter, VEHICLE_STATE.Counter, VEHICLE_STATUS.Counter,
                 RTK_LATITUDE.Counter, RTK_LONGITUDE.Counter, RTK_HEADING.Counter]
      checksums: [CONTROL_CMD.Checksum, HEARTBEAT.Checksum, VEHICLE_STATE.Checksum, VEHICLE_STATUS.Checksum,
                  RTK_LATITUDE.Checksum, RTK_LONGITUDE.Checksum, RTK_HEADING.Checksum]
      checksum_algorithm: crc8_j1850_id  # CRC-8 SAE J1850 over CAN id + payload (E2E profile 1 style) | crc8_j1850 | sum_xor | none
      max_counter_delta: 2             # largest accepted counter step (2 = one lost frame tolerated)
      timeout_factor: 5.0              # message invalid after this many cycle times without a good frame
      default_cycle_time_s: 0.1        # for messages without GenMsgCycleTime in the DBC [s]
      speed_unit: km/h                 # m/s | km/h
      yaw_rate_unit: deg/s             # rad/s | deg/s
      steering_wheel_angle_unit: deg   # rad | deg
      cmd_angle_unit: rad              # rad | deg
      cmd_angle_is_steering_wheel: false  # true: the car takes a steering-WHEEL angle request
      steering_ratio: 15.0             # steering-wheel angle / front-wheel angle [-]
    fusion:                            # idc_bridge.fusion.FusionSettings
      lever_arm: {forward_m: 0.0, left_m: 0.0}  # GNSS antenna relative to the CG, vehicle frame [m]
      accepted_fix_quality: [4]        # 4 = RTK fixed (add 5 for RTK float)
      lateral_velocity_model: steady_state  # steady_state (yaw rate) | kinematic (steering) | zero
      extrapolate: true                # dead-reckon the RTK pose to the current time
      max_extrapolation_s: 0.25        # longest dead reckoning, also after rejected RTK fixes [s]
      max_position_jump_m: 1.0         # an RTK fix further than this from the prediction is rejected [m]
      max_heading_jump_rad: 0.15       # an RTK heading further than this from the prediction is rejected [rad]
      drift_per_metre: 0.05            # the position limit grows by this per metre dead-reckoned [m/m]
    gate:                              # idc_bridge.command_gate.GateSettings
      max_front_wheel_angle_rad: 0.4   # [rad]
      max_angle_rate_rps: 0.5          # front-wheel angle rate [rad/s]
      a_min_mps2: -3.0                 # [m/s^2]
      a_max_mps2: 1.5                  # [m/s^2]
      max_jerk_mps3: 5.0               # [m/s^3]
      command_timeout_s: 0.3           # no /idc/control_cmd for this long -> brake request [s]
      brake_decel_mps2: 2.0            # deceleration of that stop [m/s^2]
      max_step_s: 0.1                  # largest time step the rate limits use [s]
      start_disengaged: true           # engage only on a false -> true edge of the engage input after start
      latch_stop: true                 # after a stop, stay stopped until disengaged and engaged again
      max_command_age_s: 0.3           # a command stamped longer ago (node clock) is refused [s]
      max_command_lead_s: 0.1          # a command stamped further ahead is refused [s]
      clock_freeze_s: 0.1              # node clock standing still this long while the gate runs: stop [s]
      max_clock_jump_s: 0.5            # node clock jumping this far ahead: stop [s]
      max_frozen_updates: 5            # simulation: gate time unchanged for this many updates: stop
      fault_step_s: 0.02               # brake ramp step per update after a fault of the gate's time [s]
