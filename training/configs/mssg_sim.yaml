# The embedded default: MSSG on the simulator's dataroot (python -m training.sim --out data/sim),
# sized to train on 2 CPU cores inside the main job's budget.
_base_: mssg_base.yaml
data:
  dataroot: data/sim
model:
  point_encoder:
    type: pillars
    point_cloud_range: [-20.0, 0.0, -5.0, 20.0, 60.0, 3.0]   # the CAM_FRONT frustum, where referred objects are
    voxel_size: [0.5, 0.5, 8.0]
    num_filters: [32]
  bev_backbone:
    layer_nums: [2, 3]
    layer_strides: [2, 2]
    num_filters: [32, 64]
    upsample_strides: [1, 2]
    num_upsample_filters: [64, 64]
  fusion:
    channels: 64
    bev_coords: true    # x, y, range of each cell before g: "left", "nearest" need absolute position
  wsa:
    num_heads: 4
  head:
    head_channels: 32
    sub_head_convs: 1
train:
  epochs: 4
  batch_size: 4
  lr: 0.002
  lr_scale:
    text_encoder: 0.1   # fine-tune the pretrained BERT layers at lr/10 (BEV AP@A 35.0 vs 19.5 at the full lr)
