# CenterPoint-style detector on the embedded dataroot (models/detector.py): MSSG's point encoder and BEV
# backbone (the same sections as mssg_sim.yaml, so --init-from RUN/model initialises MSSG + Pre), a
# 10-class heatmap head, trained on every annotated object of each keyframe.
#   python -m training.train --config training/configs/detector_sim.yaml --out runs/det_sim
#   python -m training.detection_eval --checkpoint runs/det_sim/model --dataroot data/sim
name: detector_sim
model:
  type: detector
  point_encoder:
    type: pillars
    point_cloud_range: [-20.0, 0.0, -5.0, 20.0, 60.0, 3.0]
    voxel_size: [0.5, 0.5, 8.0]
    num_filters: [32]
  bev_backbone:
    type: second
    layer_nums: [2, 3]
    layer_strides: [2, 2]
    num_filters: [32, 64]
    upsample_strides: [1, 2]
    num_upsample_filters: [64, 64]
  head:
    head_channels: 32
    sub_head_convs: 2
  decode:
    pre_max: 500
    num_proposals: 128   # K, the GBD proposals
    score_threshold: 0.0
  loss:
    reg_weight: 0.25
    min_overlap: 0.1
    min_radius: 2
data:
  dataroot: data/sim
  front_camera_filter: true
  load_image: false
  n_sweeps: 0
  all_boxes: true
  unique_keyframes: true   # one pass per annotated keyframe, not per command
  augment:
    scale_range: [0.95, 1.05]
    translate_std: [0.5, 0.5, 0.2]
train:
  optimizer: adamw
  schedule: onecycle
  lr: 0.002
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
