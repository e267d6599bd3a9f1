# The embedded default: MSSG on the simulator's dataroot (python -m training.sim --out data/sim),
# sized to train on 2 CPU cores inside the main job's budget.
_base_: [_base_/models/mssg.yaml, _base_/models/pillars_sim.yaml, _base_/data/sim.yaml,
         _base_/schedules/adamw_onecycle_20e.yaml]
model:
  fusion:
    channels: 64
    bev_coords: true    # x, y, range of each cell before g: "left", "nearest" need absolute position
  head:
    head_channels: 32
    sub_head_convs: 1
train:
  epochs: 4
  lr: 0.002
  lr_scale:
    text_encoder: 0.1   # fine-tune the pretrained BERT layers at lr/10 (BEV AP@A 35.0 vs 19.5 at the full lr)
