# The embedded default's long schedule (issue 14): the main job's recipe (mssg_paint_sim: late fusion, grouped
# batches of one keyframe, the auxiliary detection head, word attention, the Gaussian target, painted points) trained
# 20,000 steps, a fixed step count whatever the dataroot's size, sized for 2 hours on 2 CPU cores: about 100 minutes
# at the 3.35 steps/s the quick start calibrated for this recipe on a 2-core host with a 67 GFLOP/s matmul (the same
# host on a slow day: 1.6-3.0 steps/s, 2-3.5 hours). Meant for twice the main job's
# scenes: python -m training.sim --out D --seed 0 --train 32000 --commands-per-keyframe 6 12. Resumable:
# python -m training.train ... --resume continues from RUN/last/ (saved every 500 steps). RUN/model is the last
# step; nothing is selected on val.
_base_: mssg_paint_sim.yaml
train:
  steps: 20000
  save_every_steps: 500
