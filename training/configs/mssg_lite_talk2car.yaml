# A CPU real-time MSSG for real nuScenes clouds (<= 100 ms per frame on 2 cores, see training.benchmark):
# PointPillars over the CAM_FRONT frustum only (the referred objects are in the front camera, and the
# front-camera filter removes everything else anyway), a light SECOND neck at 0.8 m output cells.
_base_: [_base_/models/mssg.yaml, _base_/data/talk2car.yaml, _base_/schedules/adamw_onecycle_20e.yaml]
data:
  version: v1.0-trainval
model:
  point_encoder:
    type: pillars
    point_cloud_range: [-38.4, 0.0, -5.0, 38.4, 57.6, 3.0]
    voxel_size: [0.4, 0.4, 8.0]
    num_filters: [32]
  bev_backbone:
    layer_nums: [2, 3]
    layer_strides: [2, 2]
    num_filters: [32, 64]
    upsample_strides: [1, 2]
    num_upsample_filters: [64, 64]
  fusion:
    channels: 64
  head:
    head_channels: 32
    sub_head_convs: 1
