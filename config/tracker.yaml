# ROS parameters of the tracker node:
#   ros2 run idc_control tracker --ros-args --params-file config/tracker.yaml
# "/**" applies to the node under any name and namespace (-r __ns:=/car1). A key the node does not declare
# makes it refuse to start; every parameter is read at start-up only (ros2 param set is refused).
/**:
  ros__parameters:
    scenario_file: scenarios/crossroad.yaml
    task: left                     # initial task; switched on /idc/task (checkpoint and candidates follow)
    models_dir: models             # relative to the config folder; one checkpoint per task
    checkpoint_pattern: "{task}.pt"
    rate_hz: 10.0                  # control rate [Hz]
    ego_timeout_s: 0.3             # inputs older than these are stale -> controlled stop [s]
    vehicles_timeout_s: 0.5
    lights_timeout_s: 1.0
    future_stamp_tolerance_s: 0.1  # inputs stamped further ahead of the node's clock are stale [s]
    gc:                            # Python's garbage collector (idc_control.realtime.GcPolicy)
      enabled: true                # freeze the start-up heap, collect between cycles only (false: automatic)
      full_every_cycles: 0         # also a full collection every this many cycles (0: when one is due)
    max_speed_mps: 25.0            # inputs outside this envelope -> controlled stop [m/s]
    max_lateral_speed_mps: 5.0     # [m/s]
    max_yaw_rate_rps: 2.0          # [rad/s]
    max_distance_m: 2000.0         # from the junction centre [m]
    hold_missing_s: 0.5            # a vanished vehicle is kept this long, moved on at its last speed [s]
    hysteresis: 0.1                # switch path only if its critic value is lower by this much
    max_steering_rate_rps: 0.0     # front-wheel angle rate the shield keeps [rad/s]; 0 = none (docs/ARCHITECTURE.md)
    shield_enabled: true
    shield:
      steps: 10                    # n_ss: predicted steps that must be safe, 1 s (paper: 5; docs/ARCHITECTURE.md)
      distance_m: 3.0              # circle centre distance enforced (training 3.5, collision 2.5) [m]
      road_margin_m: 1.0           # circle centres kept inside the road edges [m] (as in training)
      max_iterations: 3            # re-linearizations before the emergency stop
      solver: daqp                 # QP solver: daqp (dense dual active set, exact) or osqp (ADMM); docs/BENCHMARKS.md
      pair_radius_m: 12.0
      max_vehicle_rows: 48
      fd_step: 0.0001
      all_vehicles: true           # check every real vehicle nearby, not only the networks' slots
      observe_radius_m: 30.0       # [m]
      stopping_tail_s: 8.0         # terminal stopping condition: able to brake to a standstill behind
                                   # everything ahead within this long [s]; 0 = off (the paper's shield)
      stopping_reaction_s: 0.2     # last command kept this long before braking [s]
      stopping_others_decel_mps2: 6.0  # others ahead assumed to brake at this [m/s^2]; 0 = constant speed
      stopping_tail_standing_mps: 0.5  # also every vehicle ahead slower than this, any heading [m/s]
      stopping_merging_brake: true # cars turning into / crossing the path ahead may brake there too
      stopping_side_traffic: true  # ... and cars coming in from the side at any angle short of head-on
      stopping_search_steps: 8     # bisections of the acceleration cap before full braking
    stop_steering: path            # angle of the controlled stop (and of the stop the shield checks): path
                                   # (pure pursuit, 1 s ahead, back onto the nearest candidate) or hold
    governor:                      # lateral acceleration governor (docs/ARCHITECTURE.md)
      lateral_accel_mps2: 2.0      # curve speed <= sqrt(this / curvature), v^2 tan(delta) / L <= this [m/s^2]; 0 = off
      decel_mps2: 2.0              # the curve limit is approached braking at most this hard [m/s^2]
      preview_s: 1.0               # the limit is read this far ahead (at the present speed) [s]
      tasks: [left, straight, right]  # tasks whose policy was validated with the governor (docs/models/)
    constraints:
      circle_offset_m: 1.4
      veh_safe_distance_m: 3.5
      collision_distance_m: 2.5
      road_margin_m: 1.0
      eps: 0.0001
      speed_limit_mps: 9.0         # [m/s] (training penalty only)
