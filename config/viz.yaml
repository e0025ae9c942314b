# ROS parameters of the viz node (what RViz and Foxglove draw; docs/VISUALIZATION.md):
#   ros2 run idc_bridge viz --ros-args --params-file config/viz.yaml
# "/**" applies to the node under any name and namespace. A key the node does not declare makes it refuse to
# start; every parameter is read at start-up only.
/**:
  ros__parameters:
    scenario_file: scenarios/crossroad.yaml  # where the lights stand (relative to the config folder)
    ego_length_m: 4.8              # the ego's box [m]
    ego_width_m: 2.0
    default_length_m: 4.8          # a vehicle without a usable size [m]
    default_width_m: 2.0
    box_height_m: 1.5              # vehicle and ego boxes [m]
    labels: true                   # route and speed over vehicles, state and seconds over the lamps
    label_size_m: 1.2              # [m]
    lamp_height_m: 3.0             # lowest lamp of an approach [m]
    lamp_size_m: 1.0               # [m]
    lamp_offset_m: 1.5             # right of the outermost inbound lane [m]
    base_frame: base_link          # /tf map -> base_link and the odometry's child frame
    max_rate_hz: 20.0              # each input drawn at most this often (wall clock); 0: every message [Hz]
    foxglove:
      enabled: false               # true: a Foxglove WebSocket server (foxglove-sdk) for a live view
      host: 127.0.0.1              # 0.0.0.0 to serve other machines (no authentication: a trusted network only)
      port: 8765
      latched_repeat_s: 1.0        # candidate paths and engage state sent again this often for late clients [s]
