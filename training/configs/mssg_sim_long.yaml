# The embedded default's long schedule (issue 14): the main job's mssg_late_sim (late fusion, grouped batches, the
# auxiliary detection head) trained 11,136 steps (5x the main job's), a fixed step count whatever the dataroot's size,
# sized to finish well within 2 hours on 2 CPU cores. Resumable:
# python -m training.train ... --resume continues from RUN/last/ (saved every 500 steps). RUN/model is the last
# step; nothing is selected on val. With word attention, the Gaussian target and BERT layer 0 frozen, on the main job's
# data: held out (seed 11) 61.9 BEV AP@A in 58 min of training on 2 threads of a 95 GFLOP/s machine (README).
_base_: mssg_late_sim.yaml
train:
  batch_size: 2         # 2 keyframes per step, as measured (the main job now steps 1 keyframe at a time)
  steps: 11136          # 48 epochs of the default 2,000-command dataroot (232 steps of 2 keyframes each)
  save_every_steps: 500
