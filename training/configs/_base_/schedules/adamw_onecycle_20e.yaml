# The paper's MSSG schedule (Sec. 4.3): AdamW one-cycle, max lr 1e-3, wd 0.01, momentum 0.85-0.95,
# 20 epochs, batch 4. Also the detectors'.
train:
  optimizer: adamw
  schedule: onecycle
  lr: 0.001
  weight_decay: 0.01
  momentum_range: [0.85, 0.95]
  epochs: 20
  batch_size: 4
  seed: 0
  log_every: 10
  save_every_steps: 200
  eval_every_epochs: 0
eval:
  batch_size: 4
