# CenterPoint-style detector on nuScenes trainval (Talk2Car keyframes), VoxelNet as in the paper (Sec. 4.3),
# with mssg_talk2car.yaml's 0.075 m grid and backbone, on the front-camera points MSSG sees, so that
# mssg_pre_talk2car.yaml (same point encoder and backbone) can start from it.
#   python -m training.train --config training/configs/detector_talk2car.yaml --dataroot /data/nuscenes --out runs/det
name: detector_talk2car
model:
  type: detector
  point_encoder:
    type: voxelnet
    point_cloud_range: [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
    voxel_size: [0.075, 0.075, 0.2]
    max_points_per_voxel: 10
    channels: [16, 32, 64, 128]
    blocks_per_stage: 2
    out_channels: 128
  bev_backbone:
    type: second
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [128, 256]
    upsample_strides: [1, 2]
    num_upsample_filters: [256, 256]
  head:
    head_channels: 64
    sub_head_convs: 2
  decode:
    pre_max: 1000
    num_proposals: 128
    score_threshold: 0.0
  loss:
    reg_weight: 0.25
data:
  version: v1.0-trainval
  front_camera_filter: true    # MSSG's input (objects outside CAM_FRONT are dropped from the targets)
  load_image: false
  n_sweeps: 0
  all_boxes: true
  unique_keyframes: true
  augment:
    scale_range: [0.95, 1.05]
    translate_std: [0.5, 0.5, 0.2]
train:
  optimizer: adamw
  schedule: onecycle
  lr: 0.001
  weight_decay: 0.01
  momentum_range: [0.85, 0.95]
  epochs: 20
  batch_size: 4
  seed: 0
  log_every: 50
  save_every_steps: 1000
  eval_every_epochs: 0
eval:
  batch_size: 4
