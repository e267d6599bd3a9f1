# The paper's point branch on nuScenes (Sec. 4.3): VoxelNet with 0.075 m voxels (a 180 x 180 BEV at stride 8)
# and the SECOND neck. Shared by MSSG (mssg_talk2car.yaml) and the detector (centerpoint_talk2car.yaml).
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
    type: second
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [128, 256]
    upsample_strides: [1, 2]
    num_upsample_filters: [256, 256]
