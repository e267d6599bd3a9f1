# CenterPoint-style detector on the embedded dataroot (models/detector.py): MSSG's point encoder and BEV
# backbone (_base_/models/pillars_sim.yaml, as in mssg_sim.yaml, so --init-from RUN/model initialises
# MSSG + Pre), a 10-class heatmap head, trained on every annotated object of each keyframe.
#   python -m training.train --config training/configs/detector_sim.yaml --out runs/det_sim
#   python -m training.detection_eval --checkpoint runs/det_sim/model --dataroot data/sim
_base_: [_base_/models/centerpoint_sim.yaml, _base_/data/sim.yaml, _base_/data/detection.yaml,
         _base_/schedules/adamw_onecycle_20e.yaml]
name: detector_sim
model:
  type: detector
  loss:
    reg_weight: 0.25
    min_overlap: 0.1
    min_radius: 2
train:
  lr: 0.002
