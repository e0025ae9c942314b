# TrainConfig overrides (train --config config/train_comfort.yaml): a lateral-acceleration cost, on one thread
# so that two tasks train side by side on 2 cores; the recipe of the left model's comfort continuation
# (docs/TRAINING.md, "Continuing a model").
threads: 1
lateral_accel_weight: 0.02   # weight of (v_lon omega)^2 [s^4/m^2]: 0.67 a step at 8 m/s on an 11 m radius
