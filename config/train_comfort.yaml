# TrainConfig overrides for continuing a shipped model with a lateral-acceleration cost, on one thread so that
# two tasks train side by side on a 2-core machine. The shipped left model was continued with it:
#   python -m idc_training train --task left --init-from runs/left_dlwall/model.pt --iterations 40000 \
#       --max-minutes 60 --config config/train_comfort.yaml --out runs/left_comfort
# (comfort 2.2 -> 1.74, collisions unchanged). The right model continued with it 30,964 -> 42,000 iterations got
# faster and less comfortable (seeds 11 + 12: comfort 2.65 / 2.89 against 2.38 / 2.59, 40/40 passed both), so
# the shipped right model is the one before.
threads: 1
lateral_accel_weight: 0.02   # (v_lon omega)^2 [s^4/m^2]: 0.67 a step at 8 m/s through the right turn's 11 m
                             # radius against 0.08 at its 4.7 m/s reference
