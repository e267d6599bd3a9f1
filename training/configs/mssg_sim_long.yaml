# The embedded default's long schedule (issue 14): the main job's mssg_late_sim (late fusion, grouped batches, the
# auxiliary detection head) trained 12x longer, sized to finish within 2 hours on 2 CPU cores. Resumable:
# python -m training.train ... --resume continues from RUN/last/ (saved every 500 steps). RUN/model is the last
# step; nothing is selected on val.
_base_: mssg_late_sim.yaml
train:
  epochs: 48            # 48 x 232 steps of 2 keyframes (~8.6 commands) on the default dataroot = 11,136 steps
  save_every_steps: 500
