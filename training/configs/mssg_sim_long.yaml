# The embedded default's long schedule (issue 14): the main job's recipe (mssg_paint_sim: late fusion, grouped
# batches of one keyframe, the auxiliary detection head, word attention, the Gaussian target, painted points) trained
# 20,000 steps, a fixed step count whatever the dataroot's size, sized for 2 hours on 2 CPU cores: 68 minutes of
# training (4.89 steps/s) on a 2-core host with a 124-144 GFLOP/s 2-thread matmul, before the simulation and the
# evaluations (a 2-core host on a slow day, matmul 27-67 GFLOP/s: 1.6-3.0 steps/s, 2-3.5 hours).
# There, held out 68.3 / 51.6 BEV AP@A / @B against the main job's 46.0 (docs/EXPERIMENTS.md). On two processes
# (OMP_NUM_THREADS=1 torchrun --standalone --nproc_per_node=2 -m training.train ...: 2 keyframes per step, twice the
# keyframes) 100 min on a slower day of that host, held out 71.8 / 57.0, +3.5 ± 0.9 paired, every tag >= 50. Meant for
# twice the main job's scenes: python -m training.sim --out D --seed 0 --train 32000 --commands-per-keyframe 6 12.
# Resumable: python -m training.train ... --resume continues from RUN/last/ (saved every 500 steps). RUN/model is the
# last step; nothing is selected on val. Those runs predate the spatial prior (model.spatial_prior, stop 26), the
# colour label rule (model.attributes.label_rule: before_relation, stop 27) and the second grammar
# (data.train_rewording, stop 28), which the recipe now has: --set model.spatial_prior=null --set
# model.attributes.label_rule=first --set data.train_rewording=null trains what they trained. With them (stop 29, 2
# processes, 99 min on a 2-core host): held out 72.8 / 59.1, +1.1 ± 0.9 paired, held-out words 58.4 (0.80x, +6.1).
# With half the paraphrase grammar's ordinals after the noun (stop 41, 120 min on a slower host at 2.77 steps/s):
# held out 73.3 / 58.6, every tag >= 50, held-out words 59.9 (0.82x).
# Since stop 44 every train command is worded afresh in each epoch (the training grammar, then half of them the
# paraphrase grammar: data.train_rewording below), so 10 epochs see 10 wordings of a program instead of one: paired
# against stop 41's run on its dataroot, dev -0.8 +- 0.8, dev words +1.4 +- 0.9 (chosen on dev; held out 74.2, +0.9 +-
# 0.8, held-out words 61.4, +1.6 +- 0.9, 0.83x). --set 'data.train_rewording={grammar: paraphrase, share: 0.5, seed:
# 0}' trains stop 41's recipe.
_base_: mssg_paint_sim.yaml
data:
  train_rewording:
    - {grammar: train, share: 1.0, seed: 1, each_epoch: true}
    - {grammar: paraphrase, share: 0.5, seed: 0, each_epoch: true}
train:
  steps: 20000
  save_every_steps: 500
