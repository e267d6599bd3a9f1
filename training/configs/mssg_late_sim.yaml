# MSSG on the embedded default, arranged for accuracy per CPU-second (issue 14): the WSA context blocks run on
# the point BEV before the text product (model.fusion.late), so with grouped batches (train.group_by_keyframe)
# a step grounds every command of 2 keyframes for about the cost of one. Measured on embedded val (seed 0,
# 1 thread): 31.8 BEV AP@A after 928 steps / 8,000 commands / 376 CPU s, against 25.3 for mssg_sim after
# 1,000 steps / 4,000 commands / 492 CPU s. mssg_sim.yaml is the paper's order.
_base_: mssg_sim.yaml
model:
  fusion:
    late: true
train:
  group_by_keyframe: true
  batch_size: 2         # keyframes per step, each with all its commands (~4.3 on the default dataroot)
