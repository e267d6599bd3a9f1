# The detector with MSSG + Img's image branch (the paper's Table 4 ablation) on the embedded dataroot: the
# CAM_FRONT image through the thin ResNet-18 of mssg_img_sim.yaml, lifted into the point BEV grid and
# concatenated with the point BEV map before the detection head.
#   python -m training.train --config detector_img_sim.yaml --out runs/det_img_sim
#   python -m training.detection_eval --checkpoint runs/det_img_sim/model --dataroot data/sim
# Table 4's rows without augmentation: add --set data.augment=null (to this config and to detector_sim.yaml).
_base_: [detector_sim.yaml, _base_/models/resnet18_thin.yaml]
name: detector_img_sim
data:
  load_image: true
