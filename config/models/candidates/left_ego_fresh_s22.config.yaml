iterations: 20000
batch_size: 512
horizon: 30
rho_init: 10.0
rho_amplifier: 1.5
rho_interval: 1000
rho_max: 300.0
actor_lr:
- 0.0001
- 1.0e-05
critic_lr:
- 0.0003
- 1.0e-05
grad_clip: 10.0
hidden:
- 256
- 256
buffer_size: 500000
env_steps_per_iteration: 4
initial_env_steps: 4000
critic_includes_penalty: false
cost_preset: authors
lateral_accel_weight: 0.02
own_route_decel_mps2: 2.5
eval_every: 2000
eval_episodes: 10
checkpoint_every_s: 180.0
threads: 2
compile: true
frozen_inputs: []
env:
  warm_up_s: 60.0
  max_episode_steps: 600
  start_before_stop_m:
  - 5.0
  - 35.0
  start_speed_mps:
  - 0.0
  - 8.0
  start_lateral_m: 0.5
  start_heading_rad: 0.1
  start_in_junction_fraction: 0.25
  start_in_junction_lights:
  - green
  flow_scale: 1.0
  exploration_noise: 0.1
encoder:
  relevant_before_m: 40.0
  relevant_after_m: 20.0
  placeholder_gap_m: 30.0
  red_light_vehicles: 2
  yellow_decel_mps2: 3.0
  preview_m:
  - 5.0
  - 10.0
  - 20.0
  own_route_leaders_only: true
  ego_scale:
  - 0.2
  - 1.0
  - 2.0
  - 0.03333333333333333
  - 0.03333333333333333
  - 0.3183098861837907
  other_scale:
  - 0.03333333333333333
  - 0.03333333333333333
  - 0.2
  - 0.3183098861837907
  ref_scale:
  - 1.0
  - 3.819718634205488
  - 0.2
  preview_scale: 1.0
  yield_wall: true
  yield_clearance_m: 4.5
  yield_gap_s: 1.0
  yield_accel_mps2: 1.5
  yield_view_m: 30.0
  frame: ego
constraints:
  circle_offset_m: 1.4
  veh_safe_distance_m: 3.5
  collision_distance_m: 2.5
  road_margin_m: 1.0
  eps: 0.0001
  speed_limit_mps: 9.0
compile_steps: 5
snapshot_every: 2000
actor_precision: bfloat16
