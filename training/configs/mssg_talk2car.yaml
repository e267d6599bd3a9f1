# MSSG with the paper's settings on real nuScenes + Talk2Car (Sec. 4.3):
# VoxelNet (0.075 m voxels, 180 x 180 BEV), 2-layer BERT, 2 WSA blocks of window 9, lambda 0.25, gamma 0.4,
# Adam(W) one-cycle max lr 1e-3, wd 0.01, momentum 0.85-0.95, 20 epochs, batch 4, global scaling and
# translation, front-camera filter. Needs a GPU; pass --dataroot /data/nuscenes --version v1.0-trainval and
# --set data.train_commands=... --set data.val_commands=... (the Talk2Car files).
_base_: mssg_base.yaml
data:
  version: v1.0-trainval
  front_camera_filter: true
  augment:
    scale_range: [0.95, 1.05]
    translate_std: [0.5, 0.5, 0.5]
model:
  point_encoder:
    type: voxelnet
    point_cloud_range: [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]
    voxel_size: [0.075, 0.075, 0.2]
    max_points_per_voxel: 10
    channels: [16, 32, 64, 128]
    blocks_per_stage: 2
    out_channels: 128
  bev_backbone:
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [128, 256]
    upsample_strides: [1, 2]
    num_upsample_filters: [256, 256]
  fusion:
    channels: 128
  wsa:
    num_heads: 4
    window_size: 9
  head:
    head_channels: 64
train:
  epochs: 20
  batch_size: 4
  lr: 0.001
  eval_every_epochs: 2
