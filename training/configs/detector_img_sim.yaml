# The detector with MSSG + Img's image branch (the paper's Table 4 ablation) on the embedded dataroot: the
# CAM_FRONT image through the thin ResNet-18 of mssg_img_sim.yaml, lifted into the point BEV grid and
# concatenated with the point BEV map before the detection head.
#   python -m training.train --config detector_img_sim.yaml --out runs/det_img_sim
#   python -m training.detection_eval --checkpoint runs/det_img_sim/model --dataroot data/sim
# Table 4's rows without augmentation: add --set data.augment=null (to this config and to detector_sim.yaml).
_base_: detector_sim.yaml
name: detector_img_sim
data:
  load_image: true
model:
  image_encoder:
    type: resnet
    depth: 18
    width: 0.5
    num_stages: 2
    input_scale: 0.3
    out_channels: 32
    frozen: false
    pretrained: null
  image_lifting:
    heights: [-1.6, -1.0, -0.4, 0.2, 0.8]
    reduce: mean
    out_channels: 32
