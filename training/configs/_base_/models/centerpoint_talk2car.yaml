# The CenterPoint-style detector's architecture on nuScenes: voxelnet_talk2car's point branch, K = 128
# proposals. detector_talk2car.yaml trains it; the GBD Talk2Car configs nest it under model.detector.
_base_: voxelnet_talk2car.yaml
model:
  head:
    head_channels: 64
    sub_head_convs: 2
  decode:
    pre_max: 1000
    num_proposals: 128
    score_threshold: 0.0
