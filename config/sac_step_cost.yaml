# SACSettings overrides (train-sac --config config/sac_step_cost.yaml): the paper's sparse reward plus a time
# cost per 0.1 s step, so that standing still costs at most 0.1 / (1 - gamma) = 10 (docs/models/sac.md).
step_cost: 0.1
