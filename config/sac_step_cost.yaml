# SACSettings overrides for `python -m idc_training train-sac --config config/sac_step_cost.yaml`:
# the paper's sparse reward (+100 passed, -100 collision / off road / red light) plus a time cost per 0.1 s step.
# With the pure sparse reward, 12-minute runs learn to stand still (every evaluation episode a timeout, README);
# 0.1 a step makes standing still cost at most 0.1 / (1 - gamma) = 10, a tenth of the terminal rewards.
step_cost: 0.1
