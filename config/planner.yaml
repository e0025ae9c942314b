# ROS parameters of the planner node: ros2 run idc_planning planner --ros-args --params-file config/planner.yaml
# "/**" applies to the node under any name and namespace (-r __ns:=/car1). A key the node does not declare
# makes it refuse to start; every parameter is read at start-up only (ros2 param set is refused).
/**:
  ros__parameters:
    scenario_file: scenarios/crossroad.yaml  # path, or relative to the installed config folder
    task: left                # initial task; switch at run time on /idc/task
    mode: pregenerated        # pregenerated (map only) | realtime (Bezier starts at the ego pose)
    point_spacing_m: 0.1      # distance between path points [m]
    lead_in_m: 40.0           # straight segment before the entry stop line [m]
    lead_out_m: 40.0          # straight segment after the exit line [m]
    join_distance_m: 10.0     # realtime mode: the Bezier from the ego joins the candidate this far ahead [m]
    replan_period_s: 0.5      # realtime mode only [s]
    ego_timeout_s: 1.0        # realtime mode: no replanning from an ego state stamped longer ago [s]
    future_stamp_tolerance_s: 0.1  # realtime mode: ... or stamped further ahead of the node's clock [s]
    speed:
      default_mps: 8.0        # expected speed, the authors' constant [m/s]
      entry_mps: -1.0         # per-region overrides; negative = use default_mps
      junction_mps: -1.0
      exit_mps: -1.0
      max_lateral_accel_mps2: 2.0  # curves: expected speed <= sqrt(this / curvature); negative = off [m/s^2]
      ramp_accel_mps2: 1.0    # ... reached with v dv/ds <= this before and after the curve [m/s^2]
