# The CenterPoint-style detector's architecture on the embedded dataroot (models/detector.py): pillars_sim's
# point branch, a 10-class heatmap head, K = 128 decoded proposals. detector_sim.yaml trains it (adding
# model.type and the loss); the GBD sim configs nest this model section under model.detector.
_base_: pillars_sim.yaml
model:
  head:
    head_channels: 32
    sub_head_convs: 2
  decode:
    pre_max: 500
    num_proposals: 128   # K, the GBD proposals
    score_threshold: 0.0
