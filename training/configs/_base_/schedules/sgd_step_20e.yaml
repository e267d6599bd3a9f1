# The paper's GBD schedule: SGD momentum 0.9, wd 1e-4, lr 0.01 x 0.1 at epoch 16 of 20 (milestones are
# fractions of the epochs), batch 4.
train:
  optimizer: sgd
  schedule: step
  lr: 0.01
  momentum: 0.9
  weight_decay: 0.0001
  milestones: [0.8]
  lr_drop: 0.1
  epochs: 20
  batch_size: 4
  seed: 0
  log_every: 10
  save_every_steps: 200
  eval_every_epochs: 0
eval:
  batch_size: 4
