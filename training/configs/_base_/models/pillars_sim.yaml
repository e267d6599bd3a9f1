# The embedded dataroot's point branch: PointPillars over the CAM_FRONT frustum (where referred objects are)
# at 0.5 m, and a light SECOND neck, sized for 2 CPU cores. Shared by MSSG (mssg_sim.yaml) and the detector
# (centerpoint_sim.yaml), so a detector checkpoint initialises MSSG + Pre.
model:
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
