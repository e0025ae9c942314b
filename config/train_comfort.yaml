# TrainConfig overrides for continuing a shipped model with a lateral-acceleration cost (comfort), on one
# thread so that two tasks train side by side on a 2-core machine:
#   python -m idc_training train --task right --init-from config/models/right.pt --iterations 42000 \
#       --max-minutes 55 --config config/train_comfort.yaml --out runs/right_comfort
threads: 1
lateral_accel_weight: 0.02   # (v_lon omega)^2 [s^4/m^2]: 0.67 a step at 8 m/s through the right turn's 11 m
                             # radius against 0.08 at its 4.7 m/s reference, above the heading term (30 dphi^2)
