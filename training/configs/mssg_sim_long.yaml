# The embedded default's long schedule (issue 14): mssg_late_sim with the auxiliary detection head (every object
# of the keyframe supervised: recognition, the main source of wrong boxes) trained 12x longer, sized to finish
# within 2 hours on 2 CPU cores. Resumable: python -m training.train ... --resume continues from RUN/last/
# (saved every 500 steps). RUN/model is the last step; nothing is selected on val.
_base_: mssg_late_sim.yaml
data:
  all_boxes: true       # every annotated object of the keyframe, for model.aux_detection
model:
  aux_detection:
    weight: 1.0
train:
  epochs: 48            # 48 x 232 steps of 2 keyframes (~8.6 commands) = 11,136 steps
  save_every_steps: 500
