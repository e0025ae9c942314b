# ROS parameters of the simulated car (ros2 run idc_bridge vehicle_sim --ros-args --params-file config/vehicle_sim.yaml).
# It uses the bridge's default `mapping` (config/vehicle.dbc). Its driver's engage switch is off: in car mode
# nothing engages until it is switched on (SimulatedCar.set_driver_engage in tests).
/**:
  ros__parameters:
    can:                               # idc_bridge.can_interface.CanBusSettings
      interface: virtual
      channel: idc_sim
      bitrate: 500000
      receive_timeout_s: 0.05
      send_timeout_s: 0.01
      reopen_backoff_s: 0.05
      reopen_backoff_max_s: 2.0
    sim:                               # idc_bridge.vehicle_sim.SimSettings
      substep_s: 0.01                  # ego_step integration step and loop tick [s]
      max_step_s: 0.5                  # longest interval one step integrates after a stall [s]
      steering_time_constant_s: 0.0    # first-order actuator lag, 0 = off [s]
      accel_time_constant_s: 0.0       # [s]
      disabled_mode: coast             # Enable = 0 or no valid command: coast | hold (brake to standstill)
      hold_decel_mps2: 2.0             # [m/s^2]
      lever_arm: {forward_m: 0.0, left_m: 0.0}  # antenna relative to the CG [m]
      fix_quality: 4                   # fix quality code sent
      speed_noise_mps: 0.0             # Gaussian sensor noise std, 0 = off
      yaw_rate_noise_rps: 0.0
      steering_noise_rad: 0.0
      position_noise_m: 0.0
      heading_noise_rad: 0.0
      seed: 0
